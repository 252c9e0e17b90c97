"""Trajectory data: determinism by index, agreement with the simulator, files round trip."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy import data
from mbalchemy import env as aenv
from mbalchemy.env import constants as C

SPEC = data.DatasetSpec(seed=3, num_episodes=50)


@pytest.mark.slow
def test_episode_is_a_pure_function_of_seed_and_index():
  gen = jax.jit(data.generate, static_argnums=2)
  key = SPEC.split_key(data.TRAIN)
  a = gen(key, jnp.array([4, 7, 9]), SPEC.env_params)
  b = gen(key, jnp.array([9, 4]), SPEC.env_params)
  np.testing.assert_array_equal(a.obs[2], b.obs[0])
  np.testing.assert_array_equal(a.actions[0], b.actions[1])
  other = gen(data.DatasetSpec(seed=4).split_key(data.TRAIN), jnp.array([4]), SPEC.env_params)
  assert not np.array_equal(a.obs[0], other.obs[0])


@pytest.mark.slow
def test_generated_episodes_replay_in_the_simulator():
  batch = jax.jit(data.validation_batch, static_argnums=(0, 1, 2))(SPEC, 0, 4)
  assert batch.obs.shape == (4, 201, 39) and batch.rewards.shape == (4, 201)
  assert batch.actions.shape == (4, 200) and (batch.rewards[:, 0] == 0).all()
  # Replaying the actions from the same reset reproduces observations and rewards.
  key = jax.random.fold_in(SPEC.split_key(data.VALIDATION), 2)
  obs, state = aenv.reset(jax.random.split(key)[0], SPEC.env_params)
  np.testing.assert_array_equal(obs, batch.obs[2, 0])
  step = jax.jit(aenv.step, static_argnums=3)
  for t in range(200):
    obs, state, r, _, _ = step(None, state, batch.actions[2, t], SPEC.env_params)
    np.testing.assert_array_equal(obs, batch.obs[2, t + 1])
    assert float(r) == float(batch.rewards[2, t + 1])


@pytest.mark.slow
def test_train_indices_respect_the_finite_dataset_and_differ_from_validation():
  idx = np.concatenate([np.asarray(data.train_indices(SPEC, s, 64)) for s in range(20)])
  assert idx.min() >= 0 and idx.max() < 50 and len(set(idx.tolist())) == 50
  np.testing.assert_array_equal(data.train_indices(SPEC, 5, 8), data.train_indices(SPEC, 5, 8))
  train0 = data.generate(SPEC.split_key(data.TRAIN), jnp.arange(3), SPEC.env_params)
  val0 = data.validation_batch(SPEC, 0, 3)
  assert not np.array_equal(train0.obs, val0.obs)
  inf = data.DatasetSpec(num_episodes=None)
  assert int(jnp.max(data.train_indices(inf, 0, 4096))) > 10**6
  with pytest.raises(ValueError, match="num_episodes=0"):
    data.DatasetSpec(num_episodes=0)
  with pytest.raises(ValueError, match="unknown level"):
    data.DatasetSpec(level="nope")


@pytest.mark.slow
def test_export_and_read_back(tmp_path):
  out = tmp_path / "ds"
  paths = data.export(SPEC, str(out), num_episodes=25, shard_size=10, progress=False)
  assert len(paths) == 3
  ds = data.FileDataset(str(out))
  assert len(ds) == 25
  ref = data.generate(SPEC.split_key(data.TRAIN), jnp.arange(25), SPEC.env_params)
  back = ds.episodes(np.arange(25))
  np.testing.assert_array_equal(back.obs, np.asarray(ref.obs))  # exact, float32 thirds
  np.testing.assert_array_equal(back.rewards, np.asarray(ref.rewards))
  np.testing.assert_array_equal(back.actions, np.asarray(ref.actions))
  b1, b2 = ds.train_batch(3, 8), ds.train_batch(3, 8)
  np.testing.assert_array_equal(b1.obs, b2.obs)
  # Resume: a deleted shard is rewritten, the others are kept; other settings are refused.
  mtime = (out / "shard_00000.npz").stat().st_mtime_ns
  (out / "shard_00002.npz").unlink()
  data.export(SPEC, str(out), num_episodes=25, shard_size=10, progress=False)
  assert (out / "shard_00002.npz").exists() and (out / "shard_00000.npz").stat().st_mtime_ns == mtime
  with pytest.raises(ValueError, match="other settings"):
    data.export(SPEC, str(out), num_episodes=30, shard_size=10, progress=False)
  (out / "shard_00001.npz").unlink()
  with pytest.raises(FileNotFoundError, match="incomplete"):
    data.FileDataset(str(out))
  assert C.OBS_DIM == back.obs.shape[-1]


@pytest.mark.slow
def test_generated_batches_carry_the_reset_chemistry():
  spec = data.DatasetSpec(seed=5, num_episodes=100)
  batch = jax.jit(data.validation_batch, static_argnums=(0, 1, 2))(spec, 7, 3)
  # Episode i's reset key, as `data.generate` derives it.
  keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(
      spec.split_key(data.VALIDATION), i))[0])(7 + jnp.arange(3))
  _, states = jax.jit(jax.vmap(lambda k: aenv.reset(k, spec.env_params)))(keys)
  for got, want in zip(jax.tree.leaves(batch.chemistry), jax.tree.leaves(states.chemistry)):
    np.testing.assert_array_equal(got, want)
  assert len(np.unique(np.asarray(batch.chemistry.potion_map_index))) > 1  # Not one repeated.
