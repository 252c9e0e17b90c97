"""The world model on real simulator rollouts (both benchmark levels)."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import env as aenv
from mbalchemy import model as wm
from mbalchemy.model import encoding as enc
from mbalchemy.model import testing

LEVEL = aenv.DEFAULT_LEVEL  # the benchmark level (the fixture test covers both levels' value sets)
NUM_EPISODES = 8


def _rollouts(level: str, seed: int):
  """Uniform-random episodes in the model's layout: obs [B, 201, 39], rewards [B, 201]
  (r_0 = 0), actions [B, 200]."""
  params = aenv.make_params(level)

  @testing.fast_jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    obs0, s0 = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(k_reset, NUM_EPISODES),
                                                       params)
    actions = jax.random.randint(k_act, (aenv.EPISODE_LENGTH, NUM_EPISODES), 0, aenv.NUM_ACTIONS)

    def body(s, a):
      o, s, r, _, _ = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))(None, s, a, params)
      return s, (o, r)

    _, (obs, rewards) = jax.lax.scan(body, s0, actions)
    obs = jnp.concatenate([obs0[None], obs]).swapaxes(0, 1)
    rewards = jnp.concatenate([jnp.zeros((1, NUM_EPISODES)), rewards]).swapaxes(0, 1)
    return obs, rewards, actions.T.astype(jnp.int32)

  return tuple(np.asarray(x) for x in run(jax.random.key(seed)))


@pytest.fixture(scope="module")
def rollouts():
  return _rollouts(LEVEL, seed=0)


@pytest.mark.slow
def test_vocabularies_cover_simulated_data(rollouts):
  """Every simulated observation and reward encodes; ids decode back to the same floats."""
  obs, rewards, _ = rollouts
  ids = wm.encode_obs_checked(obs)  # raises on any out-of-vocabulary value
  np.testing.assert_array_equal(np.asarray(wm.decode_obs(ids)), obs)
  rids = wm.encode_reward_checked(rewards)
  np.testing.assert_array_equal(np.asarray(wm.decode_reward(rids)), rewards)
  assert (rids[:, 0] == enc.ZERO_REWARD_ID).all()
  # Uniform-random play reaches most of the vocabulary (1600 steps).
  seen = sum(len(np.unique(ids[..., d])) for d in range(enc.OBS_DIM))
  assert seen >= 0.9 * (enc.OBS_VOCAB_SIZES.sum() - 9), seen  # 9: no 0 features without rotation


def test_nll_of_real_episodes_is_finite(rollouts):
  net = wm.WorldModel(testing.tiny_config())
  params = testing.random_params(net)
  obs, rewards, actions = rollouts
  nll = testing.fast_jit(lambda o, r, a: wm.sequence_nll(net, params, o, r, a))
  full = nll(obs, rewards, actions)
  assert full.total.shape == (NUM_EPISODES, aenv.EPISODE_LENGTH)
  assert np.isfinite(np.asarray(full.total)).all()
  np.testing.assert_allclose(full.total, full.obs.sum(-1) + full.reward, rtol=1e-6, atol=1e-4)
