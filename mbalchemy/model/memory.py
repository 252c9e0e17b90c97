"""Outcome memory: what every potion colour has done so far in the episode (one input switch).

Inside an episode the dynamics are a fixed function of (potion colour, stone's perceived
features): dipping a stone with features f into a potion of colour c always gives the same f'
(the chemistry is fixed, spec §5), and a stone with features f always shows the same reward
indicator. So everything the history says about the chemistry is in two tables:

* outcomes[c, f, :]: for each colour c (6) and each perceived stone f (27 keys: three feature
  ids in {-1, 0, +1}, so the rotation levels fit too), the one-hot features [3, 3] of the stone
  that the dip produced (all zeros while no such dip has been seen): 6 x 27 x 9 = 1,458 bits;
* indicators[f, :]: the one-hot reward indicator (4) seen on a stone with features f
  (27 x 4 = 108 bits).

`ModelConfig.outcome_memory` gives token t the two tables as they stand after o_t (cumulative
ORs of one-hot events, a causal function of tokens 0..t: no hidden information), plus three
reads keyed on a_t: the entry of the colour and stone a_t selects, every entry of that colour,
and every entry of its paired colour (colours 2p and 2p+1 act on the same latent axis in
opposite directions, spec §3.4). The table is written by fixed rules and read by the network:
the attention no longer has to learn to find "the last time this colour was used"; what is left
to learn is the inference (what an entry implies for the entries not yet seen).

Used items carry out-of-range ids (spec §7), whose restricted one-hots are zero, so a dip with a
used stone or potion writes nothing, and neither does a cauldron action or the no-op. The
transition into a trial start (o_t shows fresh items) writes no outcome.

State for the single-token paths (KV cache, planner tree): the [MEMORY_SIZE] table after a
token; `update` adds one transition.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import constants as C
from mbalchemy.model import encoding as enc
from mbalchemy.model import selection

NUM_COLOURS = C.NUM_POTION_TYPES  # 6
FEATURE_IDS = 3  # ids 0..2 of a stone feature: -1, 0, +1 (id 3 is the used value 2).
NUM_KEYS = FEATURE_IDS ** 3  # 27 perceived stones.
INDICATOR_IDS = 4  # -1, -1/3, 1/3, 1 (id 4 is the used value 2).
OUTCOME_SIZE = NUM_COLOURS * NUM_KEYS * 3 * FEATURE_IDS  # 1,458
INDICATOR_SIZE = NUM_KEYS * INDICATOR_IDS  # 108
MEMORY_SIZE = OUTCOME_SIZE + INDICATOR_SIZE  # 1,566
# Token features: the tables, the exact entry, the colour's row, the paired colour's row.
FEATURE_SIZE = MEMORY_SIZE + 3 * FEATURE_IDS + 2 * NUM_KEYS * 3 * FEATURE_IDS  # 2,061

# Colour c <-> its pair c ^ 1.
_PAIR = np.eye(NUM_COLOURS, dtype=np.float32)[np.arange(NUM_COLOURS) ^ 1]


def _stone_key(features_onehot):
  """[..., 3, V] one-hot feature ids -> [..., 27] one-hot key (zeros for a used stone)."""
  f = features_onehot[..., :FEATURE_IDS]  # ids 0..2 only
  key = jnp.einsum("...a,...b,...c->...abc", f[..., 0, :], f[..., 1, :], f[..., 2, :])
  return key.reshape(key.shape[:-3] + (NUM_KEYS,))


def _selection(obs_onehot, actions):
  """The items a_t selects in o_t: colour [..., 6], stone key [..., 27], stone one-hot [..., 3]."""
  stone, potion, _ = selection.action_slots(actions, obs_onehot.dtype)
  stones, potions = selection._split(obs_onehot)  # [..., 3, 5, V], [..., 12, 2, V]
  picked_stone = jnp.einsum("...s,...sfv->...fv", stone, stones)
  colour = jnp.einsum("...p,...pv->...v", potion, potions[..., 0, :])[..., :NUM_COLOURS]
  return colour, _stone_key(picked_stone[..., :3, :]), stone


def _indicator_events(obs_onehot):
  """[..., 108]: key x indicator of every existing stone of o."""
  stones, _ = selection._split(obs_onehot)
  keys = _stone_key(stones[..., :3, :])  # [..., 3, 27]
  ind = stones[..., 3, :INDICATOR_IDS]  # [..., 3, 4]
  ev = jnp.einsum("...sk,...si->...ki", keys, ind)
  return ev.reshape(ev.shape[:-2] + (INDICATOR_SIZE,))


def _outcome_events(prev_onehot, prev_actions, obs_onehot, not_start):
  """[..., 1458]: the dip a_{t-1} made, read from o_{t-1} and o_t (zeros if none)."""
  colour, key, stone = _selection(prev_onehot, prev_actions)
  stones, _ = selection._split(obs_onehot)
  after = jnp.einsum("...s,...sfv->...fv", stone, stones)[..., :3, :FEATURE_IDS]  # [..., 3, 3]
  ev = jnp.einsum("...c,...k,...fv->...ckfv", colour, key, after)
  ev = ev * not_start[..., None, None, None, None].astype(ev.dtype)
  return ev.reshape(ev.shape[:-4] + (OUTCOME_SIZE,))


def _not_trial_start(positions):
  return (jnp.asarray(positions) % C.STEPS_PER_TRIAL) != 0


@jax.jit  # Called on concrete arrays too (prefill, tests): one program, not op by op.
def sequence_memory(obs_onehot: jax.Array, actions: jax.Array) -> jax.Array:
  """The tables after each token of whole sequences.

  Args:
    obs_onehot: [..., T, 39, V] one-hot ids of o_0..o_{T-1} (token t at position t).
    actions: int[..., T] a_0..a_{T-1}.

  Returns:
    [..., T, MEMORY_SIZE] in {0, 1}: entry t holds the outcomes of transitions 1..t and the
    indicators of o_0..o_t.
  """
  def shift(x, axis_from_end):  # x_{t-1} at t, zeros at t = 0.
    axis = x.ndim - axis_from_end
    pad = [(0, 0)] * x.ndim
    pad[axis] = (1, 0)
    return jnp.pad(jax.lax.slice_in_dim(x, 0, x.shape[axis] - 1, axis=axis), pad)

  t = obs_onehot.shape[-3]
  outcomes = _outcome_events(shift(obs_onehot, 3), shift(actions, 1), obs_onehot,
                             _not_trial_start(jnp.arange(t)))
  events = jnp.concatenate([outcomes, _indicator_events(obs_onehot)], axis=-1)
  return jnp.minimum(jnp.cumsum(events, axis=-2), 1.0)


def update(memory: jax.Array, prev_onehot, prev_action, obs_onehot, position) -> jax.Array:
  """The table after token t from the table after token t-1 (single-token paths).

  Args:
    memory: [..., MEMORY_SIZE] after token t-1 (zeros before token 0).
    prev_onehot: [..., 39, V] o_{t-1} (anything at t = 0: a trial start writes no outcome).
    prev_action: int[...] a_{t-1}.
    obs_onehot: [..., 39, V] o_t.
    position: int[...] t.

  Returns:
    [..., MEMORY_SIZE] after token t; equal to `sequence_memory(...)[..., t, :]`.
  """
  outcomes = _outcome_events(prev_onehot, prev_action, obs_onehot, _not_trial_start(position))
  events = jnp.concatenate([outcomes, _indicator_events(obs_onehot)], axis=-1)
  return jnp.minimum(jnp.maximum(memory.astype(events.dtype), events), 1.0)


def update_ids(packed: jax.Array, prev_obs_ids, prev_action, obs_ids, position) -> jax.Array:
  """`update` on a packed table and per-dimension ids: the table after token t, [..., MEMORY_SIZE]
  (what the KV cache, the planner and the tree's expansions carry forward; `pack` it to store)."""
  onehot = lambda ids: jax.nn.one_hot(ids, enc.MAX_VOCAB)
  return update(unpack(packed), onehot(prev_obs_ids), prev_action, onehot(obs_ids), position)



def update_packed(packed: jax.Array, prev_obs_ids, prev_action, obs_ids, position) -> jax.Array:
  """`pack(update_ids(...))` without the float table: the (at most 6) bits the transition sets,
  ORed into the words (unbatched in the items; vmap it). The planner's tree stores packed
  tables, and an expansion that does not read its children's tables needs no more.

  Args:
    packed: uint32[WORDS] the table after token t-1.
    prev_obs_ids, obs_ids: int[39] o_{t-1}, o_t; prev_action: int[] a_{t-1}; position: int[] t.

  Returns:
    uint32[WORDS], equal to `pack(update_ids(packed, prev_obs_ids, prev_action, obs_ids,
    position))`.
  """
  prev, now = (jnp.asarray(x, jnp.int32) for x in (prev_obs_ids, obs_ids))
  stones = lambda ids: ids[:C.NUM_STONES * C.STONE_FEATURES].reshape(C.NUM_STONES, -1)  # [3, 5]

  def key_of(features):  # [..., 3] ids -> key in [0, 27), valid iff every id is in [0, 3)
    ok = jnp.all((features >= 0) & (features < FEATURE_IDS), axis=-1)
    key = (features[..., 0] * FEATURE_IDS + features[..., 1]) * FEATURE_IDS + features[..., 2]
    return key, ok

  # Outcome: colour c of potion p, key k of stone s before the dip, its features v_f after.
  a = jnp.asarray(prev_action, jnp.int32) - 1
  s, r = a // C.ACTIONS_PER_STONE, a % C.ACTIONS_PER_STONE
  dip = (a >= 0) & (r >= 1) & _not_trial_start(position)
  s = jnp.clip(s, 0, C.NUM_STONES - 1)
  colour = prev[C.NUM_STONES * C.STONE_FEATURES + C.POTION_FEATURES * jnp.clip(r - 1, 0, C.NUM_POTIONS - 1)]
  key, key_ok = key_of(stones(prev)[s, :3])
  after = stones(now)[s, :3]  # [3]
  outcome_ok = dip & (colour >= 0) & (colour < NUM_COLOURS) & key_ok
  # Entry (c, k, f, v) of the [6, 27, 3, 3] outcome table, for the features f = 0, 1, 2.
  outcome_bits = ((colour * NUM_KEYS + key) * 3 + jnp.arange(3)) * FEATURE_IDS + after
  outcome_ok = outcome_ok & (after >= 0) & (after < FEATURE_IDS)
  # Indicators: the key and indicator id of every stone of o_t.
  keys, keys_ok = key_of(stones(now)[:, :3])
  indicator = stones(now)[:, 3]
  indicator_bits = OUTCOME_SIZE + keys * INDICATOR_IDS + indicator  # [3]
  indicator_ok = keys_ok & (indicator >= 0) & (indicator < INDICATOR_IDS)
  bits = jnp.concatenate([outcome_bits, indicator_bits])  # [6]
  ok = jnp.concatenate([outcome_ok, indicator_ok])
  word = jnp.where(ok, bits // 32, -1)
  one = jnp.left_shift(jnp.uint32(1), (bits % 32).astype(jnp.uint32))
  hits = jnp.where(word[None, :] == jnp.arange(WORDS)[:, None], one[None, :], jnp.uint32(0))
  return packed | jax.lax.reduce(hits, jnp.uint32(0), jax.lax.bitwise_or, (1,))


def _outcome_table(memory):
  return memory[..., :OUTCOME_SIZE].reshape(memory.shape[:-1] + (NUM_COLOURS, NUM_KEYS, 9))


def exact_outcome(memory: jax.Array, obs_onehot: jax.Array, actions: jax.Array) -> jax.Array:
  """The recorded outcome of the dip a_t makes, one-hot features [..., 3, 3] (zeros if unseen)."""
  colour, key, _ = _selection(obs_onehot, actions)
  exact = jnp.einsum("...c,...k,...ckf->...f", colour, key, _outcome_table(memory))
  return exact.reshape(exact.shape[:-1] + (3, FEATURE_IDS))


def token_features(memory: jax.Array, obs_onehot: jax.Array, actions: jax.Array):
  """What token t gets: the tables and their reads keyed on a_t.

  Args:
    memory: [..., MEMORY_SIZE] after token t.
    obs_onehot: [..., 39, V] o_t.
    actions: int[...] a_t.

  Returns:
    features [..., FEATURE_SIZE]; exact [..., 3, 3]: the recorded outcome (one-hot features)
    of the dip a_t makes, zeros if that colour has never been used on such a stone.
  """
  colour, key, _ = _selection(obs_onehot, actions)
  table = _outcome_table(memory)
  row = jnp.einsum("...c,...ckf->...kf", colour, table)
  pair = jnp.einsum("...c,...ckf->...kf", colour @ jnp.asarray(_PAIR, colour.dtype), table)
  exact = jnp.einsum("...k,...kf->...f", key, row)
  flat = lambda x: x.reshape(x.shape[:-2] + (-1,))
  features = jnp.concatenate([memory.astype(colour.dtype), exact, flat(row), flat(pair)], -1)
  return features, exact.reshape(exact.shape[:-1] + (3, FEATURE_IDS))


def indicator_table(memory: jax.Array) -> jax.Array:
  """[..., MEMORY_SIZE] -> [..., 27, 4]: the one-hot indicator seen on each perceived stone."""
  return memory[..., OUTCOME_SIZE:].reshape(memory.shape[:-1] + (NUM_KEYS, INDICATOR_IDS))


def stone_keys(obs_onehot: jax.Array) -> jax.Array:
  """[..., 39, V] -> [..., 3, 27]: each stone slot's perceived-stone key (zeros if used)."""
  stones, _ = selection._split(obs_onehot)
  return _stone_key(stones[..., :3, :])


# ---------------------------------------------------------------------------- packed state

WORDS = -(-MEMORY_SIZE // 32)  # 49 uint32 words hold the table (planner tree payloads).


def pack(memory: jax.Array) -> jax.Array:
  """[..., MEMORY_SIZE] in {0, 1} -> uint32[..., WORDS] (bit i of word w is entry 32 w + i)."""
  bits = jnp.pad(memory > 0.5, [(0, 0)] * (memory.ndim - 1) + [(0, WORDS * 32 - MEMORY_SIZE)])
  bits = bits.reshape(memory.shape[:-1] + (WORDS, 32)).astype(jnp.uint32)
  return jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def unpack(words: jax.Array, dtype=jnp.float32) -> jax.Array:
  """uint32[..., WORDS] -> [..., MEMORY_SIZE] in {0, 1} (the inverse of `pack`)."""
  bits = (words[..., None] >> jnp.arange(32, dtype=jnp.uint32)) & 1
  return bits.reshape(words.shape[:-1] + (WORDS * 32,))[..., :MEMORY_SIZE].astype(dtype)
