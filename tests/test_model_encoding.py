"""Encoding of observations and rewards: vocabularies, round trips, errors."""

import json
import os

import numpy as np
import pytest
import jax.numpy as jnp

from mbalchemy.env import constants
from mbalchemy import model as wm
from mbalchemy.model import encoding as enc
from mbalchemy.model import testing

# Same location rule as tests/conftest.py (kept local so any pytest invocation imports this).
FIXTURES = os.environ.get("MBALCHEMY_FIXTURES", os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "fixtures"))


def all_value_rows() -> np.ndarray:
  """ids [MAX_VOCAB, 39]: row k holds id min(k, size_d - 1), so every (dim, value) occurs."""
  k = np.arange(enc.MAX_VOCAB)[:, None]
  return np.minimum(k, enc.OBS_VOCAB_SIZES[None] - 1).astype(np.int32)


def test_vocabularies_are_the_union_of_both_levels():
  assert enc.OBS_VOCAB_SIZES.tolist() == [4, 4, 4, 5, 2] * 3 + [7, 2] * 12
  assert enc.MAX_VOCAB == 7 and enc.OBS_VOCAB_TOTAL == 165
  for d in range(enc.OBS_DIM):
    union = np.union1d(constants.obs_value_sets(False)[d], constants.obs_value_sets(True)[d])
    np.testing.assert_array_equal(enc.OBS_VOCABS[d], union)
    np.testing.assert_array_equal(enc.OBS_VALUES[d, :enc.OBS_VOCAB_SIZES[d]], union)
    assert np.isnan(enc.OBS_VALUES[d, enc.OBS_VOCAB_SIZES[d]:]).all()
  np.testing.assert_array_equal(enc.OBS_OFFSETS[1:], np.cumsum(enc.OBS_VOCAB_SIZES)[:-1])
  np.testing.assert_array_equal(enc.REWARD_VALUES, [-3, -1, 0, 1, 15])


def test_vocabularies_cover_the_measured_value_sets():
  """Every value measured on dm_alchemy (fixture, both levels) encodes; the union is exact."""
  with open(os.path.join(FIXTURES, "obs_value_sets.json")) as f:
    levels = json.load(f)["levels"]
  seen = [set() for _ in range(enc.OBS_DIM)]
  for sets in levels.values():
    for d in range(enc.OBS_DIM):
      values = np.asarray(sets[str(d)], np.float32)  # rounded to 5 decimals
      obs = np.tile(enc.OBS_VALUES[:, 0], (len(values), 1))  # valid elsewhere
      obs[:, d] = values
      seen[d].update(enc.encode_obs_checked(obs)[:, d].tolist())
  assert [len(s) for s in seen] == enc.OBS_VOCAB_SIZES.tolist()


def test_obs_round_trip_on_every_value_exact():
  ids = all_value_rows()
  values = np.asarray(wm.decode_obs(ids))
  assert values.dtype == np.float32
  np.testing.assert_array_equal(enc.encode_obs_checked(values), ids)
  jit_ids, valid = testing.fast_jit(wm.encode_obs)(values)
  np.testing.assert_array_equal(jit_ids, ids)
  assert np.asarray(valid).all()
  np.testing.assert_array_equal(np.asarray(wm.decode_obs(jit_ids)), values)  # bitwise float32
  for d in range(enc.OBS_DIM):  # decoded values are the spec's float32 values
    np.testing.assert_array_equal(np.unique(values[:, d]), enc.OBS_VOCABS[d])


def test_random_obs_round_trip_batched():
  ids = np.asarray(testing.random_obs_ids(np.random.default_rng(0), (4, 50)))
  values = np.asarray(wm.decode_obs(ids))
  np.testing.assert_array_equal(wm.encode_obs_checked(values), ids)
  np.testing.assert_array_equal(wm.encode_obs(values)[0], ids)


