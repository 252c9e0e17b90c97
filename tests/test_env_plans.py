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
