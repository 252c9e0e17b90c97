"""The root prior of the search core (`Root.prior`): the selection score weighs the root's
exploration by it (PUCT's place for a policy prior); None is Algorithm 1's uniform prior."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import search as S
from mbalchemy.search import action_selection as sel
from mbalchemy.search import testing as toy

_fast = dict(compiler_options={"xla_backend_optimization_level": 0})


def test_a_uniform_prior_scores_as_algorithm_1_and_a_prior_moves_the_bonus():
  visits = jnp.array([3, 1, 0, 2, 5])
  values = jnp.array([0.2, 0.5, 0.0, 0.1, 0.4])
  legal = jnp.array([True, True, True, False, True])
  plain = sel.selection_scores(visits, values, 0.57, 16.15, legal)
  uniform = sel.selection_scores(visits, values, 0.57, 16.15, legal, legal / 4.0)
  np.testing.assert_allclose(uniform, plain, rtol=1e-6)
  assert np.isneginf(uniform[3])
  # By hand: Q + P sqrt(11) / (1 + N) (C1 + log((C2 + 12) / C2)).
  prior = jnp.array([0.1, 0.0, 0.7, 0.0, 0.2])
  got = sel.selection_scores(visits, values, 0.57, 16.15, legal, prior)
  bonus = np.sqrt(11.0) / (1.0 + np.asarray(visits)) * (0.57 + np.log((16.15 + 12) / 16.15))
  want = np.asarray(values) + np.asarray(prior) * bonus
  np.testing.assert_allclose(np.asarray(got)[legal], want[np.asarray(legal)], rtol=1e-5)
  assert got[1] == values[1]  # No prior, no bonus.


_mdp = toy.three_state_mdp


def test_the_search_spends_its_root_visits_where_the_prior_points():
  """The same 16 searches of a toy MDP (same keys): a uniform root prior visits as Algorithm 1
  does, and one that puts 0.8 on the worst action gives that action more visits in each."""
  search = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"), **_fast)
  config = S.SearchConfig(num_samples=4, discount=0.9, episode_length=2, c1=1.0)
  worst = int(np.argmin(toy.exact_q_values(_mdp(), steps_left=2, discount=0.9)[0]))
  root = S.Root(payload=jnp.zeros(16, jnp.int32), step=jnp.zeros(16, jnp.int32), context=())
  model = toy.toy_model(3, systematic=True)
  prior = np.full((16, 3), 0.1, np.float32)
  prior[:, worst] = 0.8
  plain = search(_mdp(), jax.random.key(0), root, model, config, 60)
  tilted = search(_mdp(), jax.random.key(0), root._replace(prior=jnp.asarray(prior)), model,
                  config, 60)
  uniform = search(_mdp(), jax.random.key(0), root._replace(prior=jnp.full((16, 3), 1 / 3)),
                   model, config, 60)
  np.testing.assert_array_equal(uniform.root_visits, plain.root_visits)  # Algorithm 1's prior.
  assert (np.asarray(tilted.root_visits).sum(-1) == 60).all()
  assert (np.asarray(tilted.root_visits)[:, worst] > np.asarray(plain.root_visits)[:, worst]).all()
  with pytest.raises(ValueError, match=r"root.prior has shape \(16, 2\)"):
    search(_mdp(), jax.random.key(0), root._replace(prior=jnp.asarray(prior[:, :2])), model,
           config, 60)
  with pytest.raises(ValueError, match="the Gumbel root has none"):
    S.search(_mdp(), jax.random.key(0), root._replace(prior=jnp.asarray(prior)), model,
             S.SearchConfig(num_samples=4, episode_length=2, root_selection="gumbel"), 60)