def test_reward_round_trip():
  ids = np.arange(enc.NUM_REWARDS, dtype=np.int32)
  values = np.asarray(wm.decode_reward(ids))
  np.testing.assert_array_equal(values, [-3, -1, 0, 1, 15])
  np.testing.assert_array_equal(wm.encode_reward_checked(values), ids)
  np.testing.assert_array_equal(testing.fast_jit(wm.encode_reward)(values)[0], ids)
  assert enc.REWARD_VALUES[enc.ZERO_REWARD_ID] == 0.0


def test_tolerance():
  values = np.asarray(wm.decode_obs(all_value_rows()))
  np.testing.assert_array_equal(enc.encode_obs_checked(values + 5e-5), all_value_rows())
  ids, valid = wm.encode_obs(values + 1e-3)
  assert not np.asarray(valid).any() and (np.asarray(ids) == -1).all()


@pytest.mark.parametrize("dim,value", [(3, 0.0), (15, 2.0), (4, 0.5), (0, -2.0), (38, np.nan)])
def test_out_of_vocabulary_obs_is_an_error(dim, value):
  obs = np.array(wm.decode_obs(all_value_rows()[:3]))
  obs[1, dim] = value
  with pytest.raises(ValueError, match=rf"index \(1, {dim}\) \(dimension {dim}\).*expected one of"):
    enc.encode_obs_checked(obs)
  ids, valid = testing.fast_jit(wm.encode_obs)(obs)
  expected_valid = np.ones(obs.shape, bool)
  expected_valid[1, dim] = False
  np.testing.assert_array_equal(valid, expected_valid)
  assert np.asarray(ids)[1, dim] == -1 and (np.asarray(ids)[expected_valid] >= 0).all()


def test_out_of_vocabulary_reward_and_ids_are_errors():
  with pytest.raises(ValueError, match=r"reward value 2\.0 at index \(2,\).*expected one of"):
    enc.encode_reward_checked(np.float32([0, 1, 2, 15]))
  ids, valid = wm.encode_reward(np.float32([0, 1, 2, 15]))
  np.testing.assert_array_equal(valid, [True, True, False, True])
  np.testing.assert_array_equal(ids, [2, 3, -1, 4])
  bad = all_value_rows()[:2].copy()
  bad[0, 4] = 2  # dimension 4 (used flag) has 2 values
  with pytest.raises(ValueError, match=r"dimension 4.*expected 0 <= id < 2"):
    wm.check_obs_ids(bad)
  with pytest.raises(ValueError, match=r"reward id 5"):
    wm.check_reward_ids(np.int32([0, 5]))
  with pytest.raises(ValueError, match=r"action 40 at index \(1,\)"):
    wm.check_actions(np.int32([0, 40]))
  with pytest.raises(ValueError, match="must be integers"):
    wm.check_actions(np.float32([0, 1]))


def test_model_rejects_out_of_vocabulary_inputs():
  """Eager calls raise; under jit the affected outputs are NaN, never a silent category."""
  net = wm.WorldModel(testing.tiny_config())
  params = testing.random_params(net)
  obs, rew, act = testing.random_batch(1, 2, 4)
  obs = np.array(obs)
  obs[1, 2, 7] = 0.5  # stone feature dim 7 takes values in {-1, 0, 1, 2}
  with pytest.raises(ValueError, match=r"index \(1, 2, 7\) \(dimension 7\)"):
    wm.sequence_nll(net, params, obs, rew, act)
  nll = testing.fast_jit(lambda p, o: wm.sequence_nll(net, p, o, rew, act).total)(params, jnp.asarray(obs))
  nll = np.asarray(nll)
  assert np.isfinite(nll[0]).all()
  assert np.isfinite(nll[1, :1]).all()  # steps before the bad token are unaffected
  assert np.isnan(nll[1, 1])  # o_2 is a bad target of step 1
  assert np.isnan(nll[1, 2:]).all()  # and a bad input from step 2 on
  bad_actions = np.asarray(act).copy()
  bad_actions[0, 0] = -1
  with pytest.raises(ValueError, match="action -1"):
    wm.sequence_nll(net, params, np.asarray(testing.random_batch(1, 2, 4)[0]),
                    rew, bad_actions)
