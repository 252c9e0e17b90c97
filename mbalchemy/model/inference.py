"""Pure functions around `WorldModel`: init, training loss, and the inference
API for planning (single-token step, sampling, log-probs; the batched KV cache
of the histories is in `cache`).

Every function takes the (unbound, hashable) `model` first, then `params`;
bind it with `functools.partial` and `jax.jit` / `jax.vmap` the rest.

Inputs may be values or ids, told apart by dtype: floating obs/rewards are
values (encoded with `encoding.encode_obs` / `encode_reward`), integer ones are
ids. Actions are always int in [0, 40). Outside of tracing, a bad value raises
`ValueError` (naming index, dimension, value and the expected set); under
jit/vmap it turns the affected outputs into NaN (never a silent category).

Timing convention: token t = (o_t, r_t, a_t) (r_0 = 0) yields e_t, which
predicts (o_{t+1}, r_{t+1}).

Planner tree cache (Transformer backbone). One token's K/V ("token_kv") is
`[num_layers, 2, num_heads, head_dim]` (2 = K, V); a context is token-major,
`[L, num_layers, 2, num_heads, head_dim]` with a `bool[L]` mask. A tree node
stores only its own token_kv; to expand a node at depth d below a root whose
history cache holds n tokens:

    context_kv   = concat([root_kv [L_root, ...], ancestors_kv [D, ...]], 0)
    context_mask = concat([arange(L_root) < n, ancestor_valid [D]], 0)
    e, token_kv  = step(model, params, obs, reward, action, context_kv,
                        context_mask, position=n + d)

where ancestors_kv gathers the node array `[N, num_layers, 2, H, Dh]` at the
node's ancestor indices (root-side first or any order: attention does not
depend on the order of context entries) and `d` is the number of ancestors.
`cache.cache_context(cache)` returns the root's (context_kv, context_mask).
"""

from __future__ import annotations

import functools
from typing import Optional

import numpy as np
import jax
import jax.numpy as jnp
import chex
from flax import struct

from mbalchemy.model import conditioning
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model.world_model import WorldModel

_DUMMY_T = 2


def traced(x) -> bool:
  return isinstance(x, jax.core.Tracer)


def _dtype(x):
  return x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype


def _as_ids(x, encode_checked, encode, check_ids, what: str) -> jax.Array:
  """Values (float) or ids (int) -> int32 ids; eager inputs are checked, traced ones give -1."""
  dtype = _dtype(x)
  if jnp.issubdtype(dtype, jnp.floating):
    if not traced(x):
      return jnp.asarray(encode_checked(np.asarray(x)))
    return encode(x)[0]
  if jnp.issubdtype(dtype, jnp.integer):
    if not traced(x):
      check_ids(x)
    return jnp.asarray(x, jnp.int32)
  raise ValueError(f"{what} must be float values or int ids, got dtype {dtype}")


def as_obs_ids(obs) -> jax.Array:
  """obs values (float) or ids (int) [..., 39] -> int32 ids (-1 where invalid under tracing)."""
  return _as_ids(obs, enc.encode_obs_checked, enc.encode_obs, enc.check_obs_ids, "obs")


def as_reward_ids(reward) -> jax.Array:
  """reward values (float) or ids (int) [...] -> int32 ids (-1 where invalid under tracing)."""
  return _as_ids(reward, enc.encode_reward_checked, enc.encode_reward, enc.check_reward_ids, "rewards")


def as_actions(actions) -> jax.Array:
  """Checks (outside tracing) and casts actions to int32."""
  if not traced(actions):
    enc.check_actions(actions)
  elif not jnp.issubdtype(actions.dtype, jnp.integer):
    raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
  return jnp.asarray(actions, jnp.int32)


def _rngs(dropout_key):
  return None if dropout_key is None else {"dropout": dropout_key}


# ---------------------------------------------------------------------------- training


@functools.partial(jax.jit, static_argnums=0)
def init_params(model: WorldModel, key: jax.Array):
  """Initial parameters ({'params': ...}) of `model`.

  Jitted: the initialisers and the dummy forward pass compile as one program instead of being
  dispatched op by op, each op compiled on its own (smoke model 7.6 s against 2.7 s on one
  core, `cpu_icl` 12.0 s against 4.7 s, 2026-12-23)."""
  o = jnp.zeros((1, _DUMMY_T, enc.OBS_DIM), jnp.int32)
  z = jnp.zeros((1, _DUMMY_T), jnp.int32)
  if model.config.value_head or model.config.belief_head:  # Module paths fix each init.
    return model.init(key, o, z, z, o, method=WorldModel.with_values)
  return model.init(key, o, z, z, o)


