"""Small pure pieces of Algorithm 1: scores, tie-breaking, merging, root policy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mbalchemy import prng
from mbalchemy import search as S
from mbalchemy.search import action_selection as sel


def test_selection_scores_by_hand():
  # sum N = 4: bonus = (1/4) * sqrt(4) / (1 + N) * (C1 + log((C2 + 1 + 4) / C2)).
  visits = jnp.array([0, 1, 3, 0])
  values = jnp.array([0.0, 0.5, 0.2, 0.0])
  scores = S.selection_scores(visits, values, c1=0.57, c2=16.15)
  b = 0.25 * 2.0 * (0.57 + math.log(21.15 / 16.15))
  expected = [b, 0.5 + b / 2, 0.2 + b / 4, b]
  np.testing.assert_allclose(scores, expected, rtol=1e-6)
  np.testing.assert_allclose(expected, [0.41985993, 0.70992996, 0.30496498, 0.41985993],
                             rtol=1e-7)


def test_fresh_node_all_scores_tie_at_zero():
  scores = S.selection_scores(jnp.zeros(40, jnp.int32), jnp.zeros(40), 0.57, 16.15)
  np.testing.assert_array_equal(scores, np.zeros(40))


def test_unvisited_action_beats_visited_zero_value_action():
  # Same Q = 0 but the unvisited action has the larger bonus 1 / (1 + 0).
  a = S.select_action(jnp.array([3, 0]), jnp.array([0.0, 0.0]),
                      jnp.zeros(2, jnp.uint32), 0.57, 16.15)
  assert int(a) == 1


def test_ties_broken_uniformly_among_maxima_only():
  scores = jnp.array([0.0, 2.0, 1.0, 2.0, 2.0 - 1e-6])
  bits = jax.random.bits(jax.random.key(0), (6000, 5), jnp.uint32)
  picks = np.asarray(jax.jit(jax.vmap(sel.argmax_random_tie, in_axes=(None, 0)))(
      scores, bits))
  assert set(np.unique(picks)) == {1, 3}
  # Binomial(6000, 1/2): 4 standard deviations = 0.026.
  assert abs(np.mean(picks == 1) - 0.5) < 0.026


def test_search_tie_bits_are_uniform_at_fresh_node():
  """The hash the search uses for tie-breaking gives a uniform a* (chi-square)."""
  num_actions = 40
  seeds = jax.random.bits(jax.random.key(1), (8000, 2), jnp.uint32)
  depth = 3

  def pick(seed):
    counters = (num_actions + 1) * depth + jnp.arange(num_actions)
    return S.select_action(jnp.zeros(num_actions, jnp.int32), jnp.zeros(num_actions),
                           prng.hash_bits(seed, counters), 0.57, 16.15)

  picks = np.asarray(jax.jit(jax.vmap(pick))(seeds))
  counts = np.bincount(picks, minlength=num_actions)
  assert stats.chisquare(counts).pvalue > 1e-3


def test_sample_weighted_frequencies_and_zero_weights():
  weights = jnp.array([2, 0, 1])
  u = jax.random.uniform(jax.random.key(2), (6000,))
  picks = np.asarray(jax.jit(jax.vmap(sel.sample_weighted, in_axes=(None, 0)))(weights, u))
  assert 1 not in picks
  # Binomial(6000, 2/3): 4 standard deviations = 0.024.
  assert abs(np.mean(picks == 0) - 2 / 3) < 0.024
  # u -> 1 never walks past the last positive weight.
  assert int(sel.sample_weighted(jnp.array([1, 1, 0]), jnp.float32(1 - 2**-24))) == 1
  assert int(sel.sample_weighted(jnp.array([0, 0, 5]), jnp.float32(0.0))) == 2


@pytest.mark.parametrize("keys, rewards, expected", [
    ([5, 3, 5], [1.0, 0.0, 1.0], [2, 1, 0]),
    ([7, 7, 7], [1.0, 1.0, 0.0], [2, 0, 1]),  # Same key, different reward.
    ([1, 2, 3], [0.0, 0.0, 0.0], [1, 1, 1]),
    ([4, 4, 4, 4], [0.0] * 4, [4, 0, 0, 0]),
    ([0, 1, 1, 0, 2], [0.0] * 5, [2, 2, 0, 0, 1]),
])
def test_merge_weights(keys, rewards, expected):
  weights = S.merge_weights(jnp.array(keys), jnp.array(rewards))
  np.testing.assert_array_equal(weights, expected)
  assert int(weights.sum()) == len(keys)


def test_merge_weights_compare_every_leaf_and_entry():
  obs = jnp.array([[0.5, 1.0], [0.5, 1.0], [0.5, -1.0]])
  ids = jnp.array([3, 4, 3])
  np.testing.assert_array_equal(S.merge_weights(obs, jnp.zeros(3)), [2, 0, 1])
  np.testing.assert_array_equal(S.merge_weights((obs, ids), jnp.zeros(3)), [1, 1, 1])


def test_root_action_probs():
  visits = jnp.array([0, 1, 4, 0])
  np.testing.assert_allclose(S.root_action_probs(visits, 0.5),
                             [0, 1 / 17, 16 / 17, 0], rtol=1e-6)
  np.testing.assert_allclose(S.root_action_probs(visits, 1.0), [0, 0.2, 0.8, 0],
                             rtol=1e-6)
  np.testing.assert_allclose(S.root_action_probs(jnp.array([2, 5, 5]), 0.0),
                             [0, 0.5, 0.5])
  np.testing.assert_allclose(S.root_action_probs(jnp.zeros(4, jnp.int32), 0.55),
                             [0.25] * 4)
  # Large counts do not overflow N^(1/T).
  probs = np.asarray(S.root_action_probs(jnp.array([10000, 9000]), 0.55))
  assert np.all(np.isfinite(probs))
  np.testing.assert_allclose(probs[1] / probs[0], 0.9 ** (1 / 0.55), rtol=1e-5)


@pytest.mark.slow
def test_small_functions_jit_equals_no_jit():
  visits = jnp.array([0, 2, 7, 1])
  values = jnp.array([0.0, -0.3, 0.4, 1.1])
  bits = jax.random.bits(jax.random.key(3), (4,), jnp.uint32)
  keys = jnp.array([[1, 2], [1, 2], [0, 2], [1, 2]])
  rewards = jnp.array([1.0, 1.0, 1.0, 0.0])
  fns = [lambda: S.selection_scores(visits, values, 0.57, 16.15),
         lambda: S.select_action(visits, values, bits, 0.57, 16.15),
         lambda: S.merge_weights(keys, rewards),
         lambda: S.root_action_probs(visits, 0.55)]
  for fn in fns:
    with jax.disable_jit():
      eager = fn()
    np.testing.assert_allclose(jax.jit(fn)(), eager, rtol=1e-6, atol=1e-6)


def test_config_validation_names_the_field():
  with pytest.raises(ValueError, match="num_samples"):
    S.SearchConfig(num_samples=0)
  with pytest.raises(ValueError, match="discount"):
    S.SearchConfig(discount=1.5)
  with pytest.raises(ValueError, match="max_depth"):
    S.SearchConfig(max_depth=0)
  assert S.SearchConfig().path_length == 200
  assert S.SearchConfig(max_depth=16).path_length == 16
  assert S.SearchConfig.from_mapping({"num_samples": 5}).num_samples == 5
  with pytest.raises(ValueError, match="bogus"):
    S.SearchConfig.from_mapping({"bogus": 1})


def test_paper_defaults():
  config = S.SearchConfig()
  assert (config.temperature, config.c1, config.c2, config.num_samples,
          config.discount) == (0.55, 0.57, 16.15, 3, 0.99)
  assert config.episode_length == 200


def test_best_value_probs_are_uniform_over_the_best_visited_actions():
  from mbalchemy.search import action_selection as sel
  visits = jnp.array([3, 0, 5, 1])
  values = jnp.array([2.0, 9.0, 2.0, 1.0])  # Action 1 is unvisited: its 9 is not a value.
  np.testing.assert_allclose(sel.best_value_probs(visits, values), [0.5, 0, 0.5, 0])
  legal = jnp.array([False, True, True, False])
  np.testing.assert_allclose(sel.best_value_probs(jnp.zeros(4, jnp.int32), values, legal),
                             [0, 0.5, 0.5, 0])
