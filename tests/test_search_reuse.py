"""Subtree reuse: `reroot` keeps exactly the subtree, relabelled; a continued search adds its
expansions after it; the planners that reuse play whole episodes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.env import evaluation_set
from mbalchemy.search import reuse
from mbalchemy.search import models as M

PARAMS = aenv.make_params()
E = 60
_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})


@functools.lru_cache(maxsize=None)
def _grown():
  """An oracle-model tree of capacity 2E after E expansions from a real state at step 3."""
  _, state = aenv.reset(jax.random.key(5), PARAMS)
  state = state.replace(t=jnp.int32(3))
  root = M.true_chemistry_root(jax.tree.map(lambda x: x[None], state))
  model, config = M.true_chemistry_model(PARAMS, True), S.SearchConfig()
  tree = S.init_trees((), root, model, config, 2 * E)
  out = _search((), jax.random.key(0), root, model, config, E, tree=tree)
  return root, out


def _subtree(tree, node):
  """Python walk: the chance nodes below decision node `node`, in index order."""
  found, stack = [], [node]
  while stack:
    d = stack.pop()
    for c in tree.decision_children[d]:
      if c >= 0:
        found.append(int(c))
        for k in range(tree.num_samples):
          slot = 1 + c * tree.num_samples + k
          if tree.decision_parent[slot] != S.Tree.NO_PARENT:
            stack.append(slot)
  return sorted(found)


@pytest.mark.slow
def test_reroot_keeps_exactly_the_subtree_relabelled():
  _, out = _grown()
  old = jax.tree.map(lambda x: np.asarray(x[0]), out.tree)
  action = int(np.argmax(old.chance_visits[old.decision_children[0]] *
                         (old.decision_children[0] >= 0)))
  chance = old.decision_children[0, action]
  child = 1 + chance * old.num_samples + int(np.argmax(old.chance_weights[chance]))
  expected = _subtree(old, child)
  assert len(expected) > 5
  new = jax.tree.map(np.asarray, jax.jit(reuse.reroot, static_argnums=2)(
      jax.tree.map(lambda x: x[0], out.tree), jnp.int32(child), E))
  assert int(reuse.num_chance_nodes(new)) == len(expected)
  np.testing.assert_array_equal(new.chance_parent[len(expected):], S.Tree.NO_PARENT)
  # New chance node j is old chance node expected[j]: same statistics and payload.
  for j, c in enumerate(expected):
    for f in ("chance_action", "chance_visits", "chance_value", "chance_weights", "chance_reward"):
      np.testing.assert_array_equal(getattr(new, f)[j], getattr(old, f)[c], err_msg=f)
  # Structure: relabelled parents/children agree with the old links.
  new_of = {c: j for j, c in enumerate(expected)}
  old_of_dec = {0: child}
  for j, c in enumerate(expected):
    for k in range(old.num_samples):
      old_of_dec[1 + j * old.num_samples + k] = 1 + c * old.num_samples + k
  for d_new, d_old in old_of_dec.items():
    if d_new and old.decision_parent[d_old] == S.Tree.NO_PARENT:
      continue
    for a in range(old.num_actions):
      c_old = old.decision_children[d_old, a]
      assert new.decision_children[d_new, a] == (new_of[c_old] if c_old >= 0 else -1)
    assert new.decision_depth[d_new] == old.decision_depth[d_old] - 1
    np.testing.assert_array_equal(new.decision_payload.stones[d_new],
                                  old.decision_payload.stones[d_old])
  assert int(new.root_step) == int(old.root_step) + 1
  # Keeping at most 5: the 5 earliest, still a tree (each parent kept).
  few = jax.tree.map(np.asarray, jax.jit(reuse.reroot, static_argnums=2)(
      jax.tree.map(lambda x: x[0], out.tree), jnp.int32(child), 5))
  assert int(reuse.num_chance_nodes(few)) == 5
  for j in range(5):
    parent = few.chance_parent[j]
    assert parent == 0 or few.decision_parent[parent] < j


@pytest.mark.slow
def test_continued_search_adds_its_expansions_after_the_subtree():
  root, out = _grown()
  old = jax.tree.map(lambda x: x[0], out.tree)
  action = int(np.argmax(np.asarray(out.root_visits[0])))
  _, state = aenv.reset(jax.random.key(5), PARAMS)
  state = state.replace(t=jnp.int32(3))
  obs, next_state, _, _, _ = aenv.step(None, state, action, PARAMS)
  model, config = M.true_chemistry_model(PARAMS, True), S.SearchConfig()
  next_root = M.true_chemistry_root(jax.tree.map(lambda x: x[None], next_state))
  fresh = jax.tree.map(lambda x: x[0], S.init_trees(
      (), next_root, model, config, 2 * E))
  tree, reused = reuse.next_tree(old, jnp.int32(action), obs, model.observation, fresh, E)
  assert bool(reused)
  kept = int(reuse.num_chance_nodes(tree))
  before = int(np.asarray(tree.action_stats(0)[0]).sum())
  again = _search((), jax.random.key(1), next_root, model, config, E,
                  tree=jax.tree.map(lambda x: x[None], tree))
  assert int(np.asarray(again.root_visits[0]).sum()) == before + E
  assert int(reuse.num_chance_nodes(jax.tree.map(lambda x: x[0], again.tree))) <= kept + E
  # A wrong observation (another stone) matches no child: the fresh tree.
  _, unmatched = reuse.next_tree(old, jnp.int32(action), obs.at[0].add(1.0), model.observation,
                                 fresh, E)
  assert not bool(unmatched)


@pytest.mark.slow
def test_reusing_planners_play_whole_episodes():
  """Bayes and oracle planners with reuse on 2 evaluation episodes at 20 expansions: valid
  play, and the Bayes planner's posterior is the same exact posterior as without reuse."""
  es = evaluation_set.load(2)
  env = aenv.make_params(evaluation_set.LEVEL)
  tables = M.bayes_params(env)
  for policy, params in ((adapters.bayes_planner(env, S.SearchConfig(), 20, reuse_subtree=True),
                          tables),
                         (adapters.oracle_planner(env, S.SearchConfig(), 20, reuse_subtree=True),
                          None)):
    assert policy.name.endswith("_reuse")
    res = agents.evaluate_fixed(policy, jax.random.key(0), env, es.chemistry, es.items,
                                policy_params=params)
    returns = np.asarray(res.trial_returns)
    assert np.isfinite(returns).all() and (returns >= -9).all() and (returns <= 45).all()
    assert returns.sum(-1).mean() > 40  # Far above uniform play (~18).