def apply(model: WorldModel, params, obs, rewards, actions, next_obs, *,
          dropout_key: Optional[jax.Array] = None):
  """Teacher-forced logits of a batch of sequences.

  Args:
    model, params: the world model.
    obs: [B, T, 39] o_0..o_{T-1} (values or ids).
    rewards: [B, T] r_0..r_{T-1} (values or ids).
    actions: int[B, T] a_0..a_{T-1}.
    next_obs: [B, T, 39] o_1..o_T (values or ids).
    dropout_key: None for evaluation mode (no dropout), else a PRNG key for
      training-mode dropout.

  Returns:
    obs_logits float32[B, T, 39, V] (-inf on padded categories),
    reward_logits float32[B, T, 5].
  """
  obs_ids, next_ids = as_obs_ids(obs), as_obs_ids(next_obs)
  reward_ids, actions = as_reward_ids(rewards), as_actions(actions)
  chex.assert_rank([obs_ids, next_ids, reward_ids, actions], [3, 3, 2, 2])
  chex.assert_equal_shape([obs_ids, next_ids])
  chex.assert_equal_shape([reward_ids, actions, obs_ids[..., 0]])
  return model.apply(params, obs_ids, reward_ids, actions, next_ids,
                     deterministic=dropout_key is None, rngs=_rngs(dropout_key))


@struct.dataclass
class SequenceNLL:
  """Negative log-likelihoods in nats of each predicted (o_{t+1}, r_{t+1})."""

  obs: jax.Array  # [B, T, 39] per observation dimension
  reward: jax.Array  # [B, T]
  total: jax.Array  # [B, T] = obs.sum(-1) + reward (the paper's unit per step)


def nll_from_logits(obs_logits, reward_logits, next_obs_ids, next_reward_ids) -> SequenceNLL:
  """NLL of targets under logits.

  Args:
    obs_logits: [..., 39, V] (-inf on padded categories).
    reward_logits: [..., 5].
    next_obs_ids: int[..., 39] target ids (NaN NLL where out of vocabulary).
    next_reward_ids: int[...] target ids.

  Returns:
    SequenceNLL with leading shape [...].
  """
  obs_lp = jax.nn.log_softmax(obs_logits.astype(jnp.float32), axis=-1)
  safe = jnp.clip(next_obs_ids, 0, enc.MAX_VOCAB - 1)
  # One-hot selection instead of take_along_axis: its gradient is elementwise, not a scatter.
  obs_nll = -jnp.where(jax.nn.one_hot(safe, enc.MAX_VOCAB, dtype=bool), obs_lp, 0.0).sum(-1)
  obs_nll = jnp.where(enc.obs_ids_valid(next_obs_ids), obs_nll, jnp.nan)
  rew_lp = jax.nn.log_softmax(reward_logits.astype(jnp.float32), axis=-1)
  rsafe = jnp.clip(next_reward_ids, 0, enc.NUM_REWARDS - 1)
  rew_nll = -jnp.where(jax.nn.one_hot(rsafe, enc.NUM_REWARDS, dtype=bool), rew_lp, 0.0).sum(-1)
  rew_valid = (next_reward_ids >= 0) & (next_reward_ids < enc.NUM_REWARDS)
  rew_nll = jnp.where(rew_valid, rew_nll, jnp.nan)
  return SequenceNLL(obs=obs_nll, reward=rew_nll, total=obs_nll.sum(-1) + rew_nll)


def sequence_nll(model: WorldModel, params, obs, rewards, actions, *,
                 dropout_key: Optional[jax.Array] = None) -> SequenceNLL:
  """Per-step NLL of whole trajectories (the training loss before averaging).

  Args:
    model, params: the world model.
    obs: [B, T + 1, 39] o_0..o_T (values or ids).
    rewards: [B, T + 1] r_0..r_T, r_0 = 0 (values or ids).
    actions: int[B, T] a_0..a_{T-1}.
    dropout_key: None (evaluation) or a key (training-mode dropout).

  Returns:
    SequenceNLL with obs [B, T, 39], reward [B, T], total [B, T]: nats of
    (o_{t+1}, r_{t+1}) given the history up to token t.
  """
  obs_ids, reward_ids, actions = _trajectory_ids(obs, rewards, actions)
  obs_logits, reward_logits = model.apply(
      params, obs_ids[:, :-1], reward_ids[:, :-1], actions, obs_ids[:, 1:],
      deterministic=dropout_key is None, rngs=_rngs(dropout_key))
  return nll_from_logits(obs_logits, reward_logits, obs_ids[:, 1:], reward_ids[:, 1:])


def sequence_nll_and_values(model: WorldModel, params, obs, rewards, actions, *,
                            dropout_key: Optional[jax.Array] = None, detach_values: bool = False):
  """`sequence_nll` and the value / belief heads (`ModelConfig.value_head`, `belief_head`) in
  one forward.

  Returns:
    (SequenceNLL, heads): `WorldModel.with_values`' dict ("value" float32[B, T]: entry t
    estimates the revealed value of the state after a_t; "belief": `belief.Factors` of
    logits); `detach_values` stops their gradients at e_t.
  """
  obs_ids, reward_ids, actions = _trajectory_ids(obs, rewards, actions)
  obs_logits, reward_logits, heads = model.apply(
      params, obs_ids[:, :-1], reward_ids[:, :-1], actions, obs_ids[:, 1:],
      deterministic=dropout_key is None, detach_values=detach_values, rngs=_rngs(dropout_key),
      method=WorldModel.with_values)
  return nll_from_logits(obs_logits, reward_logits, obs_ids[:, 1:], reward_ids[:, 1:]), heads


