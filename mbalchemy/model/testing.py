"""Helpers for tests of the world model and its users: tiny configs and random
in-vocabulary data that need no simulator."""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from mbalchemy.model import encoding as enc
from mbalchemy.model.config import ModelConfig


def tiny_config(**overrides) -> ModelConfig:
  """A few-thousand-parameter model that compiles and runs fast on CPU."""
  base = dict(num_layers=2, d_model=16, num_heads=2, mlp_dim=16, head_mlp_dim=32,
              gru_hidden=8, rnn_layers=2, rnn_dim=16)
  base.update(overrides)
  return ModelConfig(**base)


def random_obs_ids(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
  """Uniform in-vocabulary ids int32[*shape, 39] (each dimension on its own vocabulary).

  NumPy, so that test data costs no compilation.
  """
  u = rng.random(tuple(shape) + (enc.OBS_DIM,))
  return np.floor(u * enc.OBS_VOCAB_SIZES).astype(np.int32)


def random_batch(seed: int, batch: int, length: int):
  """Random trajectories (NumPy) in the layout of `sequence_nll`.

  Returns:
    obs float32[B, T + 1, 39] values, rewards float32[B, T + 1] values with
    r_0 = 0, actions int32[B, T].
  """
  rng = np.random.default_rng(seed)
  obs = enc.OBS_VALUES[np.arange(enc.OBS_DIM), random_obs_ids(rng, (batch, length + 1))]
  rew_ids = rng.integers(0, enc.NUM_REWARDS, (batch, length + 1))
  rew_ids[:, 0] = enc.ZERO_REWARD_ID
  actions = rng.integers(0, enc.NUM_ACTIONS, (batch, length)).astype(np.int32)
  return obs.astype(np.float32), enc.REWARD_VALUES[rew_ids], actions


def random_params(net, seed: int = 0, scale: float = 1.0):
  """Random parameters without compiling the initialisers (fast in tests).

  The tree is `init_params`'s (from `jax.eval_shape`); kernels are drawn
  N(0, scale^2 / fan_in), biases N(0, 0.1^2), LayerNorm scales 1 + N(0, 0.1^2).
  A larger `scale` gives sharper, more input-dependent distributions.
  """
  # Imported here: inference imports world_model, which is independent of this module.
  from mbalchemy.model.inference import init_params

  shapes = jax.eval_shape(lambda k: init_params(net, k), jax.random.key(0))
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    name = str(getattr(path[-1], "key", path[-1]))
    parent = str(getattr(path[-2], "key", "")) if len(path) > 1 else ""
    shape = leaf.shape
    if name == "scale":
      value = 1.0 + 0.1 * rng.standard_normal(shape)
    elif name in ("bias", "b_h", "gru_b_h", "readout_b"):
      value = 0.1 * rng.standard_normal(shape)
    else:
      if name == "readout_w":
        fan_in = shape[1]
      elif name == "gru_input":
        fan_in = 1
      elif parent == "out":
        fan_in = shape[0] * shape[1]
      else:
        fan_in = shape[0]
      value = scale * rng.standard_normal(shape) / np.sqrt(fan_in)
    return jnp.asarray(np.asarray(value, leaf.dtype))  # cast on host: no per-shape compile

  return jax.tree_util.tree_map_with_path(fill, shapes)


def fast_jit(fun, **kwargs):
  """`jax.jit` with XLA backend optimisations off: compiles ~2x faster, runs slower.

  For tests, whose run time is dominated by compiling small programs.
  """
  return jax.jit(fun, compiler_options={"xla_backend_optimization_level": 0}, **kwargs)


def peaked_params(net, seed: int = 1, free_dims: int = 4):
  """`random_params` with a strong pull towards the first id of every observation dimension but
  the last `free_dims` and towards positive rewards: searches on such a model grow deep trees
  whose children both merge and branch."""
  params = random_params(net, seed=seed)
  p = jax.tree.map(np.array, params["params"])
  p["obs_head"]["linear"]["bias"][:-free_dims, 0] += 20.0
  p["reward_head"]["logits"]["bias"] += np.array([0.0, 0.0, 0.0, 3.0, 1.5])
  return {"params": jax.tree.map(jnp.asarray, p)}
