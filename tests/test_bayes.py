"""Exact Bayesian predictor: hand-computed floor, its support == the simulator's, bad input."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy import train
from mbalchemy.model import bayes

ROTATION_LEVEL = "perceptual_mapping_randomized_with_rotation_and_random_bottleneck"


@functools.lru_cache(maxsize=None)
def _hypotheses(level):
  return bayes.hypotheses(aenv.make_params(level))


@functools.partial(jax.jit, static_argnums=0)
def _episode(level, key):
  """One uniform-random episode with its true chemistry: (obs [201, 39], actions [200], chem)."""
  params = aenv.make_params(level)
  k_reset, k_act = jax.random.split(key)
  obs0, state = aenv.reset(k_reset, params)
  actions = jax.random.randint(k_act, (aenv.EPISODE_LENGTH,), 0, params.num_actions)
  return jnp.concatenate([obs0[None], _rollout(params, state, actions)]), actions, state.chemistry


def _rollout(params, state, actions):
  def body(state, a):
    obs, state, _, _, _ = aenv.step(None, state, a, params)
    return state, obs

  return jax.lax.scan(body, state, actions)[1]


def test_hypothesis_counts_and_prior():
  assert _hypotheses(aenv.DEFAULT_LEVEL).size == 8 * 48 * 109
  assert _hypotheses(ROTATION_LEVEL).size == 4 * 8 * 48 * 109
  assert _hypotheses("all_fixed").size == 1
  for level in (aenv.DEFAULT_LEVEL, ROTATION_LEVEL):
    np.testing.assert_allclose(jax.nn.logsumexp(_hypotheses(level).log_prior), 0.0, atol=1e-5)


@pytest.mark.slow
def test_fixed_level_floor_is_the_fresh_items_entropy():
  """A level with one chemistry: every step is certain except the 9 trial starts' fresh items."""
  obs, actions, _ = _episode("all_fixed", jax.random.key(0))
  obs_nll, reward_nll = bayes.sequence_nll(_hypotheses("all_fixed"), obs[None], actions[None])
  parts = train.split_nll(obs_nll, reward_nll)
  np.testing.assert_allclose(bayes.FRESH_ITEMS_NATS, 3 * np.log(8) + 12 * np.log(6))
  np.testing.assert_allclose(parts["trial_start"], 9 * bayes.FRESH_ITEMS_NATS / 200, rtol=1e-6)
  np.testing.assert_allclose(parts["chemistry"], 0.0, atol=1e-6)
  np.testing.assert_allclose(parts["total"], parts["trial_start"], atol=1e-6)


def _replay_consistent(level, obs, actions, idx):
  """bool[n, 201]: hypothesis idx[i] reproduces obs[:T + 1] in the simulator (column T), given
  the items that it would have to have drawn (decoded from each trial's first observation)."""
  params, hyp = aenv.make_params(level), _hypotheses(level)
  chems = jax.tree.map(lambda x: x[idx], hyp.chemistry)
  firsts = obs[::aenv.STEPS_PER_TRIAL][:aenv.NUM_TRIALS]                  # [10, 39]
  codes = np.asarray(bayes.feature_code(firsts[:, :15].reshape(10, 3, 5)[..., :3]))  # [10, 3]
  colours = np.rint((firsts[:, 15::2] + 1.0) * 3.0).astype(int)           # [10, 12]
  stones = np.asarray(hyp.latent_of_code)[idx][:, codes]                  # [n, 10, 3]
  potions = np.asarray(hyp.latent_of_colour)[idx][:, colours]             # [n, 10, 12]
  items = aenv.Items(stones=jnp.asarray(np.maximum(stones, 0)), potions=jnp.asarray(potions))

  @jax.jit
  @jax.vmap
  def replay(chem, items):
    obs0, state = aenv.reset_fixed(chem, items, params)
    return jnp.concatenate([obs0[None], _rollout(params, state, jnp.asarray(actions))])

  same = (np.abs(np.asarray(replay(chems, items)) - obs[None]) < 1e-6).all(-1)  # [n, 201]
  # Trial k's items are decodable or not; they matter from observation 20 k on.
  decodable = (stones >= 0).all(-1)[:, np.minimum(np.arange(201) // 20, 9)]     # [n, 201]
  return np.cumprod(same & decodable, axis=1).astype(bool)


@pytest.mark.slow
@pytest.mark.parametrize("level,seed", [(aenv.DEFAULT_LEVEL, 1), (ROTATION_LEVEL, 2)])
def test_posterior_support_is_exactly_the_chemistries_the_simulator_agrees_with(level, seed):
  """After T steps a chemistry keeps weight iff the simulator, run with it (and the items it
  implies), reproduces every observation so far; the true chemistry always survives."""
  hyp = _hypotheses(level)
  obs, actions, truth = jax.device_get(_episode(level, jax.random.key(seed)))
  true_index = bayes.chemistry_index(hyp, truth)
  rng = np.random.default_rng(seed)
  same_maps = true_index - true_index % 109 + np.arange(109)  # all graphs, the true maps
  alive_at = {}
  for num_steps in (25, 200):
    nll, log_w = jax.jit(bayes.episode_nll)(hyp, obs[:num_steps + 1], actions[:num_steps])
    alive_at[num_steps] = np.flatnonzero(np.isfinite(np.asarray(log_w)))
    assert np.isfinite(np.asarray(nll)).all() and true_index in alive_at[num_steps]
  subset = np.unique(np.concatenate([same_maps, rng.choice(hyp.size, 150, replace=False),
                                     *[rng.choice(a, min(50, a.size), replace=False)
                                       for a in alive_at.values()]]))
  expected = _replay_consistent(level, obs, actions, subset)
  for num_steps, alive in alive_at.items():
    np.testing.assert_array_equal(np.isin(subset, alive), expected[:, num_steps], err_msg=num_steps)
  # The posterior has learned something: far fewer chemistries than the prior's support.
  assert alive_at[200].size < hyp.size / 100


@pytest.mark.slow
def test_floor_on_validation_episodes_is_below_the_model_targets():
  """Statistical (10 episodes, seed-fixed stream): the chemistry part of the exact predictor falls
  over the trials and the total sits between the fresh items' floor and the paper's 1.31."""
  spec = data.DatasetSpec(seed=0, num_episodes=100)
  batch = jax.jit(data.validation_batch, static_argnums=(0, 1, 2))(spec, 0, 10)
  obs_nll, reward_nll = jax.jit(bayes.sequence_nll)(_hypotheses(spec.level), batch.obs,
                                                    batch.actions)
  parts, by_trial = train.split_nll(obs_nll, reward_nll), train.split_by_trial(obs_nll, reward_nll)
  assert 9 * bayes.FRESH_ITEMS_NATS / 200 < float(parts["total"]) < 1.31
  chem = np.asarray(by_trial["chemistry"])
  assert chem[0] > 2 * chem[2] > 0 and chem[-1] < 0.01 * chem[0] + 1e-6


def test_bad_input_is_refused():
  with pytest.raises(ValueError, match="end-trial action"):
    bayes.hypotheses(aenv.make_params(end_trial_action=True))
  chem = jax.tree.map(lambda x: x[0], _hypotheses(aenv.DEFAULT_LEVEL).chemistry)
  with pytest.raises(ValueError, match="not in the level's support"):
    bayes.chemistry_index(_hypotheses("all_fixed"), chem.replace(stone_signs=-chem.stone_signs))
