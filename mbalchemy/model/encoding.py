"""Categorical encoding of observations and rewards (paper §2.3, "encoding E").

Every one of the 39 observation dimensions gets its own small vocabulary: the
union of its value sets with and without perceptual rotation
(`constants.obs_value_sets`), so one vocabulary serves both levels. The reward
vocabulary is `constants.REWARD_VALUES` (-3, -1, 0, 1, 15).

Layouts:
  * per-dimension ids: `ids[..., d]` in `[0, OBS_VOCAB_SIZES[d])`, int32;
  * padded tables: `OBS_VALUES[d, k]` is the value of id `k` of dimension `d`
    for `k < OBS_VOCAB_SIZES[d]` and NaN beyond; `OBS_VOCAB_MASK[d, k]` marks the
    real entries. Logits are `[..., 39, MAX_VOCAB]` with impossible categories
    set to -inf;
  * global ids: `OBS_OFFSETS[d] + ids[..., d]` number all (dimension, value)
    pairs in `[0, OBS_VOCAB_TOTAL)` (165); the observation head's GRU reads its
    input as a row of a table indexed by them.
The model's input layer is a dense layer on the concatenated padded one-hots
`[..., 39 * MAX_VOCAB]` (padding columns are never active).

Two encoders per quantity:
  * `encode_obs` / `encode_reward`: jit-able, return `(ids, valid)`; an entry
    that matches no vocabulary value gets id -1 and `valid=False` (never a
    silent category; the model turns the outputs of a token with id -1, and of
    every later token, into NaN, see `WorldModel`);
  * `encode_obs_checked` / `encode_reward_checked`: host-side NumPy, raise
    `ValueError` naming the offending index, dimension, value and the
    expected set.
Values match a vocabulary entry within `MATCH_TOL` (thirds are float32).
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp

from mbalchemy.env import constants

MATCH_TOL = 1e-4
OBS_DIM = constants.OBS_DIM  # 39
NUM_ACTIONS = constants.NUM_ACTIONS  # 40


def _obs_vocabularies() -> list[np.ndarray]:
  """Sorted union of the rotation=False and rotation=True value sets, per dim."""
  plain = constants.obs_value_sets(False)
  rot = constants.obs_value_sets(True)
  vocabs = []
  for a, b in zip(plain, rot):
    values = np.unique(np.concatenate([a, b]).astype(np.float32))
    # np.unique merges only exact duplicates; the sets are exact float32 values.
    assert np.all(np.diff(values) > 10 * MATCH_TOL), values
    vocabs.append(values)
  return vocabs


OBS_VOCABS: tuple[np.ndarray, ...] = tuple(_obs_vocabularies())  # 39 x [n_d]
OBS_VOCAB_SIZES = np.array([len(v) for v in OBS_VOCABS], np.int32)  # [39]
MAX_VOCAB = int(OBS_VOCAB_SIZES.max())  # 7
OBS_OFFSETS = np.concatenate([[0], np.cumsum(OBS_VOCAB_SIZES)[:-1]]).astype(np.int32)  # [39]
OBS_VOCAB_TOTAL = int(OBS_VOCAB_SIZES.sum())  # 165

OBS_VALUES = np.full((OBS_DIM, MAX_VOCAB), np.nan, np.float32)  # [39, V]
OBS_VOCAB_MASK = np.zeros((OBS_DIM, MAX_VOCAB), bool)  # [39, V]
for _d, _v in enumerate(OBS_VOCABS):
  OBS_VALUES[_d, : len(_v)] = _v
  OBS_VOCAB_MASK[_d, : len(_v)] = True
del _d, _v
for _a in (OBS_VOCAB_SIZES, OBS_OFFSETS, OBS_VALUES, OBS_VOCAB_MASK, *OBS_VOCABS):
  _a.setflags(write=False)  # shared tables: read-only
del _a

REWARD_VALUES = np.array(constants.REWARD_VALUES, np.float32)  # [5] (a read-only copy)
REWARD_VALUES.setflags(write=False)
NUM_REWARDS = len(REWARD_VALUES)  # 5
ZERO_REWARD_ID = int(np.flatnonzero(REWARD_VALUES == 0.0)[0])  # r_0 = 0.


def _match(x, table, mask):
  """Id of the table entry within MATCH_TOL of x, or -1; x[..., D], table[D, V]."""
  hit = (jnp.abs(x[..., None] - table) < MATCH_TOL) & mask  # [..., D, V]
  valid = hit.any(-1)
  ids = jnp.where(valid, jnp.argmax(hit, -1), -1).astype(jnp.int32)
  return ids, valid


def encode_obs(obs: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Observation values -> per-dimension ids (jit-able).

  Args:
    obs: float[..., 39] observation values.

  Returns:
    ids: int32[..., 39], -1 where the value is in no vocabulary entry.
    valid: bool[..., 39], False exactly where ids == -1.
  """
  obs = jnp.asarray(obs, jnp.float32)
  if obs.shape[-1:] != (OBS_DIM,):
    raise ValueError(f"obs must have shape [..., {OBS_DIM}], got {obs.shape}")
  return _match(obs, jnp.asarray(OBS_VALUES), jnp.asarray(OBS_VOCAB_MASK))


def decode_obs(ids: jax.Array) -> jax.Array:
  """Per-dimension ids int[..., 39] -> float32[..., 39] values (NaN if invalid)."""
  ids = jnp.asarray(ids)
  if ids.shape[-1:] != (OBS_DIM,):
    raise ValueError(f"obs ids must have shape [..., {OBS_DIM}], got {ids.shape}")
  valid = (ids >= 0) & (ids < OBS_VOCAB_SIZES)
  table = jnp.broadcast_to(jnp.asarray(OBS_VALUES), ids.shape + (MAX_VOCAB,))
  values = jnp.take_along_axis(table, jnp.clip(ids, 0, MAX_VOCAB - 1)[..., None], -1)[..., 0]
  return jnp.where(valid, values, jnp.nan)


