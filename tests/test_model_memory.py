"""The outcome memory (`mbalchemy.model.memory`): a hand-written reference, the single-token
update, packing, and what the table promises (a recorded outcome is the outcome)."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import data
from mbalchemy.env import constants as C
from mbalchemy.model import encoding as enc
from mbalchemy.model import inference, memory as M, selection


@pytest.fixture(scope="module")
def episodes():
  b = data.validation_batch(data.DatasetSpec(), 0, 6)
  return np.asarray(inference.as_obs_ids(b.obs)), np.asarray(b.actions)


def _reference(obs, actions):
  """Loops over steps with plain Python indexing: the tables after each token, [T, 1566]."""
  t_len = actions.shape[0]
  out = np.zeros((6, 27, 3, 3), np.float32)
  ind = np.zeros((27, 4), np.float32)
  tables = []
  key = lambda f: f[0] * 9 + f[1] * 3 + f[2] if max(f) < 3 else None
  for t in range(t_len):
    o = obs[t]
    for s in range(3):
      f = o[5 * s:5 * s + 3]
      if key(f) is not None and o[5 * s + 3] < 4:
        ind[key(f), o[5 * s + 3]] = 1
    if t > 0 and t % 20:
      a = actions[t - 1] - 1
      prev = obs[t - 1]
      if a >= 0 and a % 13:
        s, p = a // 13, a % 13 - 1
        colour = prev[15 + 2 * p]
        k = key(prev[5 * s:5 * s + 3])
        if colour < 6 and k is not None:
          after = o[5 * s:5 * s + 3]
          for j in range(3):
            if after[j] < 3:
              out[colour, k, j, after[j]] = 1
    tables.append(np.concatenate([out.ravel(), ind.ravel()]))
  return np.stack(tables)


@pytest.mark.slow
def test_sequence_memory_equals_hand_written_loop(episodes):
  obs, actions = episodes
  onehot = jax.nn.one_hot(obs[:, :-1], enc.MAX_VOCAB)
  got = np.asarray(jax.jit(M.sequence_memory)(onehot, actions))
  for i in range(obs.shape[0]):
    np.testing.assert_array_equal(got[i], _reference(obs[i, :-1], actions[i]))
  assert got[:, -1, :M.OUTCOME_SIZE].sum() > 0  # something was recorded


@pytest.mark.slow
def test_update_chain_equals_sequence_memory_and_packing_round_trips(episodes):
  obs, actions = episodes
  onehot = jax.nn.one_hot(obs[:, :-1], enc.MAX_VOCAB)
  full = M.sequence_memory(onehot, actions)

  @jax.jit
  def chain(onehot, actions):
    def body(carry, xs):
      packed, prev_oh, prev_a = carry
      oh, a, t = xs
      table = M.update(M.unpack(packed), prev_oh, prev_a, oh, t)
      return (M.pack(table), oh, a), table
    b = onehot.shape[0]
    carry = (jnp.zeros((b, M.WORDS), jnp.uint32), jnp.zeros_like(onehot[:, 0]),
             jnp.zeros((b,), jnp.int32))
    xs = (jnp.swapaxes(onehot, 0, 1), actions.T, jnp.arange(actions.shape[1]))
    _, tables = jax.lax.scan(body, carry, xs)
    return jnp.swapaxes(tables, 0, 1)

  np.testing.assert_array_equal(chain(onehot, actions), full)
  bits = (np.random.default_rng(0).random((4, M.MEMORY_SIZE)) < 0.3).astype(np.float32)
  packed = M.pack(jnp.asarray(bits))
  assert packed.shape == (4, M.WORDS) and packed.dtype == jnp.uint32
  np.testing.assert_array_equal(M.unpack(packed), bits)



def test_the_packed_update_sets_the_bits_of_the_float_update(episodes):
  """`update_packed` (the tree's children) chained over real episodes gives the packed tables of
  the hand-written reference; on random ids (used items, no-ops, cauldron actions, trial
  starts, a random earlier table) it equals `pack(update_ids(...))` word for word."""
  obs, actions = episodes
  for b in range(2):
    packed, tables = jnp.zeros((M.WORDS,), jnp.uint32), []
    step = jax.jit(M.update_packed)
    for t in range(40):
      packed = step(packed, obs[b, max(t - 1, 0)], actions[b, max(t - 1, 0)], obs[b, t], t)
      tables.append(packed)
    np.testing.assert_array_equal(np.stack(tables), np.asarray(
        M.pack(jnp.asarray(_reference(obs[b, :40], actions[b, :40])))))
  from mbalchemy.model import testing  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(4)
  n = 2000
  prev, now = (jnp.asarray(testing.random_obs_ids(rng, (n,))) for _ in range(2))
  acts, pos = jnp.asarray(rng.integers(0, 40, n)), jnp.asarray(rng.integers(0, 200, n))
  earlier = jax.vmap(M.pack)(jnp.asarray((rng.random((n, M.MEMORY_SIZE)) < 0.05), jnp.float32))
  fast = jax.jit(jax.vmap(M.update_packed))(earlier, prev, acts, now, pos)
  slow = jax.jit(jax.vmap(lambda *x: M.pack(M.update_ids(*x))))(earlier, prev, acts, now, pos)
  np.testing.assert_array_equal(fast, slow)
  assert int(jnp.any(fast != earlier, axis=1).sum()) > n // 2  # the transitions write bits

@pytest.mark.slow
def test_a_recorded_outcome_is_the_outcome(episodes):
  """The dynamics are a function of (colour, perceived stone) within an episode: wherever the
  table holds an entry for a_t's dip, o_{t+1} shows exactly that stone; and a table never holds
  two values of one feature."""
  obs, actions = episodes
  onehot = jax.nn.one_hot(obs[:, :-1], enc.MAX_VOCAB)
  table = M.sequence_memory(onehot, actions)
  _, exact = M.token_features(table, onehot, actions)
  stone, _, _ = selection.action_slots(actions)
  stones_next, _ = selection._split(jax.nn.one_hot(obs[:, 1:], enc.MAX_VOCAB))
  after = np.asarray(jnp.einsum("...s,...sfv->...fv", stone, stones_next)[..., :3, :3])
  exact = np.asarray(exact)
  known = (exact.sum((-1, -2)) == 3) & ((np.arange(1, C.EPISODE_LENGTH + 1) % 20) != 0)
  assert known.mean() > 0.1
  np.testing.assert_array_equal(after[known], exact[known])
  outcomes = np.asarray(table[..., :M.OUTCOME_SIZE]).reshape(table.shape[:2] + (6, 27, 3, 3))
  assert outcomes.sum(-1).max() == 1
  assert np.isin(exact.sum((-1, -2)), [0, 3]).all()


def test_token_features_reads_the_colour_and_its_pair():
  """Hand-placed entries: colour 2's row, its pair 3's row and the exact entry."""
  table = np.zeros((6, 27, 3, 3), np.float32)
  table[2, 13, :, 1] = 1  # colour 2 on stone (0, 0, 0) ids -> (0, 0, 0) unchanged
  table[3, 5, 0, 2] = 1
  memory = jnp.asarray(np.concatenate([table.ravel(), np.zeros(M.INDICATOR_SIZE)]), jnp.float32)
  obs = np.zeros(enc.OBS_DIM, np.int32)
  obs[0:3] = 1  # stone 0 has feature ids (1, 1, 1): key 13
  obs[15 + 2 * 4] = 2  # potion slot 4 has colour 2
  action = jnp.int32(1 + 1 + 4)  # stone 0 into potion 4
  feats, exact = M.token_features(memory, jax.nn.one_hot(obs, enc.MAX_VOCAB), action)
  assert feats.shape == (M.FEATURE_SIZE,)
  np.testing.assert_array_equal(exact, table[2, 13])
  row = feats[M.MEMORY_SIZE + 9:M.MEMORY_SIZE + 9 + 243].reshape(27, 9)
  pair = feats[M.MEMORY_SIZE + 9 + 243:].reshape(27, 9)
  np.testing.assert_array_equal(row, table[2].reshape(27, 9))
  np.testing.assert_array_equal(pair, table[3].reshape(27, 9))
  # A cauldron action selects no potion: every read is zero.
  feats, exact = M.token_features(memory, jax.nn.one_hot(obs, enc.MAX_VOCAB), jnp.int32(1))
  assert float(jnp.abs(feats[M.MEMORY_SIZE:]).sum()) == 0 and float(exact.sum()) == 0


@pytest.mark.slow
def test_memory_head_sampling_is_the_inverse_cdf_of_its_teacher_forced_logits():
  """With the copy-and-edit head and the memory (whose indicator lookup reads the features
  drawn just before), each drawn id is the inverse-CDF draw of the teacher-forced logits of
  the drawn sequence itself, with the same uniforms: the sampler and the training head are one
  distribution. The lookup is live: another indicator table changes those logits."""
  from mbalchemy import prng
  from mbalchemy.model import testing
  import mbalchemy.model as wm
  net = wm.WorldModel(testing.tiny_config(outcome_memory=True, copy_edit_head=True))
  params = testing.random_params(net, seed=2, scale=1.5)
  rng = np.random.default_rng(3)
  obs = jnp.asarray(testing.random_obs_ids(rng, (1,))[0])
  memory = jnp.asarray((rng.random(M.MEMORY_SIZE) < 0.5).astype(np.float32))
  other = memory.at[M.OUTCOME_SIZE:].set(0.0)
  action = jnp.int32(1 + 13 + 1 + 3)  # stone 1 into potion 3
  e = jax.random.normal(jax.random.key(0), (net.config.embed_dim,))
  k, key = 512, jax.random.key(5)

  @jax.jit
  def run(memory, other):
    ids, _ = net.apply(params, e, key, k, obs, action, memory, method=wm.WorldModel.sample)
    logits = lambda m: net.apply(
        params, jnp.broadcast_to(e, (k, e.shape[0])), ids, jnp.broadcast_to(obs, (k, 39)),
        jnp.broadcast_to(action, (k,)), jnp.broadcast_to(m, (k, M.MEMORY_SIZE)),
        method=wm.WorldModel.obs_logits)
    u = prng.uniforms(key, (k, enc.OBS_DIM + 1))[:, :enc.OBS_DIM]
    redraw = prng.categorical(logits(memory), u)
    return ids, redraw, jnp.abs(logits(memory) - logits(other))

  ids, redraw, diff = map(np.asarray, run(memory, other))
  np.testing.assert_array_equal(redraw, ids)
  ind_dims = [5 * s + 3 for s in range(3)]
  finite = np.isfinite(diff)
  assert diff[:, ind_dims][finite[:, ind_dims]].max() > 1e-3
  other_dims = [d for d in range(enc.OBS_DIM) if d not in ind_dims and d < 4]
  assert np.nanmax(np.where(finite[:, other_dims], diff[:, other_dims], 0)) < 1e-6
