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


@pytest.mark.slow
def test_the_batched_planner_step_searches_only_the_uncertain_roots_and_plays_as_the_vmapped():
  """B = 16 (sub-batch sizes 16, 8, 4, 2, 0): for every count of uncertain roots, in any
  order, `act_batch` plays exactly what the vmapped `act` plays (the searches draw from their
  own episode's key), and the certain roots play the plan of their state."""
  from mbalchemy.agents.planner import search_sizes
  batch = 16
  assert search_sizes(batch) == (16, 8, 4, 2, 0)
  assert search_sizes(20) == (20, 10, 5, 3, 0) and search_sizes(1) == (1, 0)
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
  for need in (0, 1, 2, 3, 5, 8, 9, 16):
    uncertain = rng.permutation(batch) < need
    got, want = map(np.asarray, both(jax.random.key(need), jnp.asarray(uncertain, jnp.float32),
                                     jnp.int32(3)))
    np.testing.assert_array_equal(got, want, err_msg=f"{need} uncertain")
    assert (got[~uncertain] == planned).all()
  assert (got != planned).any()  # The searches do not all play the plan's action.


def test_roots_with_one_legal_action_play_it_without_a_search_and_as_the_vmapped():
  """`forced_actions` by hand (one legal action, several, none = all), then B = 16 roots of a
  toy MDP whose state 3 allows only action 1: in every mix of forced, certain and searched
  roots `act_batch` plays what the vmapped `act` plays, the forced roots action 1 (the
  certain ones, forced or not, their plan), and a batch of forced roots runs no search."""
  from mbalchemy.agents.planner import ModelAdapter, forced_actions, model_planner
  from mbalchemy.search import testing as toy
  from mbalchemy.search.search import search as run_search
  only_one = lambda s: jnp.where(s == 3, jnp.arange(3) == 1, jnp.where(s == 2, False, True))
  model = toy.toy_model(3)._replace(legal_actions=only_one)
  forced, action = map(np.asarray, forced_actions(model, jnp.array([3, 0, 2, 3], jnp.int32)))
  np.testing.assert_array_equal(forced, [True, False, False, True])
  np.testing.assert_array_equal(action, [1, 0, 0, 1])
  assert not np.asarray(forced_actions(toy.toy_model(3), jnp.array([3, 3]))[0]).any()

  rng = np.random.default_rng(5)
  p = rng.dirichlet(np.ones(4), size=(4, 3)).astype(np.float32)
  mdp = toy.TabularMDP(jnp.asarray(p), jnp.asarray(rng.normal(size=(4, 3, 4)), jnp.float32))
  batch = 16
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(9), batch),
                                                     ENV)
  real = jax.tree.map(lambda x: x[0], states)

  def observe(params, key, belief, prev_action, obs, reward, t, env_state):
    # reward bit 0: the root is state 3 (forced), else 0; bit 1: the root is certain.
    kind = reward.astype(jnp.int32)
    payload = jnp.where(kind % 2 == 1, 3, 0)[None].astype(jnp.int32)
    support = jnp.where(kind >= 2, 1, 2)[None]
    return belief, S.Root(payload=payload, step=jnp.full(1, t, jnp.int32), context=(),
                          support=support), key

  config = S.SearchConfig(certain_plan=True)
  searches = []  # One entry per root searched (the callback runs per vmapped search).

  def counted_search(params, key, root, tree, t, budget):
    jax.debug.callback(lambda step: searches.append(1), root.step)
    return run_search(params, key, root, model, config, budget, tree=tree)

  adapter = ModelAdapter(name="forced_toy", model=model,
                         init=lambda params, key, env_params: jnp.int32(0), observe=observe,
                         search=counted_search,
                         certain_state=lambda params, key, root, obs, t: real)
  policy = model_planner(adapter, config, 6)
  init = jax.vmap(policy.init, in_axes=(None, 0, None))
  vmapped = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))

  def play(act):
    @_fast
    def run(key, kinds, t):
      keys = jax.random.split(key, batch)
      return act(mdp, keys, init(mdp, keys, ENV), jnp.zeros((batch, 39)), kinds, t, states,
                 ENV)[0]
    return lambda *args: np.asarray(jax.block_until_ready(run(*args)))

  batched, everyone = play(policy.act_batch), play(vmapped)
  planned = int(jax.jit(plans.next_action, static_argnums=1)(real, ENV))
  assert planned != 1  # The plan's action tells a certain root from a forced one.
  cases = ((0, 0), (2, 2), (3, 4), (5, 8), (8, 8), (9, 16), (16, 16))  # (searched, size)
  for seed, (searched, size) in enumerate(cases):
    kinds = rng.integers(1, 4, size=batch)  # forced, certain, or both
    kinds[rng.permutation(batch)[:searched]] = 0
    args = (jax.random.key(seed), jnp.asarray(kinds, jnp.float32), jnp.int32(3))
    want = everyone(*args)
    jax.effects_barrier()
    searches.clear()  # The batched step searches the smallest sub-batch that holds the roots
    got = batched(*args)  # neither forced nor certain.
    jax.effects_barrier()
    assert len(searches) == size, (searched, len(searches))
    np.testing.assert_array_equal(got, want, err_msg=f"{searched} searched")
    assert (got[kinds == 1] == 1).all() and (got[kinds >= 2] == planned).all()