def _trajectory_ids(obs, rewards, actions):
  obs_ids, reward_ids, actions = as_obs_ids(obs), as_reward_ids(rewards), as_actions(actions)
  chex.assert_rank([obs_ids, reward_ids, actions], [3, 2, 2])
  b, t1 = reward_ids.shape
  if obs_ids.shape[:2] != (b, t1) or actions.shape != (b, t1 - 1):
    raise ValueError(f"expected obs [B, T+1, 39], rewards [B, T+1], actions [B, T]; got "
                     f"{obs_ids.shape}, {reward_ids.shape}, {actions.shape}")
  return obs_ids, reward_ids, actions


# ---------------------------------------------------------------------------- inference


def encode(model: WorldModel, params, obs, rewards, actions):
  """Full causal forward (no dropout): [B, T, 39], [B, T], [B, T] ->
  (e float32[B, T, E], kv [B, T, num_layers, 2, H, Dh] or None for the GRU backbone)."""
  return model.apply(params, as_obs_ids(obs), as_reward_ids(rewards), as_actions(actions),
                     method=WorldModel.encode)


def step(model: WorldModel, params, obs, reward, action, context_kv, context_mask, position,
         memory=None):
  """One token against an explicit K/V context (Transformer; unbatched, vmap it).

  Args:
    model, params: the world model.
    obs: [39] o_t (values or ids).
    reward: [] r_t (value or id).
    action: int[] a_t.
    context_kv: [L, num_layers, 2, H, Dh] K/V of the tokens before t.
    context_mask: bool[L], True for real context entries.
    position: int[] t, the absolute position of this token.
    memory: the conditioning's state after this token, for a model with one (the outcome
      memory's table: [MEMORY_SIZE] in {0, 1}, or
      packed uint32[WORDS]; `memory.update`).

  Returns:
    e_t float32[E], token_kv [num_layers, 2, H, Dh].
  """
  chex.assert_rank([context_kv, context_mask], [5, 1])
  return model.apply(params, as_obs_ids(obs), as_reward_ids(reward), as_actions(action),
                     context_kv, context_mask, position, as_memory(memory),
                     method=WorldModel.step)


def as_memory(memory):
  """None, a {0, 1} table [..., MEMORY_SIZE] or a packed one uint32[..., WORDS] -> float32 table."""
  if memory is None:
    return None
  if memory.dtype == jnp.uint32:
    return memory_lib.unpack(memory)
  return jnp.asarray(memory, jnp.float32)


def sample_next(model: WorldModel, params, key: jax.Array, e_t: jax.Array, num_samples: int, *,
                obs=None, action=None, memory=None):
  """K draws of (o_{t+1}, r_{t+1}) from one encoding (unbatched; vmap for more).

  Args:
    key: PRNG key.
    e_t: float32[E].
    num_samples: K (static).
    obs, action, memory: for an observation head that reads the token, o_t's ids [39], a_t []
      and the conditioning's state after token t (`head_context`); ignored otherwise.

  Returns:
    next_obs ids int32[K, 39] (dimensions drawn in order, each conditioned on
    the drawn earlier ones) and next_reward ids int32[K]; `encoding.decode_obs`
    / `decode_reward` give the values.
  """
  chex.assert_rank(e_t, 1)
  obs, action = _head_ids(model, obs, action)
  return model.apply(params, e_t, key, num_samples, obs, action, as_memory(memory),
                     method=WorldModel.sample)


def _head_ids(model, obs, action):
  if not conditioning.head_reads_token(model.config):
    return None, None
  if obs is None or action is None:
    raise ValueError("this model's observation head reads the last token "
                     "(conditioning.head_reads_token): it needs obs= (o_t) and action= (a_t); "
                     "see head_context")
  return as_obs_ids(obs), as_actions(action)


def log_prob(model: WorldModel, params, e_t, next_obs, next_reward, *, obs=None, action=None,
             memory=None) -> jax.Array:
  """log p(o_{t+1}, r_{t+1} | e_t) in nats.

  Args:
    e_t: float32[..., E].
    next_obs: [..., 39] (values or ids); next_reward: [...] (values or ids),
      with the same leading shape as e_t.
    obs, action, memory: as in `sample_next`, with e_t's leading shape.

  Returns:
    float32[...]: sum over the 39 dimensions and the reward.
  """
  next_ids, rew_ids = as_obs_ids(next_obs), as_reward_ids(next_reward)
  chex.assert_equal_shape_prefix([e_t, next_ids], e_t.ndim - 1)
  obs, action = _head_ids(model, obs, action)
  obs_logits = model.apply(params, e_t, next_ids, obs, action, as_memory(memory),
                           method=WorldModel.obs_logits)
  reward_logits = model.apply(params, e_t, method=WorldModel.reward_logits)
  return -nll_from_logits(obs_logits, reward_logits, next_ids, rew_ids).total
