"""The Gumbel root (`SearchConfig.root_selection="gumbel"`): the sequential-halving schedule by
hand, the visit counts it gives in a real search, and its choice on a bandit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import search as S
from mbalchemy.search import gumbel
from mbalchemy.search import testing as toy

_search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"),
                  compiler_options={"xla_backend_optimization_level": 0})


def test_considered_visits_by_hand():
  # m = 4, E = 8: two rounds; 4 actions get 1 visit each, then 2 actions get 2 each.
  assert gumbel.considered_visits(4, 8) == (0, 0, 0, 0, 1, 1, 2, 2)
  # m = 2, E = 5: one round per halving; the 2 actions alternate.
  assert gumbel.considered_visits(2, 5) == (0, 0, 1, 1, 2)
  assert gumbel.considered_visits(1, 4) == (0, 1, 2, 3)
  # m = 16, E = 100: 4 rounds of 25: 16 x 1 visit, 8 x 3, 4 x 6, 2 x 12, then the last 2.
  seq = gumbel.considered_visits(16, 100)
  assert len(seq) == 100 and seq[:16] == (0,) * 16 and seq[16:24] == (1,) * 8
  table = gumbel.visit_table(4, 8)
  assert table.shape == (5, 8) and tuple(table[4]) == gumbel.considered_visits(4, 8)


def _counts_from_schedule(seq, m):
  """Sorted final visit counts implied by a schedule: the j-th survivor reaches every level
  that at least j + 1 actions reach."""
  levels = np.bincount(np.asarray(seq))
  return sorted([int(np.sum(levels > j)) for j in range(m)], reverse=True)


def _bandit(num_actions, best, pay=1.0):
  """One state; action `best` pays `pay`, the others 0; the state loops."""
  p = jnp.ones((1, num_actions, 1))
  r = jnp.zeros((1, num_actions, 1)).at[0, best, 0].set(pay)
  return toy.TabularMDP(p, r)


@pytest.mark.slow
@pytest.mark.parametrize("m", [4, 8])
def test_root_visits_follow_sequential_halving(m):
  """8 actions, E = 48: only m actions are visited, with exactly the schedule's counts, and
  the considered ones are the m largest Gumbel draws (checked by the count of visited)."""
  config = S.SearchConfig(root_selection="gumbel", gumbel_actions=m, episode_length=5,
                          discount=0.9)
  root = S.Root(payload=jnp.zeros((4,), jnp.int32), step=jnp.zeros((4,), jnp.int32), context=())
  out = _search(_bandit(8, 3), jax.random.key(0), root, toy.toy_model(8), config, 48)
  visits = np.asarray(out.root_visits)
  expected = _counts_from_schedule(gumbel.considered_visits(m, 48), m)
  for b in range(4):
    assert (visits[b] > 0).sum() == m
    assert sorted(visits[b][visits[b] > 0].tolist(), reverse=True) == expected
    np.testing.assert_array_equal(out.action_probs[b], np.eye(8)[int(out.action[b])])


@pytest.mark.slow
def test_gumbel_root_plays_the_best_arm_when_it_is_considered():
  """A one-step bandit (normalised Q: 1 for the paying arm, 0 for the others) with
  c_scale = 1, so sigma(q) separates the arm by >= 50, far beyond any Gumbel gap: with every
  action considered it survives every halving and is played in each of 8 searches. With
  m = 1 there is no search: the noise alone decides, and all 30 visits go to one action."""
  root = S.Root(payload=jnp.zeros((8,), jnp.int32), step=jnp.zeros((8,), jnp.int32), context=())
  config = S.SearchConfig(root_selection="gumbel", gumbel_actions=6, gumbel_c_scale=1.0,
                          episode_length=1)
  out = _search(_bandit(6, 2), jax.random.key(1), root, toy.toy_model(6), config, 30)
  np.testing.assert_array_equal(out.action, 2)
  one = S.SearchConfig(root_selection="gumbel", gumbel_actions=1, episode_length=1)
  out = _search(_bandit(6, 2), jax.random.key(1), root, toy.toy_model(6), one, 30)
  assert len(set(np.asarray(out.action).tolist())) > 1  # Not always the best arm: no search.
  assert (np.asarray(out.root_visits).max(1) == 30).all()
