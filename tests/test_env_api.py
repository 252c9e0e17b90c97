"""API contracts of mbalchemy.env: errors, transforms, wrappers, variants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import env as aenv
from mbalchemy.env import wrappers
from tests.conftest import L_EVAL, L_ROT, items_from_trials, load_fixture

PARAMS = aenv.make_params(L_EVAL)


def _fixture_episode(level=L_EVAL, i=0):
  ep = load_fixture(f"trajectories_{level}.json")["episodes"][i]
  return aenv.chemistry_from_dict(ep["chemistry"]), items_from_trials(ep["trials"]), ep


def test_unknown_level_names_the_value():
  with pytest.raises(ValueError, match=r"unknown level 'no_such_level'.*perceptual_mapping"):
    aenv.make_params("no_such_level")
  assert aenv.make_params("alchemy/" + L_ROT).rotation
  assert aenv.make_params(L_EVAL, end_trial_action=True).num_actions == 41


@pytest.mark.parametrize("action", [-1, 40, 1000])
def test_out_of_range_action_raises_at_the_boundary(action):
  _, state = aenv.reset(jax.random.key(0), PARAMS)
  with pytest.raises(ValueError, match=rf"action {action} is out of range.*\[0, 40\)"):
    aenv.step(None, state, action, PARAMS)
  with pytest.raises(ValueError, match="integer scalar"):
    aenv.step(None, state, 1.5, PARAMS)


def test_out_of_range_action_inside_jit_is_a_noop():
  """Documented: inside jit an out-of-range action uses a step and does nothing else."""
  obs, state = aenv.reset(jax.random.key(0), PARAMS)
  step = jax.jit(aenv.step, static_argnums=3)
  for action in (-5, 40, 99):
    obs2, state2, reward, done, info = step(None, state, action, PARAMS)
    np.testing.assert_array_equal(obs2, obs)
    assert float(reward) == 0 and bool(info["invalid_action"]) and not bool(done)
    assert int(state2.t) == 1
    np.testing.assert_array_equal(state2.stones, state.stones)
  assert not bool(step(None, state, 0, PARAMS)[4]["invalid_action"])


def test_malformed_chemistry_and_items_raise():
  chem, items, ep = _fixture_episode()
  bad = [
      (chem.replace(potion_perm=np.array([0, 0, 1])), "potion_perm must be a permutation"),
      (chem.replace(potion_signs=np.array([1, 0, 1])), "potion_signs must be 3 values"),
      (chem.replace(stone_signs=np.array([1, 1])), "stone_signs must be 3 values"),
      (chem.replace(rotation=np.int32(2)), "rotation 2 given for a level without rotation"),
      (chem.replace(edges=np.zeros((8, 3), bool)), "is not one of the 109 valid graphs"),
      (chem.replace(edges=np.ones((8, 2), bool)), r"edges must have shape \(8, 3\)"),
  ]
  for c, msg in bad:
    with pytest.raises(ValueError, match=msg):
      aenv.reset_fixed(c, items, PARAMS)
  with pytest.raises(ValueError, match=r"items.stones must have shape \(10, 3\)"):
    aenv.reset_fixed(chem, items.replace(stones=items.stones[:9]), PARAMS)
  with pytest.raises(ValueError, match=r"items.potions must be integers in \[0, 6\)"):
    aenv.reset_fixed(chem, items.replace(potions=items.potions + 3), PARAMS)
  with pytest.raises(ValueError, match="rotation_matrix"):
    aenv.chemistry_from_dict(dict(ep["chemistry"], rotation_matrix=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]))
  with pytest.raises(ValueError, match="12 edge flags"):
    aenv.edges_from_cube_edge_flags([1] * 11)


@pytest.mark.slow
def test_jit_equals_no_jit_and_vmap_equals_single():
  keys = jax.random.split(jax.random.key(5), 4)
  actions = jax.random.randint(jax.random.key(6), (30, 4), 0, 40)

  def run(key, acts):
    obs, s = aenv.reset(key, PARAMS)
    out = []
    for a in acts:
      obs, s, r, d, _ = aenv.step(None, s, a, PARAMS)
      out.append((obs, r))
    return out

  eager = [run(k, actions[:, i].tolist()) for i, k in enumerate(keys)]
  vreset = jax.jit(jax.vmap(aenv.reset, in_axes=(0, None)), static_argnums=1)
  vstep = jax.jit(jax.vmap(aenv.step, in_axes=(None, 0, 0, None)), static_argnums=3)
  _, s = vreset(keys, PARAMS)
  for t in range(30):
    obs, s, r, _, _ = vstep(None, s, actions[t], PARAMS)
    for i in range(4):
      np.testing.assert_array_equal(obs[i], eager[i][t][0])
      assert float(r[i]) == float(eager[i][t][1])


def test_reset_fixed_reads_chemistry_from_state_not_observation():
  chem, items, ep = _fixture_episode(L_ROT, 1)
  obs, state = aenv.reset_fixed(chem, items, aenv.make_params(L_ROT))
  np.testing.assert_allclose(obs, ep["observations"][0], atol=1e-6)
  np.testing.assert_array_equal(state.chemistry.edges, chem.edges)
  assert int(state.chemistry.rotation) == ep["chemistry"]["rotation_index"]


def test_finished_episode_is_frozen():
  chem, items, ep = _fixture_episode()
  step = jax.jit(aenv.step, static_argnums=3)
  _, s = aenv.reset_fixed(chem, items, PARAMS)
  for a in ep["actions"]:
    obs, s, r, done, _ = step(None, s, a, PARAMS)
  assert bool(done) and int(s.t) == 200
  obs2, s2, r2, done2, info = step(None, s, 1, PARAMS)
  np.testing.assert_array_equal(obs2, obs)
  assert float(r2) == 0 and bool(done2) and int(s2.t) == 200


def test_resample_future_items_keeps_past_and_current_trials():
  _, state = aenv.reset(jax.random.key(7), PARAMS)
  state = state.replace(t=jnp.int32(47))  # trial 2
  new = aenv.resample_future_items(jax.random.key(8), state, PARAMS)
  np.testing.assert_array_equal(new.items.stones[:3], state.items.stones[:3])
  np.testing.assert_array_equal(new.items.potions[:3], state.items.potions[:3])
  assert not np.array_equal(new.items.potions[3:], state.items.potions[3:])


@pytest.mark.slow
def test_auto_reset_wrappers():
  """After the 200th step the observation is a fresh reset; batched == unbatched semantics."""
  batch = 3
  vreset = jax.vmap(aenv.reset, in_axes=(0, None))
  _, states = vreset(jax.random.split(jax.random.key(9), batch), PARAMS)
  step_b = jax.jit(wrappers.batched_auto_reset_step, static_argnums=3)
  step_u = jax.jit(jax.vmap(wrappers.auto_reset_step, in_axes=(0, 0, 0, None)), static_argnums=3)
  s_b = s_u = states
  for t in range(201):
    a = jnp.full(batch, (t * 7) % 40)
    obs_b, s_b, r_b, d_b, info_b = step_b(jax.random.key(t), s_b, a, PARAMS)
    obs_u, s_u, r_u, d_u, info_u = step_u(jax.random.split(jax.random.key(t), batch), s_u, a, PARAMS)
    np.testing.assert_array_equal(d_b, d_u)
    np.testing.assert_array_equal(r_b, r_u)
    if t < 199:
      np.testing.assert_array_equal(obs_b, obs_u)  # Same episodes until the first reset.
    for obs, s, d, info in ((obs_b, s_b, d_b, info_b), (obs_u, s_u, d_u, info_u)):
      assert bool(d.all()) == (t == 199)
      np.testing.assert_array_equal(obs, jax.vmap(aenv.observation, in_axes=(0, None))(s, PARAMS))
      if t == 199:
        assert (s.t == 0).all() and (obs[:, 16::2] == 0).all()
        assert not np.array_equal(info["terminal_obs"], obs)
  assert (s_b.t == 1).all()


def test_end_trial_action_variant():
  params = aenv.make_params(L_EVAL, end_trial_action=True)
  obs, s = aenv.reset(jax.random.key(10), params)
  step = jax.jit(aenv.step, static_argnums=3)
  obs1, s1, r, done, info = step(None, s, 1, params)  # 1 = no-op
  np.testing.assert_array_equal(obs1, obs)
  _, s2, r, done, info = step(None, s1, 0, params)   # 0 = end trial
  assert int(s2.t) == 20 and bool(info["new_trial"])
  np.testing.assert_array_equal(s2.stones, s.items.stones[1])
  # Stone 0 into the cauldron is action 2 (shifted by one).
  _, s3, r, _, _ = step(None, s2, 2, params)
  assert not bool(s3.stone_exists[0])
  for _ in range(9):
    _, s2, r, done, info = step(None, s2, 0, params)
  assert bool(done) and int(s2.t) == 200


def test_split_observation_inverts_the_layout_of_observation():
  params = aenv.make_params()

  @jax.jit  # One program: eagerly, the reset's primitives would each compile on their own.
  def observations(key):
    _, states = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(key, 2), params)
    return jax.vmap(lambda s: aenv.observation(s, params))(states)

  obs = observations(jax.random.key(5))
  stones, potions = aenv.split_observation(obs)
  assert stones.shape == (2, aenv.NUM_STONES, 5) and potions.shape == (2, aenv.NUM_POTIONS, 2)
  # Per stone: 3 coordinates in {-1, 1}, its reward indicator and "used" (0 at reset).
  np.testing.assert_array_equal(np.abs(stones[..., :3]), 1.0)
  np.testing.assert_array_equal(stones[..., 4], 0.0)
  np.testing.assert_array_equal(potions[..., 1], 0.0)
  one_stones, one_potions = aenv.split_observation(obs[1])
  np.testing.assert_array_equal(one_stones, stones[1])
  np.testing.assert_array_equal(np.concatenate([one_stones.reshape(-1), one_potions.reshape(-1)]),
                                obs[1])
