"""Whole searches on tiny tabular MDPs: Algorithm 1 by hand, invariants, equivalences."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import search as S
from mbalchemy.search import testing as toy

Tree = S.Tree
# LLVM -O0 makes compiles ~4x faster on CPU; the HLO (what is tested) is the same.
_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})
GAMMA = 0.9


# --- Scripted examples checked by hand (|A| = 1, so selection is forced). ---
#
# chain:  0 -(r=1)-> 1 -(r=2)-> 2 -(r=4)-> 3 -(r=0)-> 3
# branch: 4 -(r=3, p=2/3)-> 5 -(r=1)-> 7;  4 -(r=-3, p=1/3)-> 6 -(r=5)-> 7;  7 -(0)-> 7
# K = 3 systematic samples: at state 4 they are exactly [5, 5, 6] (weights 2, 0, 1).
def _hand_mdp():
  p = np.zeros((8, 1, 8), np.float32)
  r = np.zeros((8, 1, 8), np.float32)
  for s, t, rew in [(0, 1, 1), (1, 2, 2), (2, 3, 4), (3, 3, 0), (5, 7, 1), (6, 7, 5),
                    (7, 7, 0)]:
    p[s, 0, t], r[s, 0, t] = 1.0, rew
  p[4, 0, 5], p[4, 0, 6] = 2 / 3, 1 / 3
  r[4, 0, 5], r[4, 0, 6] = 3.0, -3.0
  return toy.TabularMDP(jnp.asarray(p), jnp.asarray(r))


HAND_CONFIG = S.SearchConfig(num_samples=3, discount=GAMMA, episode_length=10)


@functools.lru_cache(maxsize=None)
def _hand_search(seed):
  """Roots: chain from step 0, branch from step 0, chain from step 8 (of 10)."""
  root = S.Root(payload=jnp.array([0, 4, 0]), step=jnp.array([0, 0, 8]), context=())
  return _search(_hand_mdp(), jax.random.key(seed), root, toy.toy_model(1, True),
                 HAND_CONFIG, 3)


def _row(tree, b):
  return jax.tree.map(lambda x: np.asarray(x[b]), tree)


@pytest.mark.slow
def test_chain_backup_equals_algorithm_1_by_hand():
  t = _row(_hand_search(0).tree, 0)
  # Expansion 1: c0 at the root, r = 1.          Q0 = 1
  # Expansion 2: c1 below, r = 2; G = 1 + .9 * 2.  Q1 = 2, Q0 = (1 + 2.8) / 2 = 1.9
  # Expansion 3: c2 below, r = 4; G1 = 2 + .9 * 4 = 5.6, G0 = 1 + .9 * 5.6 = 6.04.
  #   Q2 = 4, Q1 = (2 + 5.6) / 2 = 3.8, Q0 = (1.9 * 2 + 6.04) / 3 = 3.28.
  np.testing.assert_allclose(t.chance_value, [3.28, 3.8, 4.0], rtol=1e-6)
  np.testing.assert_array_equal(t.chance_visits, [3, 2, 1])
  np.testing.assert_array_equal(t.chance_weights, [[3, 0, 0]] * 3)  # Merged.
  # c0 hangs from the root, c1 from c0's first slot (1), c2 from c1's (1 + 3).
  np.testing.assert_array_equal(t.chance_parent, [0, 1, 4])
  np.testing.assert_array_equal(t.decision_payload[[1, 4, 7]], [1, 2, 3])
  np.testing.assert_allclose(t.decision_reward[[1, 4, 7]], [1, 2, 4])
  out = _hand_search(0)
  np.testing.assert_allclose(out.root_values[0], [3.28], rtol=1e-6)
  np.testing.assert_array_equal(out.root_visits[0], [3])
  np.testing.assert_array_equal(out.action_probs[0], [1.0])


def test_horizon_terminal_backs_up_zero():
  """Root at step 8 of 10: the node at step 10 is terminal, never expanded."""
  t = _row(_hand_search(0).tree, 2)
  # Exp. 1: Q0 = 1. Exp. 2: Q1 = 2, Q0 = (1 + 1 + .9 * 2) / 2 = 1.9.
  # Exp. 3 reaches the step-10 node: nothing created; G1 = 2 + .9 * 0 = 2,
  #   G0 = 1 + .9 * 2 = 2.8: Q1 = (2 + 2) / 2 = 2, Q0 = (1.9 * 2 + 2.8) / 3 = 2.2.
  np.testing.assert_allclose(t.chance_value[:2], [2.2, 2.0], rtol=1e-6)
  np.testing.assert_array_equal(t.chance_visits[:2], [3, 2])
  assert t.chance_parent[2] == Tree.NO_PARENT
  valid = np.asarray(t.decision_parent != Tree.NO_PARENT)
  valid[0] = True
  assert t.decision_depth[valid].max() == 2  # Steps 8, 9, 10 only.


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_branch_backup_uses_the_sampled_branch_reward(seed):
  t = _row(_hand_search(seed).tree, 1)
  state = t.decision_payload
  reward = t.decision_reward
  # Expansion 1: samples [5, 5, 6] merged to weights [2, 0, 1]; r = (2*3 - 3) / 3.
  np.testing.assert_array_equal(t.chance_weights[0], [2, 0, 1])
  np.testing.assert_array_equal(state[1:4][[0, 2]], [5, 6])
  assert t.chance_parent[0] == 0 and t.decision_parent[2] == Tree.NO_PARENT
  q0 = 1.0
  # Expansion 2 at the sampled child d (state 5 or 6), reward x = R(4 -> d).
  d = t.chance_parent[1]
  assert d in (1, 3)
  x, y = reward[d], {5: 1.0, 6: 5.0}[int(state[d])]
  q0 = (q0 + x + GAMMA * y) / 2
  # Expansion 3: either below c1 (same child again) or at the other child.
  d3 = t.chance_parent[2]
  assert d3 != d  # d's only action already has its chance node c1.
  if int(state[d3]) == 7:  # Went d -> c1 -> state 7, expanded there with r = 0.
    assert d3 == 1 + 3 * 1
    q1 = (y + y + GAMMA * 0.0) / 2
    q0 = (2 * q0 + x + GAMMA * (y + GAMMA * 0.0)) / 3
    np.testing.assert_allclose(t.chance_value, [q0, q1, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(t.chance_visits, [3, 2, 1])
  else:  # The other child d3, reward x3, expanded with r = y3.
    x3, y3 = reward[d3], {5: 1.0, 6: 5.0}[int(state[d3])]
    q0 = (2 * q0 + x3 + GAMMA * y3) / 3
    np.testing.assert_allclose(t.chance_value, [q0, y, y3], rtol=1e-6)
    np.testing.assert_array_equal(t.chance_visits, [3, 1, 1])


def test_chance_child_sampled_proportionally_to_weight():
  """Expansion 2 descends to state 5 (weight 2) twice as often as to 6 (weight 1)."""
  hits = [int(_row(_hand_search(seed).tree, 1).decision_payload[
      _row(_hand_search(seed).tree, 1).chance_parent[1]]) == 5 for seed in range(150)]
  # Binomial(150, 2/3): 4 standard deviations = 0.154.
  assert abs(np.mean(hits) - 2 / 3) < 0.154


# --- A random tabular MDP: invariants and equivalences. ---

NUM_ACTIONS = 4
RANDOM_CONFIG = S.SearchConfig(num_samples=3, discount=GAMMA)  # Episode length 200.
RANDOM_E = 40


def _random_mdp(seed=0, num_states=5):
  rng = np.random.default_rng(seed)
  p = rng.dirichlet(np.ones(num_states), size=(num_states, NUM_ACTIONS))
  r = rng.choice([-1.0, 0.0, 0.5, 1.0], size=(num_states, NUM_ACTIONS, num_states))
  return toy.TabularMDP(jnp.asarray(p, jnp.float32), jnp.asarray(r, jnp.float32))


def _random_root(states, steps):
  return S.Root(payload=jnp.asarray(states, jnp.int32),
                step=jnp.asarray(steps, jnp.int32), context=())


ROOT_STATES, ROOT_STEPS = [0, 3, 1], [0, 198, 190]


@functools.lru_cache(maxsize=None)
def _random_search(seed):
  return _search(_random_mdp(), jax.random.split(jax.random.key(seed), 3),
                 _random_root(ROOT_STATES, ROOT_STEPS), toy.toy_model(NUM_ACTIONS),
                 RANDOM_CONFIG, RANDOM_E)


def _assert_trees_equal(a, b, exact=True):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    if exact or not jnp.issubdtype(x.dtype, jnp.floating):
      np.testing.assert_array_equal(x, y)
    else:
      np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_fixed_key_gives_identical_search():
  _assert_trees_equal(_random_search(0), _random_search.__wrapped__(0))
  a, b = _random_search(0).tree, _random_search(1).tree
  assert not np.array_equal(a.decision_children, b.decision_children)


@pytest.mark.slow
def test_batched_search_equals_single_searches():
  batched = _random_search(0)
  keys = jax.random.split(jax.random.key(0), 3)
  for b in range(3):
    single = _search(_random_mdp(), keys[b:b + 1],
                     _random_root(ROOT_STATES[b:b + 1], ROOT_STEPS[b:b + 1]),
                     toy.toy_model(NUM_ACTIONS), RANDOM_CONFIG, RANDOM_E)
    _assert_trees_equal(jax.tree.map(lambda x: x[b:b + 1], batched), single,
                        exact=False)


@pytest.mark.slow
def test_jit_equals_no_jit():
  root = S.Root(payload=jnp.array([0, 4, 0]), step=jnp.array([0, 0, 8]), context=())
  eager = S.search(_hand_mdp(), jax.random.key(0), root, toy.toy_model(1, True),
                   HAND_CONFIG, 3)
  _assert_trees_equal(_hand_search(0), eager, exact=False)


def _valid_nodes(t):
  dec = np.asarray(t.decision_parent != Tree.NO_PARENT)
  dec[Tree.ROOT_INDEX] = True
  return dec, np.asarray(t.chance_parent != Tree.NO_PARENT)


@pytest.mark.parametrize("b", [0, 1, 2])
def test_horizon_respected(b):
  t = _row(_random_search(0).tree, b)
  dec, cha = _valid_nodes(t)
  steps = ROOT_STEPS[b] + t.decision_depth
  assert steps[dec].max() <= 200
  assert steps[t.chance_parent[cha]].max() <= 199  # Nothing expanded at step 200.
  if ROOT_STEPS[b] == 198:
    assert t.decision_depth[dec].max() == 2
    assert cha.sum() < RANDOM_E  # Some expansions hit the horizon.


@pytest.mark.slow
def test_trial_horizon_ends_the_lookahead_at_the_root_trial():
  """horizon="trial" (trials of 20 steps): from steps 15, 198 and 190 nothing is expanded at
  or beyond steps 20, 200 and 200, and the first tree reaches that cut (depth 5)."""
  import dataclasses
  config = dataclasses.replace(RANDOM_CONFIG, horizon="trial", trial_length=20)
  roots = [15, 198, 190]
  out = _search(_random_mdp(), jax.random.split(jax.random.key(0), 3),
                _random_root(ROOT_STATES, roots), toy.toy_model(NUM_ACTIONS), config, RANDOM_E)
  for b, (root_step, end) in enumerate(zip(roots, [20, 200, 200])):
    t = _row(out.tree, b)
    dec, cha = _valid_nodes(t)
    steps = root_step + t.decision_depth
    assert steps[dec].max() <= end
    assert steps[t.chance_parent[cha]].max() <= end - 1
  first = _row(out.tree, 0)
  dec, _ = _valid_nodes(first)
  assert first.decision_depth[dec].max() == 5  # Reached: the cut binds, not the budget.
  assert config.horizon_end(45) == 60 and config.horizon_end(199) == 200
  with pytest.raises(ValueError, match="horizon='year'"):
    dataclasses.replace(config, horizon="year")


def test_tree_structure_invariants():
  out = _random_search(0)
  np.testing.assert_array_equal(out.root_visits.sum(-1), RANDOM_E)
  for b in range(3):
    t = _row(out.tree, b)
    dec, cha = _valid_nodes(t)
    for c in np.flatnonzero(cha):
      parent = t.chance_parent[c]
      assert dec[parent]
      assert t.decision_children[parent, t.chance_action[c]] == c
      slots = 1 + c * 3 + np.arange(3)
      w = t.chance_weights[c]
      assert w.sum() == 3
      np.testing.assert_array_equal(dec[slots], w > 0)
      np.testing.assert_array_equal(t.decision_depth[slots[w > 0]],
                                    t.decision_depth[parent] + 1)
      # Merged samples are distinct: no two kept children share a state.
      kept = t.decision_payload[slots[w > 0]]
      assert len(set(kept.tolist())) == len(kept)
    linked = t.decision_children[dec]
    assert set(linked[linked != Tree.UNVISITED].tolist()) == set(np.flatnonzero(cha))


def test_visits_and_values_satisfy_the_backup_recursion():
  """Far from the horizon (no terminal visits), for every chance node c:

    N(c) = 1 + sum_{d child of c} sum_a N(d, a)
    N(c) Q(c) = r(c) + sum_d [M_d r(d) + gamma sum_a N(d, a) Q(d, a)],
  with M_d = sum_a N(d, a): the first visit backs up r(c); every later one goes
  through a child d, gaining r(d) + gamma * (the return backed up at d).
  """
  t = _row(_random_search(0).tree, 0)
  dec, cha = _valid_nodes(t)
  n = np.where(t.decision_children >= 0, t.chance_visits[t.decision_children], 0)
  q = np.where(t.decision_children >= 0, t.chance_value[t.decision_children], 0.0)
  for c in np.flatnonzero(cha):
    slots = 1 + c * 3 + np.arange(3)
    slots = slots[dec[slots]]
    m = n[slots].sum(-1)
    assert t.chance_visits[c] == 1 + m.sum()
    total = t.chance_reward[c] + np.sum(m * t.decision_reward[slots]
                                        + GAMMA * (n[slots] * q[slots]).sum(-1))
    np.testing.assert_allclose(t.chance_visits[c] * t.chance_value[c], total,
                               rtol=1e-5, atol=1e-5)


def test_bad_inputs_raise_clear_errors():
  mdp, model = _random_mdp(), toy.toy_model(NUM_ACTIONS)
  root = _random_root(ROOT_STATES, ROOT_STEPS)
  with pytest.raises(ValueError, match="num_expansions"):
    S.search(mdp, jax.random.key(0), root, model, RANDOM_CONFIG, 0)
  with pytest.raises(ValueError, match="root.step"):
    S.search(mdp, jax.random.key(0), root._replace(step=jnp.int32(0)), model,
             RANDOM_CONFIG, 2)
  with pytest.raises(ValueError, match="leading batch axis"):
    S.search(mdp, jax.random.key(0), root._replace(payload=jnp.zeros(2, jnp.int32)),
             model, RANDOM_CONFIG, 2)
  with pytest.raises(ValueError, match=r"root.step contains \[200\]"):
    S.search(mdp, jax.random.key(0), root._replace(step=jnp.array([0, 200, 5])), model,
             RANDOM_CONFIG, 2)
  with pytest.raises(ValueError, match="key"):
    S.search(mdp, jax.random.split(jax.random.key(0), 2), root, model, RANDOM_CONFIG, 2)


# --- The model protocol: ancestors' chance payloads and the root context. ---

PATH_MODEL_DEPTH = 5


def _path_expand(params, key, root_context, node, action, num_samples):
  """A model whose decision payload records the action path from the root.

  Chance payload: the action. Decision payload: (actions from the stored
  payload, actions rebuilt from `ancestor_chance`, root context seen).
  """
  del params, key
  from_payload, _, _ = node.payload
  from_ancestors = jnp.where(node.ancestor_mask, node.ancestor_chance, -1)
  child = (from_payload.at[node.depth].set(action), from_ancestors, root_context)
  tile = lambda x: jnp.broadcast_to(x, (num_samples,) + jnp.shape(x))
  return S.Expansion(child_payloads=jax.tree.map(tile, child),
                     rewards=jnp.zeros(num_samples), chance_payload=action,
                     merge_keys=tile(child[0]))


PATH_MODEL = S.SearchModel(
    num_actions=2, expand=_path_expand,
    init_chance_payload=lambda params, ctx: jnp.int32(0))


@pytest.mark.slow
def test_expand_sees_its_ancestors_chance_payloads_and_root_context():
  d = PATH_MODEL_DEPTH
  empty = -jnp.ones((2, d), jnp.int32)
  context = jnp.array([1000, 2000])
  root = S.Root(payload=(empty, empty, context), step=jnp.zeros(2, jnp.int32),
                context=context)
  config = S.SearchConfig(num_samples=2, max_depth=d)
  out = _search((), jax.random.key(0), root, PATH_MODEL, config, 80)
  for b in range(2):
    t = _row(out.tree, b)
    dec, cha = _valid_nodes(t)
    assert t.decision_depth[dec].max() == d  # The depth cut-off is reached, not passed.
    assert cha.sum() < 80
    for node in np.flatnonzero(dec)[1:]:
      actions, c = [], t.decision_parent[node]
      while c != Tree.NO_PARENT:  # Walk up to the root.
        actions.append(t.chance_action[c])
        parent = t.chance_parent[c]
        c = t.decision_parent[parent] if parent != Tree.ROOT_INDEX else Tree.NO_PARENT
      actions = actions[::-1]
      depth = t.decision_depth[node]
      assert len(actions) == depth
      seq, seen, ctx = (x[node] for x in t.decision_payload)
      np.testing.assert_array_equal(seq, actions + [-1] * (d - depth))
      np.testing.assert_array_equal(seen, actions[:-1] + [-1] * (d - depth + 1))
      assert ctx == context[b]
      np.testing.assert_array_equal(t.chance_payload[cha], t.chance_action[cha])


def test_model_returning_wrong_shapes_gets_a_clear_error():
  def bad_expand(params, key, root_context, node, action, num_samples):
    return S.Expansion(child_payloads=jnp.zeros(num_samples, jnp.int32),
                       rewards=jnp.zeros(num_samples + 1), chance_payload=(),
                       merge_keys=jnp.zeros(num_samples))

  model = S.SearchModel(num_actions=2, expand=bad_expand,
                        init_chance_payload=S.no_chance_payload)
  root = S.Root(payload=jnp.zeros(1, jnp.int32), step=jnp.zeros(1, jnp.int32), context=())
  with pytest.raises(ValueError, match=r"rewards with shape \(4,\); expected \(3,\)"):
    jax.eval_shape(lambda: S.search((), jax.random.key(0), root, model,
                                    S.SearchConfig(), 2))
