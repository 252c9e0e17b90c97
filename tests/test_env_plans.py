"""A trial's plan as actions (`env.plans.plan_actions`) and its return under another chemistry
(`plan_return`): by hand, against `optimum.trial_value`, and as a lower bound of the optimum."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy import env as aenv
from mbalchemy.env import constants as C
from mbalchemy.env import evaluation_set, optimum, plans
from tests.test_env_optimum import _hand_state  # the same hand-made state (best 16)

PARAMS = aenv.make_params()
_fast = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def test_is_dip_by_hand():
  dip, cauldron = plans.stone_action(1, 4, PARAMS), plans.stone_action(2, -1, PARAMS)
  got = plans.is_dip(jnp.array([0, dip, cauldron, plans.stone_action(0, 0, PARAMS)]), PARAMS)
  np.testing.assert_array_equal(got, [False, True, False, True])


@_fast
def _hand_case():
  state = _hand_state()
  actions, alloc = plans.plan_actions(state.chemistry, state.stones, state.potions, PARAMS)
  own = plans.plan_return(actions, state, 0.99, PARAMS)
  # The same dips when the +x potion is gone: the stone stops at (-,+,+), worth +1.
  gone = state.replace(potion_exists=jnp.arange(12) != 0)
  return actions, alloc.best, own, plans.plan_return(actions, gone, 1.0, PARAMS)


def test_plan_and_its_return_by_hand():
  actions, best, own, gone = map(np.asarray, _hand_case())
  assert float(best) == 16.0
  dips = actions[np.asarray(plans.is_dip(jnp.asarray(actions), PARAMS))]
  # One of the two (-,-,-) stones takes the +x, +y, +z potions (slots 0, 1, 2).
  stone, slot = np.divmod(dips - 1, C.ACTIONS_PER_STONE)
  assert len(set(stone)) == 1 and stone[0] in (0, 1) and sorted(slot - 1) == [0, 1, 2]
  g = 0.99
  np.testing.assert_allclose(own, g ** 3 * 15 + g ** 4, rtol=1e-6)  # = trial_value by hand
  # +y, +z still apply: the moved stone ends at (-,+,+) = +1; stone 2 is +1: 1 + 1.
  np.testing.assert_allclose(gone, 2.0)


@_fast
def _returns(chemistry, items, other_chemistry):
  """Trial 0 of one episode: (trial_value, the plan's return under the plan's own chemistry,
  the plan's return when the chemistry is another episode's, that state's trial_value), all
  undiscounted, exact allocation."""
  _, state = aenv.reset_fixed(chemistry, items, PARAMS)
  actions, _ = plans.plan_actions(state.chemistry, state.stones, state.potions, PARAMS)
  other = state.replace(chemistry=other_chemistry)
  return (optimum.trial_value(state, 1.0, None), plans.plan_return(actions, state, 1.0, PARAMS),
          plans.plan_return(actions, other, 1.0, PARAMS), optimum.trial_value(other, 1.0, None))


def test_a_plan_returns_the_optimum_under_its_chemistry_and_at_most_it_under_another():
  """40 evaluation episodes: under its own chemistry the plan's return is the trial's value;
  under another episode's chemistry (same items) it is between 0 and that chemistry's optimum,
  and below it for some episodes (a plan made for the wrong chemistry loses)."""
  es = evaluation_set.load(40)
  other = jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), es.chemistry)
  value, own, cross, other_value = map(np.asarray, jax.vmap(_returns)(es.chemistry, es.items,
                                                                      other))
  np.testing.assert_allclose(own, value, atol=1e-4)
  assert (cross >= 0).all() and (cross <= other_value + 1e-4).all()
  assert (cross < other_value - 1).sum() >= 10


def _without_edge(state, vertex, axis):
  """`state` under the first valid graph that lacks the edge at (vertex, axis): the same
  observation (edges are not seen), other dynamics."""
  graph = int(np.flatnonzero(~np.asarray(aenv.GRAPHS)[:, vertex, axis])[0])
  return state.replace(chemistry=state.chemistry.replace(edges=jnp.asarray(aenv.GRAPHS[graph])))


@_fast
def _guess_case(truth, guess):
  actions = plans.best_actions(guess, 0.99, PARAMS)
  return actions, plans.guess_return(actions, truth, guess, 0.99, PARAMS)


def test_guess_return_by_hand():
  g = 0.99
  state = _hand_state()
  # A right guess: the plan is played to the end, the trial's value.
  actions, own = map(np.asarray, _guess_case(state, state))
  np.testing.assert_allclose(own, g ** 3 * 15 + g ** 4, rtol=1e-6)
  np.testing.assert_allclose(own, optimum.trial_value(state, g), rtol=1e-6)
  # A wrong guess: the truth lacks the edge of the plan's first dip, so that dip leaves the stone
  # where it was (the guess sees it move): surprised after one step, the truth's optimum after.
  stone, slot = np.divmod(int(actions[0]) - 1, C.ACTIONS_PER_STONE)
  axis = int(np.asarray(state.potions)[slot - 1]) // 2
  truth = _without_edge(state, int(np.asarray(state.stones)[stone]), axis)
  _, after, _, _, _ = aenv.step(None, truth, actions[0], PARAMS)
  np.testing.assert_array_equal(after.stones, truth.stones)  # the dip did nothing
  _, wrong = _guess_case(truth, state)
  np.testing.assert_allclose(wrong, g * optimum.trial_value(after, g), rtol=1e-6)
  assert float(wrong) < float(own)


def test_guess_return_ignores_the_next_trials_items_and_cashes_when_the_plan_does_not_fit():
  # Three steps left: the plan (3 dips, 2 cash) does not fit; the best is stone 2's +1 now.
  state = _hand_state().replace(t=jnp.int32(17))
  other_items = state.items.replace(stones=jnp.roll(state.items.stones, 1, axis=-1))
  guess = state.replace(items=other_items)  # shows the same now; later trials differ
  actions, value = map(np.asarray, _guess_case(state, guess))
  assert int(actions[0]) == plans.stone_action(2, -1, PARAMS)
  np.testing.assert_allclose(value, 1.0)
  np.testing.assert_allclose(value, optimum.trial_value(state, 0.99))


@_fast
def _guess_bounds(chemistry, items, other_edges):
  """Trial 0 of one episode, undiscounted and exact: (the plan of a guess that differs only in
  its graph played open loop, the same played until its first surprise, the truth's value)."""
  _, truth = aenv.reset_fixed(chemistry, items, PARAMS)
  guess = truth.replace(chemistry=truth.chemistry.replace(edges=other_edges))
  actions = plans.best_actions(guess, 1.0, PARAMS, options=None)
  return (plans.plan_return(actions, truth, 1.0, PARAMS),
          plans.guess_return(actions, truth, guess, 1.0, PARAMS, options=None),
          optimum.trial_value(truth, 1.0, None))


def test_guess_return_lies_between_the_open_loop_return_and_the_optimum():
  """40 evaluation episodes, each guessed with the next episode's graph: continuing the plan
  after a surprise is one way to go on, the optimum another, so plan_return <= guess_return <=
  trial_value; equal to the optimum when the graphs agree, below it for some episodes."""
  es = evaluation_set.load(40)
  other = jnp.roll(es.chemistry.edges, 1, axis=0)
  open_loop, guessed, value = map(np.asarray, jax.vmap(_guess_bounds)(es.chemistry, es.items,
                                                                      other))
  assert (open_loop <= guessed + 1e-4).all() and (guessed <= value + 1e-4).all()
  same = (np.asarray(other) == np.asarray(es.chemistry.edges)).all(axis=(1, 2))
  np.testing.assert_allclose(guessed[same], value[same], atol=1e-4)
  assert (guessed < value - 1).sum() >= 3 and (open_loop < guessed - 1).sum() >= 1
