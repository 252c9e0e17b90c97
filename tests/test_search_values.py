"""Leaf values (`SearchConfig.leaf_value`): the cash-in closed form by hand and its place in
the backup of a real search; the models' "revealed" values and where they apply."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy import search as S
from mbalchemy.env import constants as C
from mbalchemy.search import values
from mbalchemy.search import models as M
from mbalchemy.search import testing as toy
from mbalchemy.search.models import alchemy

PARAMS = aenv.make_params()
GAMMA = 0.99


def _obs(indicators, used=()):
  """An observation whose stones show these reward indicators (features are irrelevant)."""
  obs = np.zeros(C.OBS_DIM, np.float32)
  for s, ind in enumerate(indicators):
    obs[5 * s + 3] = ind
    if s in used:
      obs[5 * s:5 * s + 4] = C.USED_STONE_VALUE
      obs[5 * s + 4] = 1.0
  return jnp.asarray(obs)


def test_cash_in_value_by_hand():
  one, third = 1.0, 1.0 / 3.0
  np.testing.assert_allclose(alchemy.stone_rewards(_obs([one, -third, third])), [15, -1, 1])
  # Best first: 15 now, then 1; the -1 stone is left alone.
  np.testing.assert_allclose(alchemy.cash_in_value(_obs([third, -third, one]), 5, GAMMA),
                             15 + GAMMA * 1, rtol=1e-6)
  # One step left in the trial (step 19): only the best stone.
  np.testing.assert_allclose(alchemy.cash_in_value(_obs([third, -third, one]), 19, GAMMA), 15)
  np.testing.assert_allclose(alchemy.cash_in_value(_obs([third, third, third]), 18, GAMMA),
                             1 + GAMMA, rtol=1e-6)
  # Used stones and negative stones are worth nothing.
  assert float(alchemy.cash_in_value(_obs([one, -1.0, third], used=(0, 2)), 3, GAMMA)) == 0.0


@pytest.mark.slow
def test_first_return_is_reward_plus_discounted_leaf_value():
  """One expansion from real roots (steps 0, 7, 19): Q(a) of the expanded action is
  r + gamma * mean_k V(child_k), V the cash-in value of each child's observation, 0 for a
  child at the trial horizon (step 20 from root 19 with horizon="trial")."""
  keys = jax.random.split(jax.random.key(2), 3)
  _, states = jax.vmap(aenv.reset, in_axes=(0, None))(keys, PARAMS)
  states = states.replace(t=jnp.array([0, 7, 19], jnp.int32))
  model = M.true_chemistry_model(PARAMS, True)
  run = jax.jit(S.search, static_argnames=("model", "config", "num_expansions"))
  observe = jax.vmap(lambda s: aenv.observation(s, PARAMS))
  for horizon in ("episode", "trial"):
    config = S.SearchConfig(leaf_value="cash_in", horizon=horizon)
    out = jax.tree.map(np.asarray, run((), jax.random.key(0), M.true_chemistry_root(states), model,
                                       config, 1))
    for b in range(3):
      a = int(np.argmax(out.root_visits[b]))
      t = int(states.t[b]) + 1
      children = jax.tree.map(lambda x: x[b, 1:1 + config.num_samples],
                              out.tree.decision_payload)
      w = out.tree.chance_weights[b, 0]
      v = np.array([float(alchemy.cash_in_value(o, t, GAMMA)) for o in observe(children)])
      if horizon == "trial" and t % C.STEPS_PER_TRIAL == 0:
        v[:] = 0.0
      reward = out.tree.decision_reward[b, 1]
      np.testing.assert_allclose(out.root_values[b, a], reward + GAMMA * (w @ v) / w.sum(),
                                 rtol=1e-5)
      assert out.tree.chance_reward[b, 0] == reward  # The mean reward itself is unchanged.


def test_cash_in_leaf_value_needs_a_model_with_a_heuristic_value():
  mdp = toy.TabularMDP(jnp.ones((1, 1, 1)), jnp.zeros((1, 1, 1)))
  root = S.Root(payload=jnp.zeros((1,), jnp.int32), step=jnp.zeros((1,), jnp.int32), context=())
  with pytest.raises(ValueError, match="heuristic_value"):
    S.search(mdp, jax.random.key(0), root, toy.toy_model(1), S.SearchConfig(leaf_value="cash_in"),
             1)
  with pytest.raises(ValueError, match="leaf_value='rollout'"):
    S.SearchConfig(leaf_value="rollout")


def test_revealed_leaf_values_are_the_models_values_inside_the_horizon():
  """leaf_value="revealed": a child's leaf value is the model's `Expansion.values` entry, 0 at
  the horizon, at the depth limit and when terminal; a model without values is refused."""
  config = S.SearchConfig(leaf_value="revealed", horizon="trial", max_depth=4)
  assert values.model_value_discount(config) == config.discount
  assert values.model_value_discount(S.SearchConfig(leaf_value="cash_in")) is None
  model = M.true_chemistry_model(PARAMS, True)
  mine = jnp.array([3.0, 5.0, 7.0])
  leaf = lambda root_step, depth, terminal, v=mine: values.leaf_values(
      jnp.int32(root_step), jnp.int32(depth), None, jnp.asarray(terminal), model, config, v)
  np.testing.assert_array_equal(leaf(4, 2, [False, True, False]), [3.0, 0.0, 7.0])
  np.testing.assert_array_equal(leaf(17, 2, [False] * 3), [0.0] * 3)   # Step 20: the horizon.
  np.testing.assert_array_equal(leaf(0, 3, [False] * 3), [0.0] * 3)    # Depth 4 = max_depth.
  with pytest.raises(ValueError, match="revealed"):
    leaf(4, 2, [False] * 3, None)
