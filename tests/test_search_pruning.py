"""Min-max Q normalisation and legal-action masks (distinct actions)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.env import actions as env_actions
from mbalchemy.env import constants as C
from mbalchemy.search import action_selection as sel
from mbalchemy.search import models as M

PARAMS = aenv.make_params()
_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})


def test_normalize_values_by_hand():
  visits = jnp.array([2, 0, 1, 5])
  values = jnp.array([1.0, 7.0, -3.0, 15.0])
  out = sel.normalize_values(visits, values, jnp.float32(-3.0), jnp.float32(15.0))
  np.testing.assert_allclose(out, [4 / 18, 0.0, 0.0, 1.0], rtol=1e-6)
  # No range yet (one value backed up): Q unchanged, unvisited still 0.
  out = sel.normalize_values(visits, values, jnp.float32(1.0), jnp.float32(1.0))
  np.testing.assert_allclose(out, [1.0, 0.0, -3.0, 15.0])


def test_selection_scores_with_legal_mask_by_hand():
  visits = jnp.array([0, 1, 3, 0])
  values = jnp.array([0.0, 0.5, 0.2, 0.0])
  legal = jnp.array([True, True, False, True])
  scores = S.selection_scores(visits, values, 0.57, 16.15, legal)
  b = (1 / 3) * 2.0 * (0.57 + math.log(21.15 / 16.15))  # Prior 1 / |legal| = 1/3.
  np.testing.assert_allclose(scores[jnp.array([0, 1, 3])], [b, 0.5 + b / 2, b], rtol=1e-6)
  assert scores[2] == -np.inf
  probs = sel.root_action_probs(jnp.zeros(4, jnp.int32), 0.55, legal)
  np.testing.assert_allclose(probs, [1 / 3, 1 / 3, 0.0, 1 / 3])


def _obs(stone_used, potion_colours, potion_used):
  stones = np.zeros((C.NUM_STONES, C.STONE_FEATURES), np.float32)
  stones[:, 4] = stone_used
  potions = np.stack([np.asarray(potion_colours, np.float32),
                      np.asarray(potion_used, np.float32)], axis=1)
  return jnp.asarray(np.concatenate([stones.reshape(-1), potions.reshape(-1)]))


def test_distinct_actions_by_hand():
  colours = [0, 1, 0, 2, 1, 0, 3, 3, 4, 5, 5, 2]  # Values stand in for colours.
  used = [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0]
  mask = np.asarray(env_actions.distinct_actions(_obs([0, 1, 0], colours, used)))
  # First unused potion of each colour: 0 -> slot 2, 1 -> 1, 2 -> 3, 3 -> 6, 4 -> 8, 5 -> 9.
  first = {1, 2, 3, 6, 8, 9}
  expected = np.zeros(C.NUM_ACTIONS, bool)
  expected[0] = True  # No-op.
  for stone in (0, 2):  # Stone 1 is in the cauldron.
    base = 1 + C.ACTIONS_PER_STONE * stone
    expected[base] = True  # Cauldron.
    for p in first:
      expected[base + 1 + p] = True
  np.testing.assert_array_equal(mask, expected)
  with_end_trial = env_actions.distinct_actions(_obs([0, 1, 0], colours, used), 41)
  np.testing.assert_array_equal(with_end_trial, np.concatenate([[True], expected]))
  with pytest.raises(ValueError, match="num_actions=39"):
    env_actions.distinct_actions(_obs([0, 1, 0], colours, used), 39)


@pytest.mark.slow
def test_pruned_actions_are_duplicates_or_no_ops_in_the_simulator():
  """Every masked-out action leads to the same next observation as its kept
  representative, up to which same-coloured potion slot is marked used."""
  _, state = aenv.reset(jax.random.key(5), PARAMS)
  obs = aenv.observation(state, PARAMS)
  mask = np.asarray(env_actions.distinct_actions(obs))
  step = jax.vmap(lambda a: aenv.step(None, state, a, PARAMS))
  obs_all, _, rewards, _, _ = jax.tree.map(np.asarray, step(jnp.arange(C.NUM_ACTIONS)))

  def canonical(o):  # Stones as they are; potions as a sorted multiset.
    stones = o[:C.NUM_STONES * C.STONE_FEATURES]
    potions = o[C.NUM_STONES * C.STONE_FEATURES:].reshape(C.NUM_POTIONS, 2)
    return tuple(stones.round(4)) + tuple(sorted(map(tuple, potions.round(4))))

  kept = {canonical(obs_all[a]) + (rewards[a],) for a in np.flatnonzero(mask)}
  for a in np.flatnonzero(~mask):
    assert canonical(obs_all[a]) + (rewards[a],) in kept, a
  assert mask.sum() < C.NUM_ACTIONS


@pytest.fixture(scope="module")
def pruned_search():
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(1), 2),
                                                      PARAMS)
  model = M.true_chemistry_model(PARAMS, distinct_only=True)
  out = _search((), jax.random.key(2), M.true_chemistry_root(states), model, S.SearchConfig(), 60)
  return states, jax.tree.map(np.asarray, out)


@pytest.mark.slow
def test_search_never_expands_illegal_actions(pruned_search):
  states, out = pruned_search
  tree = out.tree
  legal_root = np.asarray(jax.vmap(lambda s: env_actions.distinct_actions(
      aenv.observation(s, PARAMS)))(states))
  np.testing.assert_array_equal(tree.decision_legal[:, 0], legal_root)
  assert np.all(out.root_visits[~legal_root] == 0)
  assert np.all(out.action_probs[~legal_root] == 0)
  b, c = np.nonzero(tree.chance_parent != S.Tree.NO_PARENT)
  parent = tree.chance_parent[b, c]
  assert np.all(tree.decision_legal[b, parent, tree.chance_action[b, c]])
  # Children's masks are those of their own (simulated) observations.
  child = 1 + c * 3
  payload = jax.tree.map(lambda x: x[b, child], tree.decision_payload)
  expected = jax.vmap(lambda s: env_actions.distinct_actions(aenv.observation(s, PARAMS)))(
      payload)
  np.testing.assert_array_equal(tree.decision_legal[b, child], np.asarray(expected))


@pytest.mark.slow
def test_value_range_covers_every_backed_up_q(pruned_search):
  _, out = pruned_search
  tree = out.tree
  valid = tree.chance_parent != S.Tree.NO_PARENT
  q = np.where(valid, tree.chance_value, np.nan)
  assert np.all(tree.value_min <= np.nanmin(q, axis=1) + 1e-6)
  assert np.all(tree.value_max >= np.nanmax(q, axis=1) - 1e-6)
  assert np.all(np.isfinite(tree.value_min)) and np.all(tree.value_max > tree.value_min)


def test_unknown_q_transform_is_an_error():
  with pytest.raises(ValueError, match="q_transform='zscore'"):
    S.SearchConfig(q_transform="zscore")