def encode_reward(reward: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Reward values -> ids (jit-able).

  Args:
    reward: float[...] reward values.

  Returns:
    ids: int32[...], -1 where the value is not in REWARD_VALUES.
    valid: bool[...], False exactly where ids == -1.
  """
  reward = jnp.asarray(reward, jnp.float32)
  hit = jnp.abs(reward[..., None] - jnp.asarray(REWARD_VALUES)) < MATCH_TOL  # [..., 5]
  valid = hit.any(-1)
  return jnp.where(valid, jnp.argmax(hit, -1), -1).astype(jnp.int32), valid


def decode_reward(ids: jax.Array) -> jax.Array:
  """Reward ids int[...] -> float32[...] values (NaN if out of range)."""
  ids = jnp.asarray(ids)
  valid = (ids >= 0) & (ids < NUM_REWARDS)
  return jnp.where(valid, jnp.asarray(REWARD_VALUES)[jnp.clip(ids, 0, NUM_REWARDS - 1)], jnp.nan)


def obs_ids_valid(ids: jax.Array) -> jax.Array:
  """bool[..., 39]: whether each id is inside its dimension's vocabulary."""
  return (ids >= 0) & (ids < jnp.asarray(OBS_VOCAB_SIZES))


def global_obs_ids(ids: jax.Array) -> jax.Array:
  """Per-dimension ids int[..., 39] -> global ids int32[..., 39] in [0, 165)."""
  return (ids + jnp.asarray(OBS_OFFSETS)).astype(jnp.int32)


# ----------------------------------------------------------------------------
# Host-side checked encoders (NumPy; raise on any out-of-vocabulary value).


def _first_bad(valid: np.ndarray) -> tuple[int, ...]:
  return tuple(int(i) for i in np.argwhere(~valid)[0])


def encode_obs_checked(obs) -> np.ndarray:
  """Observation values -> ids, raising on any out-of-vocabulary value.

  Args:
    obs: array-like float[..., 39].

  Returns:
    int32[..., 39] ids.

  Raises:
    ValueError: naming the first offending index, its dimension, its value
      and the expected value set of that dimension.
  """
  obs = np.asarray(obs, np.float32)
  if obs.shape[-1:] != (OBS_DIM,):
    raise ValueError(f"obs must have shape [..., {OBS_DIM}], got {obs.shape}")
  hit = (np.abs(obs[..., None] - OBS_VALUES) < MATCH_TOL) & OBS_VOCAB_MASK
  valid = hit.any(-1)
  if not valid.all():
    idx = _first_bad(valid)
    d = idx[-1]
    raise ValueError(
        f"observation value {float(obs[idx])} at index {idx} (dimension {d}) is not in "
        f"the vocabulary of dimension {d}: expected one of "
        f"{[float(v) for v in OBS_VOCABS[d]]} (tolerance {MATCH_TOL}); "
        f"{int((~valid).sum())} invalid entries in total")
  return np.argmax(hit, -1).astype(np.int32)


def encode_reward_checked(reward) -> np.ndarray:
  """Reward values -> int32 ids, raising ValueError on any value not in REWARD_VALUES."""
  reward = np.asarray(reward, np.float32)
  hit = np.abs(reward[..., None] - REWARD_VALUES) < MATCH_TOL
  valid = hit.any(-1)
  if not valid.all():
    idx = _first_bad(valid)
    raise ValueError(
        f"reward value {float(reward[idx])} at index {idx} is not in the reward vocabulary: "
        f"expected one of {[float(v) for v in REWARD_VALUES]} (tolerance {MATCH_TOL})")
  return np.argmax(hit, -1).astype(np.int32)


def check_obs_ids(ids) -> None:
  """Raise ValueError if any per-dimension id is outside its vocabulary."""
  ids = np.asarray(ids)
  if ids.shape[-1:] != (OBS_DIM,):
    raise ValueError(f"obs ids must have shape [..., {OBS_DIM}], got {ids.shape}")
  valid = (ids >= 0) & (ids < OBS_VOCAB_SIZES)
  if not valid.all():
    idx = _first_bad(valid)
    d = idx[-1]
    raise ValueError(f"observation id {int(ids[idx])} at index {idx} (dimension {d}) is out "
                     f"of range: expected 0 <= id < {int(OBS_VOCAB_SIZES[d])}")


def check_reward_ids(ids) -> None:
  """Raise ValueError if any reward id is outside [0, NUM_REWARDS)."""
  ids = np.asarray(ids)
  valid = (ids >= 0) & (ids < NUM_REWARDS)
  if not valid.all():
    idx = _first_bad(valid)
    raise ValueError(f"reward id {int(ids[idx])} at index {idx} is out of range: "
                     f"expected 0 <= id < {NUM_REWARDS}")


def check_actions(actions) -> None:
  """Raise ValueError if any action is outside [0, NUM_ACTIONS) or not an integer."""
  actions = np.asarray(actions)
  if not np.issubdtype(actions.dtype, np.integer):
    raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
  valid = (actions >= 0) & (actions < NUM_ACTIONS)
  if not valid.all():
    idx = _first_bad(valid)
    raise ValueError(f"action {int(actions[idx])} at index {idx} is out of range: "
                     f"expected 0 <= action < {NUM_ACTIONS}")
