"""`SearchConfig.certain_plan`: a root whose belief holds one chemistry plays that chemistry's
optimal plan (`env.plans.next_action`). By hand on a small trial; played at every step under the
true chemistry it is the exact oracle on real episodes; inside the planners it replaces the
search's action exactly where the root's support is 1."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.agents.base import Policy
from mbalchemy.env import constants as C
from mbalchemy.env import evaluation_set, plans
from mbalchemy.model import bayes, belief, testing
from mbalchemy.search import models as M
from mbalchemy.search.models import particles as P
from tests.test_agents_planner import _toy_planner
from tests.test_env_optimum import _hand_state  # best 16: three dips, then two cash-ins

PARAMS = aenv.make_params()
ENV = aenv.make_params(evaluation_set.LEVEL)
_fast = testing.fast_jit


def _stone_and_slot(action):
  """(stone, potion slot or -1 for the cauldron) of a stone action."""
  stone, rest = divmod(int(action) - 1, C.ACTIONS_PER_STONE)
  return stone, rest - 1


@_fast
def _hand_actions():
  state = _hand_state()
  first_of_plan = plans.plan_actions(state.chemistry, state.stones, state.potions, PARAMS)[0][0]
  gone = state.replace(stone_exists=jnp.array([True, True, False]),
                       potion_exists=jnp.arange(12) != 0)
  worthless = state.replace(stone_exists=jnp.array([True, True, False]),
                            potion_exists=jnp.zeros(12, bool))
  return (first_of_plan, plans.next_action(state, PARAMS),
          plans.next_action(state.replace(t=jnp.int32(16)), PARAMS),
          plans.next_action(gone, PARAMS), plans.next_action(worthless, PARAMS))


def test_next_action_by_hand():
  first_of_plan, fresh, late, gone, worthless = map(int, _hand_actions())
  # A fresh trial: the plan's first dip, one of the (-,-,-) stones into +x, +y or +z.
  assert fresh == first_of_plan
  stone, slot = _stone_and_slot(fresh)
  assert stone in (0, 1) and slot in (0, 1, 2)
  # Four steps left: the 3 dips + 2 cash-ins do not fit; cash the +1 stone (stone 2) now.
  assert late == plans.stone_action(2, -1, PARAMS)
  # Stone 2 used, +x gone: +y then +z takes a (-,-,-) stone to (-,+,+) = +1.
  stone, slot = _stone_and_slot(gone)
  assert stone in (0, 1) and slot in (1, 2)
  # Two stones at (-,-,-) = -3 and no potion: nothing to gain, a no-op.
  assert worthless == 0


def _act_on_truth(params, key, agent_state, obs, reward, t, env_state, env_params):
  del params, key, obs, reward, t
  return plans.next_action(env_state, env_params), agent_state


NEXT_ACTION = Policy(name="next_action", init=lambda *_: (), act=_act_on_truth, privileged=True)


@pytest.mark.slow
def test_next_action_under_the_truth_is_the_exact_oracle_and_so_is_the_certain_oracle_planner():
  """Every step played by `next_action` under the true chemistry collects DeepMind's released
  search-oracle trial returns (the per-trial optimum) on the first 12 evaluation episodes; the
  oracle planner with `certain_plan` (its support is always 1) plays the same actions, whatever
  its search (2 expansions) would have played."""
  es = evaluation_set.load(12)
  mine = agents.evaluate_fixed(NEXT_ACTION, jax.random.key(0), ENV, es.chemistry, es.items)
  np.testing.assert_array_equal(mine.trial_returns, es.search_oracle)
  planner = adapters.oracle_planner(ENV, S.SearchConfig(certain_plan=True), 2)
  res = agents.evaluate_fixed(planner, jax.random.key(1), ENV, es.chemistry, es.items)
  np.testing.assert_array_equal(res.trial_returns, es.search_oracle)


@pytest.mark.slow
def test_bayes_planner_plays_the_plan_exactly_where_its_posterior_is_certain():
  """At t = 0 of 6 episodes (vmapped act, the same keys): with the posterior cut to the true
  chemistry (support 1) the planner plays `next_action` under the truth; with the whole
  posterior (support > 1) it plays what the planner without the switch plays."""
  tables = M.bayes_params(ENV)
  config = S.SearchConfig()
  on = adapters.bayes_planner(ENV, dataclasses.replace(config, certain_plan=True), 6)
  off = adapters.bayes_planner(ENV, config, 6)
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(2), 6), ENV)
  obs = jax.vmap(aenv.observation, in_axes=(0, None))(states, ENV)
  keys = jax.random.split(jax.random.key(3), 6)
  truth = np.array([bayes.chemistry_index(tables.hypotheses, jax.tree.map(lambda x: x[b],
                                                                          states.chemistry))
                    for b in range(6)])
  size = tables.hypotheses.log_prior.shape[0]
  certain = adapters.BayesBelief(posterior=jnp.asarray(np.arange(size)[None] == truth[:, None]),
                                 prev_obs=jnp.zeros_like(obs))
  whole = certain.replace(posterior=jnp.ones_like(certain.posterior))  # The prior's support.

  @jax.jit
  def play(belief_):
    act = lambda policy: jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))(
        tables, keys, agents_state(policy, belief_), obs, jnp.zeros(6), jnp.int32(0), states,
        ENV)[0]
    return act(on), act(off), jax.vmap(plans.next_action, in_axes=(0, None))(states, ENV)

  def agents_state(policy, belief_):
    return jax.vmap(policy.init, in_axes=(None, 0, None))(tables, keys, ENV).replace(
        belief=belief_)

  on_certain, off_certain, planned = map(np.asarray, play(certain))
  np.testing.assert_array_equal(on_certain, planned)
  assert (off_certain != planned).any()  # The switch changed some action.
  on_all, off_all, _ = map(np.asarray, play(whole))
  np.testing.assert_array_equal(on_all, off_all)


@_fast
def _first_states(key):
  chems = jax.vmap(lambda k: aenv.sample_chemistry(k, PARAMS))(jax.random.split(key, 64))
  particles = P.of_factors(belief.chemistry_factors(chems))
  _, state = aenv.reset(jax.random.key(5), PARAMS)
  obs = aenv.observation(state, PARAMS)
  mask = P.all_mask(64).at[1].set(jnp.uint32(1 << 7)).at[0].set(0)  # Particle 32 + 7 only.
  return (P.first_state(particles, mask, key, obs, 0),
          belief.state_showing(jax.tree.map(lambda x: x[39], chems), key, obs, 0), chems)


def test_first_state_is_the_state_under_the_first_kept_particle():
  got, want, chems = _first_states(jax.random.key(4))
  for name in ("stones", "stone_exists", "potion_exists", "t"):
    np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
  np.testing.assert_array_equal(got.potions, want.potions)
  for name in ("potion_perm", "potion_signs", "stone_signs", "rotation", "edges"):
    np.testing.assert_array_equal(getattr(got.chemistry, name),
                                  getattr(chems, name)[39], err_msg=name)


def test_planners_without_a_certain_chemistry_refuse_the_switch():
  net = wm.WorldModel(testing.tiny_config())
  with pytest.raises(ValueError, match="certain_plan=True"):
    adapters.learned_planner(net, S.SearchConfig(max_depth=3, certain_plan=True), 4)
  with pytest.raises(ValueError, match="certain_plan"):
    S.SearchConfig(certain_plan=1)


def test_the_batched_planner_step_searches_only_the_uncertain_roots_and_plays_as_the_vmapped():
  """B = 16 (sub-batch sizes 16, 8, 4, 0): for every count of uncertain roots, in any order,
  `act_batch` plays exactly what the vmapped `act` plays (the searches draw from their own
  episode's key), and the certain roots play the plan of their state."""
  from mbalchemy.agents.planner import search_sizes
  batch = 16
  assert search_sizes(batch) == (16, 8, 4, 0)
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(8), batch),
                                                     ENV)
  # The toy MDP's roots say they are certain where the reward passed in is 0 (support 1,
  # else 2); their certain state is a fixed real one, whose `next_action` they then play.
  real = jax.tree.map(lambda x: x[0], states)
  policy, mdp = _toy_planner(S.SearchConfig(certain_plan=True), 6,
                             support_of=lambda reward: jnp.where(reward == 0, 1, 2),
                             certain_state=lambda params, key, root, obs, t: real)
  assert policy.act_batch is not None
  init = jax.vmap(policy.init, in_axes=(None, 0, None))
  vmapped = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))

  @_fast
  def both(key, reward, t):
    keys = jax.random.split(key, batch)
    args = (mdp, keys, init(mdp, keys, ENV), jnp.zeros((batch, 39)), reward, t, states, ENV)
    return policy.act_batch(*args)[0], vmapped(*args)[0]

  planned = int(jax.jit(plans.next_action, static_argnums=1)(real, ENV))
  rng = np.random.default_rng(2)
  for need in (0, 1, 4, 5, 8, 9, 16):
    uncertain = rng.permutation(batch) < need
    got, want = map(np.asarray, both(jax.random.key(need), jnp.asarray(uncertain, jnp.float32),
                                     jnp.int32(3)))
    np.testing.assert_array_equal(got, want, err_msg=f"{need} uncertain")
    assert (got[~uncertain] == planned).all()
  assert (got != planned).any()  # The searches do not all play the plan's action.
