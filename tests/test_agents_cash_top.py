"""`SearchConfig.cash_top`: a stone at the best corner (+15) is cashed at once. The observation's
test by hand, and inside the planner it replaces the search's action exactly where such a stone
is in view."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.agents import adapters
from mbalchemy.env import actions, evaluation_set, plans
from mbalchemy.search import models as M
from tests.test_env_optimum import _hand_state  # stones (-,-,-), (-,-,-), (-,+,+)

PARAMS = aenv.make_params()
ENV = aenv.make_params(evaluation_set.LEVEL)
TOP = 7  # The vertex (+,+,+) of the latent cube, worth +15 under the identity stone map.


def _obs(state, params=PARAMS):
  return aenv.observation(state, params)


def test_top_stone_cash_by_hand():
  state = _hand_state()
  assert tuple(map(int, actions.top_stone_cash(_obs(state), PARAMS))) == (0, 0)
  one = state.replace(stones=state.stones.at[2].set(TOP))  # (-,+,+) moved to (+,+,+).
  assert tuple(map(int, actions.top_stone_cash(_obs(one), PARAMS))) == (
      1, plans.stone_action(2, -1, PARAMS))
  two = one.replace(stones=one.stones.at[1].set(TOP))  # The first of two is cashed.
  assert int(actions.top_stone_cash(_obs(two), PARAMS)[1]) == plans.stone_action(1, -1, PARAMS)
  cashed = two.replace(stone_exists=jnp.array([True, False, True]))  # A used stone is not one.
  assert int(actions.top_stone_cash(_obs(cashed), PARAMS)[1]) == plans.stone_action(2, -1, PARAMS)
  # A level with the end-trial action (index 0) shifts the stone actions by one.
  ended = aenv.make_params(end_trial_action=True)
  assert int(actions.top_stone_cash(_obs(one, ended), ended)[1]) == (
      plans.stone_action(2, -1, ended)) == plans.stone_action(2, -1, PARAMS) + 1
  with pytest.raises(ValueError, match="cash_top"):
    S.SearchConfig(cash_top=1)


@pytest.mark.slow
def test_bayes_planner_cashes_a_top_stone_and_otherwise_plays_its_search():
  """At t = 0 of 6 episodes (vmapped act, the same keys), 3 of them with stone 1 moved to the
  best corner: with the switch those 3 play stone 1's cash and the other 3 what the planner
  without the switch plays."""
  tables = M.bayes_params(ENV)
  config = S.SearchConfig(horizon="trial", leaf_value="revealed", temperature=0.0)
  on = adapters.bayes_planner(ENV, dataclasses.replace(config, cash_top=True), 6)
  off = adapters.bayes_planner(ENV, config, 6)
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(jax.random.key(2), 6), ENV)
  # The latent vertex whose indicator is 1 (+15) is the same under every stone map.
  moved = jnp.arange(6) < 3
  states = states.replace(stones=jnp.where(moved[:, None] & (jnp.arange(3) == 1)[None],
                                           TOP, states.stones))
  obs = jax.vmap(aenv.observation, in_axes=(0, None))(states, ENV)
  top = np.asarray(jax.vmap(lambda o: actions.top_stone_cash(o, ENV)[0])(obs))
  keys = jax.random.split(jax.random.key(3), 6)

  @jax.jit
  def play():
    def act(policy):
      init = jax.vmap(policy.init, in_axes=(None, 0, None))(tables, keys, ENV)
      return jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))(
          tables, keys, init, obs, jnp.zeros(6), jnp.int32(0), states, ENV)[0]
    return act(on), act(off)

  on_actions, off_actions = map(np.asarray, play())
  np.testing.assert_array_equal(top[:3], True)  # Moved to the top: seen as such.
  np.testing.assert_array_equal(on_actions[top], plans.stone_action(1, -1, ENV))
  np.testing.assert_array_equal(on_actions[~top], off_actions[~top])
  assert (off_actions[top] != plans.stone_action(1, -1, ENV)).any()  # The switch did something.
