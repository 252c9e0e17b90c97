"""Sampling (o_{t+1}, r_{t+1}) from e_t matches the model's probabilities (statistical).

All draws use fixed seeds, so the outcomes are deterministic; the stated
tolerances are what a correct sampler passes with probability > 0.999.
"""


import numpy as np
import pytest
import scipy.stats
import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.model import encoding as enc
from mbalchemy.model import testing

K = 10_000
Z_MAX = 5.5  # per-cell bound on |z|; < 2,200 cells -> false alarm < 1e-4
P_MIN = 1e-3  # chi-square p-value bound


def _chi2_pvalue(counts, probs):
  """Chi-square goodness of fit, pooling cells whose expected count is < 5."""
  counts, expected = np.asarray(counts, float).ravel(), K * np.asarray(probs, float).ravel()
  small = expected < 5
  counts = np.append(counts[~small], counts[small].sum())
  expected = np.append(expected[~small], expected[small].sum())
  keep = expected > 0
  assert counts[~keep].sum() == 0  # nothing drawn where the model puts no mass
  return scipy.stats.chisquare(counts[keep], expected[keep] * counts.sum() / expected[keep].sum()
                               ).pvalue


def _z_scores(obs, probs):
  """z-scores of E[(onehot_i - p_i) w] = 0 with w = 1 and w = [o_{i-1} = u] for every u.

  Under the model, onehot(o_i) - p_i(. | o[:i]) has mean 0 given any function of
  o[:i]; weighting by the previous dimension's value makes the test check the
  conditionals, not only the marginals. Cells whose expected count of hits or
  of misses is below 10 (where a z-score is not close to normal) are pooled
  and returned separately.

  Args:
    obs: int[K, 39] samples; probs: [K, 39, V] conditionals to test.

  Returns:
    z [39, V, 1 + V] (0 on pooled cells), and the pooled cells' observed and
    expected hit counts.
  """
  onehot = jax.nn.one_hot(obs, enc.MAX_VOCAB)  # [K, 39, V]
  prev = jnp.concatenate([jnp.ones_like(onehot[:, :1]), onehot[:, :-1]], axis=1)
  weights = jnp.concatenate([jnp.ones_like(onehot[..., :1]), prev], axis=-1)  # [K, 39, 1 + V]
  hits = jnp.einsum("kdv,kdu->dvu", onehot, weights)
  expected = jnp.einsum("kdv,kdu->dvu", probs, weights)
  expected_misses = jnp.einsum("kdv,kdu->dvu", 1 - probs, weights)
  var = jnp.einsum("kdv,kdu->dvu", probs * (1 - probs), weights)
  normal = (expected >= 10) & (expected_misses >= 10)
  z = jnp.where(normal, (hits - expected) / jnp.sqrt(jnp.maximum(var, 1e-30)), 0.0)
  return z, jnp.where(normal, 0.0, hits).sum(), jnp.where(normal, 0.0, expected).sum()


