"""The trial optimum once the chemistry is known (`mbalchemy.env.optimum`): by hand, and as the
exact value function along the oracle's own plan, from the middle of trials too."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy.env import constants as C
from mbalchemy.env import evaluation_set, optimum

PARAMS = aenv.make_params()
_fast = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _hand_state():
  """Full cube, identity maps; stones (-,-,-), (-,-,-), (-,+,+); potions +x, +y, +z, 9 x -x
  (`test_trial_plan_hand_case`: the best is 16, one stone at 15 and one at +1, after 3 dips)."""
  chem = aenv.Chemistry(potion_perm=jnp.arange(3), potion_signs=jnp.ones(3, jnp.int32),
                        stone_signs=jnp.ones(3, jnp.int32), rotation=jnp.int32(0),
                        edges=jnp.asarray(aenv.GRAPHS[0] | True))
  stones = jnp.array([0, 0, 6])
  potions = jnp.array([1, 3, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0])
  items = aenv.Items(stones=jnp.tile(stones, (10, 1)), potions=jnp.tile(potions, (10, 1)))
  return aenv.reset_fixed(chem, items, PARAMS)[1]


@pytest.mark.slow
def test_trial_value_by_hand():
  state = _hand_state()
  g = 0.99
  # Three dips, then 15 and 1 cashed at steps 3 and 4 from now.
  np.testing.assert_allclose(optimum.trial_value(state, g), g ** 3 * 15 + g ** 4, rtol=1e-6)
  np.testing.assert_allclose(optimum.trial_value(state, 1.0), 16.0)
  # Four steps left: the plan (5 steps) does not fit; cashing now gives +1 (stone 2).
  np.testing.assert_allclose(optimum.trial_value(state.replace(t=jnp.int32(16)), g), 1.0)
  # Stone 2 used and the +x potion gone: nothing reaches a positive vertex but (-,+,+) = +1
  # via +y, +z (2 dips), so 1 after two dips.
  gone = state.replace(stone_exists=jnp.array([True, True, False]),
                       potion_exists=jnp.arange(12) != 0)
  np.testing.assert_allclose(optimum.trial_value(gone, g), g ** 2, rtol=1e-6)
  # No stone left: 0.
  assert float(optimum.trial_value(state.replace(stone_exists=jnp.zeros(3, bool)), g)) == 0.0


@_fast
def _along_the_plan(chemistry, items):
  """Trial 0 of one episode played by the oracle's plan: (its best, trial_value (discount 1)
  of the state before each of the 20 steps, the rewards, the plan's length)."""
  _, state = aenv.reset_fixed(chemistry, items, PARAMS)
  actions, best = agents.trial_plan(chemistry, state.stones, state.potions, PARAMS)

  def body(s, a):
    v = jnp.stack([optimum.trial_value(s, 1.0, None), optimum.trial_value(s, 1.0)])
    _, s, r, _, _ = aenv.step(None, s, a, PARAMS)
    return s, (v, r)

  _, (v, r) = jax.lax.scan(body, state, actions)
  return best, v, r, jnp.sum(actions != PARAMS.end_trial_action)


@pytest.mark.slow
def test_trial_value_is_the_value_function_along_the_optimal_plan():
  """With discount 1, at every state of the oracle's plan, the value is what the plan still
  collects: value(s_i) = sum_{j >= i} r_j, and value(s_0) = the trial's optimum; the states
  after dips and cashes test the used stones and potions. Both the exact allocation and the
  search's (`SEARCH_OPTIONS` groups per stone). 60 episodes of the evaluation set;
  trials whose plan fills all 20 steps (the value may then fall back to cashing) are left
  out, and must be rare."""
  es = evaluation_set.load(60)
  best, v, r, length = jax.tree.map(np.asarray, jax.vmap(_along_the_plan)(es.chemistry, es.items))
  full = length >= C.STEPS_PER_TRIAL
  assert full.sum() <= 3
  to_go = np.cumsum(r[:, ::-1], axis=1)[:, ::-1]
  for mode in range(2):
    np.testing.assert_allclose(v[~full, :, mode], to_go[~full], atol=1e-4)
    np.testing.assert_allclose(v[~full, 0, mode], best[~full], atol=1e-4)
  assert (best > 0).mean() > 0.9  # Not a vacuous case: most trials pay.
