"""The oracle model: every edge of the tree is a real `mbalchemy.env.step`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.search import models as M

PARAMS = aenv.make_params()
NUM_EXPANSIONS = 40
# LLVM -O0 makes compiles ~4x faster on CPU; the HLO (what is tested) is the same.
_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})


_step = jax.jit(jax.vmap(lambda s, a: aenv.step(jax.random.key(0), s, a, PARAMS)))
_observe = jax.jit(jax.vmap(lambda s: aenv.observation(s, PARAMS)))


@jax.jit
def _real_states():
  """Two real states: a fresh episode (t = 0) and, after 19 no-ops (action 0),
  the last step of trial 0 (t = 19)."""
  _, fresh = aenv.reset(jax.random.key(7), PARAMS)
  noop = lambda _, s: aenv.step(jax.random.key(0), s, 0, PARAMS)[1]
  later = jax.lax.fori_loop(0, 19, noop, fresh)
  return jax.tree.map(lambda a, b: jnp.stack([a, b]), fresh, later)


@functools.lru_cache(maxsize=None)
def _roots_and_search():
  states = _real_states()
  out = _search((), jax.random.key(3), M.true_chemistry_root(states),
                M.true_chemistry_model(PARAMS, False), S.SearchConfig(), NUM_EXPANSIONS)
  return states, out


def test_the_true_chemistry_roots_are_certain():
  """The oracle model knows the chemistry: every root's support is 1, so
  `SearchConfig.max_backup_support` switches all its searches."""
  root = M.true_chemistry_root(_real_states())
  np.testing.assert_array_equal(root.support, [1, 1])
  np.testing.assert_array_equal(root.step, [0, 19])


@pytest.mark.slow
def test_tree_children_are_env_steps():
  """For every chance node (parent d, action a) and every kept sample k:
  child_k = env.step(d, a) up to the items of trials after d's (resampled)."""
  _, out = _roots_and_search()
  tree = jax.tree.map(np.asarray, out.tree)
  b, c = np.nonzero(tree.chance_parent != S.Tree.NO_PARENT)
  parent_idx = tree.chance_parent[b, c]
  parents = jax.tree.map(lambda x: x[b, parent_idx], tree.decision_payload)
  obs, expected, reward, _, info = jax.tree.map(
      np.asarray, _step(parents, jnp.asarray(tree.chance_action[b, c])))
  trial = parents.t // aenv.STEPS_PER_TRIAL
  new_trial = info["new_trial"]
  weights = tree.chance_weights[b, c]  # [n, K]
  # Deterministic within a trial: the K samples merge into one child.
  np.testing.assert_array_equal(weights[~new_trial], [[3, 0, 0]] * (~new_trial).sum())
  # At a trial boundary the K draws of the next trial differ.
  assert np.all(np.count_nonzero(weights[new_trial], axis=1) == 3)
  assert new_trial.sum() >= 3 and (~new_trial).sum() >= NUM_EXPANSIONS

  for k in range(3):
    kept = weights[:, k] > 0
    slot = 1 + 3 * c + k
    child = jax.tree.map(lambda x: x[b, slot], tree.decision_payload)
    np.testing.assert_array_equal(tree.decision_reward[b, slot][kept], reward[kept])
    for name in ("t", "stone_exists", "potion_exists"):
      np.testing.assert_array_equal(getattr(child, name)[kept],
                                    getattr(expected, name)[kept], err_msg=name)
    for x, y in zip(jax.tree.leaves(child.chemistry), jax.tree.leaves(expected.chemistry)):
      np.testing.assert_array_equal(x[kept], y[kept])
    # Items of the trials up to d's own are never redrawn.
    rows = np.arange(aenv.NUM_TRIALS)[None, :] <= trial[:, None]  # [n, 10]
    for x, y in zip(jax.tree.leaves(child.items), jax.tree.leaves(parents.items)):
      np.testing.assert_array_equal(np.where(rows[..., None], x, 0)[kept],
                                    np.where(rows[..., None], y, 0)[kept])
    same = kept & ~new_trial
    np.testing.assert_array_equal(child.stones[same], expected.stones[same])
    child_obs = np.asarray(_observe(child))
    np.testing.assert_array_equal(child_obs[same], obs[same])
    # A new trial starts from the child's own (redrawn) items.
    fresh = kept & new_trial
    next_stones = child.items.stones[np.arange(len(b)), np.minimum(trial + 1, 9)]
    np.testing.assert_array_equal(child.stones[fresh], next_stones[fresh])


@pytest.mark.slow
def test_boundary_root_children_see_resampled_trials():
  """From t = 19 every root action starts trial 1 with items the real episode
  does not have (the oracle does not peek at the future)."""
  states, out = _roots_and_search()
  real_next = np.asarray(states.items.potions[1, 1])
  root_chance = np.asarray(out.tree.decision_children[1, 0])
  c = int(root_chance[root_chance >= 0][0])
  children = np.asarray(out.tree.decision_payload.items.potions[1, 1 + 3 * c:4 + 3 * c, 1])
  assert not any(np.array_equal(real_next, x) for x in children)
  assert len({x.tobytes() for x in children}) == 3


def test_root_statistics_match_the_tree():
  _, out = _roots_and_search()
  np.testing.assert_array_equal(out.root_visits.sum(-1), NUM_EXPANSIONS)
  np.testing.assert_allclose(out.action_probs.sum(-1), 1.0, rtol=1e-6)
  assert out.action_probs.shape == (2, aenv.NUM_ACTIONS)
  for b in range(2):
    assert out.root_visits[b, out.action[b]] > 0


def test_bytes_per_node():
  states, out = _roots_and_search()
  sizes = S.bytes_per_expansion(out.tree)
  env_state = sum(x[0].size * x.dtype.itemsize for x in jax.tree.leaves(states))
  assert sizes["decision_payload"] == env_state  # 695 bytes at the time of writing.
  # Bookkeeping: parent, reward, depth, value (4 each), terminal (1), children (4 * 40),
  # legal (40).
  assert sizes["decision_node"] == env_state + 17 + 5 * aenv.NUM_ACTIONS
  # parent, action, visits, value, reward (4 each) and K = 3 weights (4 each).
  assert sizes["chance_payload"] == 0 and sizes["chance_node"] == 32
  assert sizes["per_expansion"] == 32 + 3 * sizes["decision_node"]
