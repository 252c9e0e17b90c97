"""The root prior (`Root.prior`, `SearchConfig.root_prior`): the selection score weighs the root's
exploration by it, and the Bayes planner's plan votes are the share of posterior draws under
which an action is optimal for the rest of the trial."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.env import constants as C
from mbalchemy.env import actions as env_actions
from mbalchemy.env import plans
from mbalchemy.model import bayes
from mbalchemy.search import action_selection as sel
from mbalchemy.search import testing as toy
from mbalchemy.search.models import posterior as B

PARAMS = aenv.make_params()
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


def _mdp():
  p = np.zeros((3, 3, 3), np.float32)
  p[0] = [[.25, .75, 0], [0, .5, .5], [1, 0, 0]]
  p[1] = [[0, 0, 1], [.5, .5, 0], [.25, 0, .75]]
  p[2] = [[.75, .25, 0], [0, 0, 1], [0, .5, .5]]
  r = np.zeros((3, 3, 3), np.float32)
  r[:, :, 1], r[:, :, 2] = 1.0, -0.5
  r[0, 2, 0], r[2, 1, 2] = 0.8, 2.0
  return toy.TabularMDP(jnp.asarray(p), jnp.asarray(r))


def test_the_search_spends_its_root_visits_where_the_prior_points():
  """The same 16 searches of a toy MDP (same keys), with a uniform root prior and with one that
  puts 0.8 on the worst action: that action gets more visits, and the searches below the root
  are unchanged in kind (every visit is accounted for)."""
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
  assert (np.asarray(tilted.root_visits).sum(-1) == 60).all()
  assert (np.asarray(tilted.root_visits)[:, worst] > np.asarray(plain.root_visits)[:, worst]).all()
  with pytest.raises(ValueError, match=r"root.prior has shape \(16, 2\)"):
    search(_mdp(), jax.random.key(0), root._replace(prior=jnp.asarray(prior[:, :2])), model,
           config, 60)


@pytest.mark.slow
def test_plan_votes_under_a_known_chemistry_fall_on_its_optimal_actions():
  """With the true chemistry alone in the posterior and no discount, the votes are uniform on
  the legal actions that keep the trial's optimum, and the first action of the optimal plan
  (`plans.next_action`, built another way) is among them; a prior mixes them with the uniform."""
  bp = B.bayes_params(PARAMS)
  obs, state = aenv.reset(jax.random.key(8), PARAMS)
  mask = np.zeros(bp.hypotheses.size, bool)
  mask[bayes.chemistry_index(bp.hypotheses, state.chemistry)] = True
  model = B.bayes_model(PARAMS, True, 1.0)

  @jax.jit
  def votes_at(obs, t):
    root = B.bayes_root(bp, jax.random.key(1), mask[None], obs[None], t[None])
    one = jax.tree.map(lambda x: x[0], root)
    legal = env_actions.distinct_actions(obs)
    # One draw: the posterior holds one chemistry, so every draw votes alike.
    votes = B.plan_votes(bp, jax.random.key(2), one.context, one.payload, one.step, PARAMS, 1.0,
                         legal, num=1, options=None)
    mixed = B.with_plan_prior(bp, jax.random.key(2), root, model, PARAMS, 1.0, 0.25).prior[0]
    return legal, votes, mixed, B.plan_votes(bp, jax.random.key(2), one.context, one.payload,
                                             one.step, PARAMS, 1.0, legal)

  for i, a in enumerate(jax.random.randint(jax.random.key(9), (12,), 0, C.NUM_ACTIONS)):
    legal, votes, mixed, default_votes = map(np.asarray, votes_at(obs, state.t))
    np.testing.assert_allclose(votes.sum(), 1.0, rtol=1e-6)
    assert (votes[~legal] == 0).all()
    chosen = votes > 0
    np.testing.assert_allclose(votes[chosen], 1.0 / chosen.sum(), rtol=1e-6)  # One draw's split.
    assert chosen[int(plans.next_action(state, PARAMS))], (i, np.flatnonzero(chosen))
    # The prior: (1 - w) uniform + w votes, with the default draws and options.
    np.testing.assert_allclose(mixed, 0.75 * legal / legal.sum() + 0.25 * default_votes,
                               rtol=1e-5, atol=1e-7)
    obs, state, _, _, _ = aenv.step(None, state, a, PARAMS)


def test_only_the_bayes_planner_takes_a_root_prior():
  from mbalchemy import agents
  config = S.SearchConfig(root_prior=0.5)
  with pytest.raises(ValueError, match="oracle_planner: search_config.root_prior=0.5"):
    agents.oracle_planner(PARAMS, config, 10)
  with pytest.raises(ValueError, match=r"root_prior=1.5: expected a float in \[0, 1\]"):
    S.SearchConfig(root_prior=1.5)
  with pytest.raises(ValueError, match="root_prior=0.5: expected 0 unless root_selection='uct'"):
    S.SearchConfig(root_prior=0.5, root_selection="gumbel")