@pytest.mark.slow
@pytest.mark.parametrize("obs_head", ["gru+linear", "linear"])
def test_sampled_frequencies_match_model_probabilities(obs_head):
  net = wm.WorldModel(testing.tiny_config(obs_head=obs_head))
  params = testing.random_params(net, seed=1, scale=1.5)
  e_dim = net.config.embed_dim
  e, e_other = jax.random.normal(jax.random.key(0), (2, e_dim))
  # Inputs for p(o_1 | o_0 = v): dimension 0 takes each of its values.
  dim0_values = np.zeros((enc.MAX_VOCAB, enc.OBS_DIM), np.int32)
  dim0_values[:, 0] = np.minimum(np.arange(enc.MAX_VOCAB), enc.OBS_VOCAB_SIZES[0] - 1)

  @testing.fast_jit
  def run(key, e, e_other):
    obs, rew = wm.sample_next(net, params, key, e, K)
    # Teacher-forced conditionals p_i(. | o[:i]) in one call, for: the samples; the
    # samples under another sample's prefix; the samples under another encoding; and
    # dimension 0 set to each of its values (for p(o_1 | o_0)).
    ids = jnp.concatenate([obs, jnp.roll(obs, 1, axis=0), obs, jnp.asarray(dim0_values)])
    es = jnp.concatenate([jnp.broadcast_to(e, (2 * K, e_dim)), jnp.broadcast_to(e_other, (K, e_dim)),
                          jnp.broadcast_to(e, (enc.MAX_VOCAB, e_dim))])
    probs = jax.nn.softmax(net.apply(params, es, ids, method=wm.WorldModel.obs_logits), axis=-1)
    p, p_rolled, p_other, p_dim0 = jnp.split(probs, [K, 2 * K, 3 * K])
    reward_probs = jax.nn.softmax(net.apply(params, jnp.stack([e, e_other]),
                                            method=wm.WorldModel.reward_logits))
    return dict(
        obs=obs, rew=rew, p=p, p_dim0=p_dim0,
        z=_z_scores(obs, p),
        z_rolled=_z_scores(obs, p_rolled),
        z_other=_z_scores(obs, p_other),
        rolled_max_diff=jnp.abs(p_rolled - p).max(),
        p_rew=reward_probs[0], p_rew_other=reward_probs[1],
        log_prob=wm.log_prob(net, params, jnp.broadcast_to(e, (8, e_dim)), obs[:8], rew[:8]),
    )

  out = jax.tree_util.tree_map(np.asarray, run(jax.random.key(42), e, e_other))
  obs, rew = out["obs"], out["rew"]
  assert obs.shape == (K, enc.OBS_DIM) and rew.shape == (K,)
  assert obs.dtype == np.int32 and rew.dtype == np.int32
  assert ((obs >= 0) & (obs < enc.OBS_VOCAB_SIZES)).all()  # never a padded category
  assert ((rew >= 0) & (rew < enc.NUM_REWARDS)).all()

  # 1. Every conditional p_i(. | o[:i]) of every dimension (martingale z-scores).
  z, rare_hits, rare_expected = out["z"]
  z_max = float(np.abs(z).max())
  assert z_max < Z_MAX, z_max
  assert (z != 0).sum() > 200  # most cells are tested
  assert rare_hits <= rare_expected + Z_MAX * np.sqrt(rare_expected) + 5, (rare_hits, rare_expected)
  # ... and the test has power: wrong conditionals are rejected by far.
  assert np.abs(out["z_other"][0]).max() > 4 * Z_MAX
  if obs_head == "linear":
    assert out["rolled_max_diff"] < 1e-6  # dims independent: the prefix does not matter
  else:
    assert np.abs(out["z_rolled"][0]).max() > 4 * Z_MAX

  # 2. Joint of (o[0], o[1]) against p(o0) p(o1 | o0) (chi-square).
  n0, n1 = enc.OBS_VOCAB_SIZES[:2]
  p0 = out["p_dim0"][0, 0, :n0]  # p(o0): dimension 0 sees no true dimension
  joint_probs = p0[:, None] * out["p_dim0"][:n0, 1, :n1]  # [v, u] = p(o0 = v) p(o1 = u | v)
  counts = np.zeros((n0, n1))
  np.add.at(counts, (obs[:, 0], obs[:, 1]), 1)
  np.testing.assert_allclose(joint_probs.sum(), 1.0, atol=1e-5)
  assert _chi2_pvalue(counts, joint_probs) > P_MIN
  assert min(joint_probs.ravel()) < 0.5 * max(joint_probs.ravel())  # not a uniform target

  # 3. Rewards (chi-square), and the test rejects another encoding's rewards.
  rew_counts = np.bincount(rew, minlength=enc.NUM_REWARDS)
  assert _chi2_pvalue(rew_counts, out["p_rew"]) > P_MIN
  assert _chi2_pvalue(rew_counts, out["p_rew_other"]) < 1e-6

  # 4. log_prob of samples is the sum of the teacher-forced log-probabilities.
  lp = np.log(np.take_along_axis(out["p"][:8], obs[:8, :, None], -1)[..., 0]).sum(-1)
  lp += np.log(out["p_rew"][rew[:8]])
  np.testing.assert_allclose(out["log_prob"], lp, rtol=1e-4, atol=1e-4)
