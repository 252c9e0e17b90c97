"""The learned model with the outcome memory and the copy-and-edit head on the planner's paths:
tree nodes carry the table, and every tree token equals the full forward of its history."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.env import evaluation_set
from mbalchemy.model import inference, memory as M, testing
from mbalchemy.search.models import learned

NET = wm.WorldModel(testing.tiny_config(outcome_memory=True, copy_edit_head=True,
                                        action_features=True))
HIST, MAX_LEN = 24, 30  # Root histories cross a trial start (step 20).
CONFIG = S.SearchConfig(max_depth=4, c1=0.0, c2=1e6)
NUM_EXPANSIONS = 24
_search = testing.fast_jit(S.search, static_argnames=("model", "config", "num_expansions"))


def _params():
  return testing.peaked_params(NET)


@functools.lru_cache(maxsize=None)
def _setup():
  """Two real histories (validation episodes) of HIST and HIST - 3 tokens; one search each."""
  params = _params()
  batch = data.validation_batch(data.DatasetSpec(), 0, 2)
  obs = np.asarray(inference.as_obs_ids(batch.obs))
  rew = np.asarray(inference.as_reward_ids(batch.rewards))
  act = np.asarray(batch.actions)
  lengths = np.array([HIST, HIST - 3])
  _, cache = testing.fast_jit(functools.partial(wm.prefill, NET, max_len=MAX_LEN))(
      params, obs[:, :HIST], rew[:, :HIST], act[:, :HIST])
  cache = wm.KVCache(kv=cache.kv, length=jnp.asarray(lengths, jnp.int32))
  table = M.sequence_memory(jax.nn.one_hot(obs[:, :HIST + 1], wm.MAX_VOCAB), act[:, :HIST + 1])
  b = np.arange(2)
  root = learned.learned_root(cache, obs[b, lengths], rew[b, lengths], table[b, lengths])
  # A root made from a full cache computes the table itself (from the cache's last token).
  _, cache_0 = wm.prefill(NET, params, obs[:1, :HIST], rew[:1, :HIST], act[:1, :HIST], MAX_LEN)
  auto = learned.learned_root(cache_0, obs[:1, HIST], rew[:1, HIST])
  np.testing.assert_array_equal(auto.payload.memory, M.pack(table[:1, HIST]))
  out = _search(params, jax.random.key(0), root, learned.learned_model(NET, distinct_only=False),
                CONFIG,
                NUM_EXPANSIONS)
  return params, (obs, rew, act, lengths), jax.tree.map(np.asarray, out.tree)


def _path(tree, b, c):
  """(obs ids, reward id, action, decision node) from the root to chance node c, root first."""
  tokens = []
  while c != S.Tree.NO_PARENT:
    d = tree.chance_parent[b, c]
    tokens.append((tree.decision_payload.obs[b, d], tree.decision_payload.reward[b, d],
                   tree.chance_action[b, c], d))
    c = tree.decision_parent[b, d] if d != S.Tree.ROOT_INDEX else S.Tree.NO_PARENT
  return tokens[::-1]


@pytest.mark.slow
def test_tree_tokens_and_tables_equal_the_full_forward():
  """For every chance node: its token's K/V equals that token's in one causal forward over
  (root history + path), and the decision node's packed table equals `sequence_memory` of
  that sequence."""
  params, (obs, rew, act, lengths), tree = _setup()
  rows = []
  for b in range(2):
    for c in np.flatnonzero(tree.chance_parent[b] != S.Tree.NO_PARENT):
      rows.append((b, c, _path(tree, b, c)))
  depth = max(len(p) for _, _, p in rows)
  assert depth >= 3
  n, full_len = len(rows), HIST + depth
  seq = [np.zeros((n, full_len, 39), np.int32), np.zeros((n, full_len), np.int32),
         np.zeros((n, full_len), np.int32)]
  last = np.zeros(n, np.int64)
  for i, (b, _, tokens) in enumerate(rows):
    length = lengths[b]
    for x, src in zip(seq, (obs, rew, act)):
      x[i, :length] = src[b, :length]
    for j, (o, r, a, _) in enumerate(tokens):
      seq[0][i, length + j], seq[1][i, length + j], seq[2][i, length + j] = o, r, a
    last[i] = length + len(tokens) - 1
  _, kv = testing.fast_jit(functools.partial(wm.encode, NET))(params, *seq)
  table = np.asarray(M.sequence_memory(jax.nn.one_hot(seq[0], wm.MAX_VOCAB), seq[2]))
  idx = np.arange(n)
  stored = np.stack([tree.chance_payload[b, c] for b, c, _ in rows])
  np.testing.assert_allclose(stored, np.asarray(kv)[idx, last], rtol=0, atol=1e-5)
  nodes = [tree.decision_payload.memory[b, tokens[-1][3]] for b, _, tokens in rows]
  np.testing.assert_array_equal(np.stack(nodes), np.asarray(M.pack(table[idx, last])))
  assert len({t.tobytes() for t in nodes}) > 1  # Paths wrote different outcomes.


@pytest.mark.slow
def test_planner_with_memory_tracks_the_real_history():
  """A whole episode with the memory model: the agent's history cache equals `prefill` and
  its table equals `sequence_memory` of the real trajectory."""
  env = aenv.make_params(evaluation_set.LEVEL)
  policy = adapters.learned_planner(NET, S.SearchConfig(max_depth=2), 2)
  params = _params()
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(2), 1), env)

  @testing.fast_jit
  def play(params, states):
    act = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
    agent = jax.vmap(policy.init, in_axes=(None, 0, None))(params, jax.random.split(
        jax.random.key(0), 1), env)
    obs = jax.vmap(aenv.observation, in_axes=(0, None))(states, env)

    def body(carry, t):
      states, agent, obs, reward = carry
      a, agent = act(params, jax.random.split(jax.random.fold_in(jax.random.key(1), t), 1),
                     agent, obs, reward, t, states, env)
      new_obs, states, new_reward, _, _ = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))(
          None, states, a, env)
      return (states, agent, new_obs, new_reward), (obs, reward, a)

    (_, agent, _, _), hist = jax.lax.scan(
        body, (states, agent, obs, jnp.zeros(1)), jnp.arange(45))
    return agent, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), hist)

  agent, (obs, rew, act) = play(params, states)
  n = 44  # the cache holds tokens 0..43; the table is the one after o_44
  _, cache = wm.prefill(NET, params, obs[:, :n], rew[:, :n], act[:, :n], max_len=aenv.EPISODE_LENGTH)
  expected = learned.root_context(cache)
  for got, want in zip(agent.belief.history.keys + agent.belief.history.values, expected.keys + expected.values):
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
  ids = inference.as_obs_ids(obs)
  table = M.sequence_memory(jax.nn.one_hot(ids, wm.MAX_VOCAB), act)
  np.testing.assert_array_equal(agent.belief.memory, M.pack(table[:, n]))
  assert float(M.unpack(agent.belief.memory)[:, :M.OUTCOME_SIZE].sum()) > 0
