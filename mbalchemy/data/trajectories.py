"""Uniform-random-policy trajectories as a pure function of (seed, episode index).

A dataset of N episodes is an *index space*: episode i of split s is
`generate(split_key(seed, s), [i])`, computed on the device inside the
training step (no disk, no host transfer). The training split samples indices
in [0, N) (the paper's finite dataset; N = None draws from [0, 2^31), an
"infinite" stream); the validation split is a different key stream, so it
never overlaps the training episodes whatever N is.

Timing convention (shared with `mbalchemy.model`): o_0 is the reset
observation and r_0 = 0; a_t is taken after o_t and yields (o_{t+1}, r_{t+1}).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy import env as aenv
from mbalchemy.env import optimum

TRAIN, VALIDATION = 0, 1
INFINITE_RANGE = 2**31 - 1


@struct.dataclass
class Trajectories:
  """A batch of whole episodes."""
  obs: chex.Array      # float32[B, 201, 39]: o_0 .. o_200.
  rewards: chex.Array  # float32[B, 201]: r_0 = 0, r_1 .. r_200.
  actions: chex.Array  # int32[B, 200]: a_0 .. a_199.
  # The episodes' hidden chemistries (generated batches; None when read from files): for
  # diagnostics (e.g. `experiments/diagnose_world_model.py --mode=oracle_input`), never a model
  # input.
  chemistry: Optional[aenv.Chemistry] = None
  # float32[B, 200] with `generate(..., value_discount=)`: entry t is
  # `mbalchemy.env.optimum.trial_value` of the state after a_t under the episode's chemistry
  # (the value head's training target; never a model input), None otherwise.
  values: Optional[chex.Array] = None

  @property
  def batch_size(self) -> int:
    return self.actions.shape[0]


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  """Which episodes a dataset holds. Hashable (usable as a jit static argument)."""
  seed: int = 0
  level: str = aenv.DEFAULT_LEVEL
  num_episodes: int | None = 1_000_000  # Training episodes; None = infinite stream.

  def __post_init__(self):
    aenv.make_params(self.level)  # Validates the level name.
    if self.num_episodes is not None and not 1 <= self.num_episodes <= INFINITE_RANGE:
      raise ValueError(f"num_episodes={self.num_episodes}: expected None (infinite) or an int in "
                       f"[1, {INFINITE_RANGE}]")

  @property
  def env_params(self) -> aenv.EnvParams:
    return aenv.make_params(self.level)

  def split_key(self, split: int) -> chex.PRNGKey:
    return jax.random.fold_in(jax.random.key(self.seed), split)


def generate(key: chex.PRNGKey, indices: chex.Array, env_params: aenv.EnvParams,
             value_discount: float | None = None) -> Trajectories:
  """Episodes `indices` (int[B]) of the stream `key` under the uniform random policy; with
  `value_discount`, also the revealed value of every state after a step (`Trajectories.values`)."""

  def one(index):
    k_reset, k_act = jax.random.split(jax.random.fold_in(key, index))
    obs0, state = aenv.reset(k_reset, env_params)
    actions = jax.random.randint(k_act, (aenv.EPISODE_LENGTH,), 0, env_params.num_actions)
    return obs0, state, actions

  obs0, states, actions = jax.vmap(one)(indices)
  vstep = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))

  def body(states, a):
    obs, states, reward, _, _ = vstep(None, states, a, env_params)
    if value_discount is None:
      return states, (obs, reward, ())
    return states, (obs, reward, jax.vmap(lambda s: optimum.trial_value(s, value_discount))(states))

  _, (obs, rewards, values) = jax.lax.scan(body, states, actions.T)
  obs = jnp.concatenate([obs0[:, None], jnp.moveaxis(obs, 0, 1)], axis=1)
  rewards = jnp.concatenate([jnp.zeros((indices.shape[0], 1)), rewards.T], axis=1)
  return Trajectories(obs=obs, rewards=rewards.astype(jnp.float32), actions=actions.astype(jnp.int32),
                      chemistry=states.chemistry,
                      values=None if value_discount is None else values.T.astype(jnp.float32))


def train_indices(spec: DatasetSpec, step, batch_size: int) -> chex.Array:
  """int32[batch_size]: training episode indices of optimisation step `step`
  (uniform with replacement over the N training episodes; a pure function of step)."""
  high = INFINITE_RANGE if spec.num_episodes is None else spec.num_episodes
  key = jax.random.fold_in(jax.random.fold_in(jax.random.key(spec.seed), 1000), step)
  return jax.random.randint(key, (batch_size,), 0, high)


def train_batch(spec: DatasetSpec, step, batch_size: int,
                value_discount: float | None = None) -> Trajectories:
  """The training batch of step `step` (jit-able; generate on the device)."""
  return generate(spec.split_key(TRAIN), train_indices(spec, step, batch_size), spec.env_params,
                  value_discount)


def validation_batch(spec: DatasetSpec, start: int, batch_size: int,
                     value_discount: float | None = None) -> Trajectories:
  """Validation episodes [start, start + batch_size) (a stream disjoint from training)."""
  return generate(spec.split_key(VALIDATION), start + jnp.arange(batch_size), spec.env_params,
                  value_discount)
