"""Causality through time (gradients and perturbations) and teacher forcing over dims."""


import numpy as np
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.model import encoding as enc
from mbalchemy.model import testing

T = 6


def _block_norms(jac):
  """jac [T, E_out, T, E_in] -> [T_out, T_in] Frobenius norms."""
  return np.sqrt((np.asarray(jac) ** 2).sum(axis=(1, 3)))


def _assert_causal(jac):
  norms = _block_norms(jac)
  future = np.triu(np.ones((T, T), bool), k=1)  # [t, s] with s > t
  assert (norms[future] == 0).all(), norms
  assert (norms[~future] > 1e-6).all(), norms


@pytest.mark.parametrize("kw,train", [
    (dict(), True),  # dropout on (fixed key): still causal
    (dict(layer_norm="pre"), False),
    (dict(backbone="gru"), False),
])
@pytest.mark.slow
def test_gradient_causality_of_the_backbone(kw, train):
  """d e_t / d x_s is 0 exactly for s > t and nonzero for s <= t (x: input tokens)."""
  net = wm.WorldModel(testing.tiny_config(**kw))
  params = testing.random_params(net)
  x = jax.random.normal(jax.random.key(0), (T, net.config.embed_dim))
  rngs = {"dropout": jax.random.key(1)} if train else None
  backbone = lambda x_TxE: net.apply(params, x_TxE[None], not train, rngs=rngs,
                                     method=wm.WorldModel.backbone)[0][0]
  _assert_causal(testing.fast_jit(jax.jacrev(backbone))(x))


def test_gradient_causality_of_the_predictions():
  """d logits_t / d x_s (obs and reward logits of step t) is 0 for s > t, nonzero for s <= t."""
  net = wm.WorldModel(testing.tiny_config())
  params = testing.random_params(net)
  x = jax.random.normal(jax.random.key(0), (T, net.config.embed_dim))
  next_ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(0), (T,)))

  def logits(x_TxE):
    e = net.apply(params, x_TxE[None], True, method=wm.WorldModel.backbone)[0][0]  # [T, E]
    obs_logits = net.apply(params, e, next_ids, method=wm.WorldModel.obs_logits)
    finite = jnp.where(jnp.asarray(enc.OBS_VOCAB_MASK), obs_logits, 0.0).reshape(T, -1)
    reward = net.apply(params, e, method=wm.WorldModel.reward_logits)
    return jnp.concatenate([finite, reward], axis=-1)

  _assert_causal(testing.fast_jit(jax.jacrev(logits))(x))


@pytest.mark.parametrize("kw", [dict(), dict(outcome_memory=True, copy_edit_head=True,
                                              action_features=True)])
@pytest.mark.slow
def test_perturbing_future_tokens_leaves_past_outputs_unchanged(kw):
  """Changing (o_s, r_s, a_s) for s >= 3 keeps the logits of steps < 3 and changes the rest
  (with the outcome memory too: its table after token t reads tokens <= t only)."""
  net = wm.WorldModel(testing.tiny_config(**kw))
  params = testing.random_params(net)
  obs, rew, act = testing.random_batch(0, 1, T)
  obs2, rew2, act2 = testing.random_batch(1, 1, T)
  obs2[:, :3], rew2[:, :3], act2[:, :3] = obs[:, :3], rew[:, :3], act[:, :3]
  f = testing.fast_jit(lambda o, r, a: wm.sequence_nll(net, params, o, r, a).total)
  nll, nll2 = np.asarray(f(obs, rew, act)), np.asarray(f(obs2, rew2, act2))
  # Step 2 predicts o_3 (its target differs), so only steps 0 and 1 see identical data.
  np.testing.assert_allclose(nll[:, :2], nll2[:, :2], rtol=0, atol=1e-5)
  assert (np.abs(nll[:, 3:] - nll2[:, 3:]) > 1e-3).all()


@pytest.mark.slow
@pytest.mark.parametrize("obs_head", ["gru+linear", "gru", "linear", "memory"])
def test_teacher_forcing_dimension_i_sees_only_true_dimensions_below_i(obs_head):
  """For every i: replacing the true o_{t+1}[i:] keeps the logits of dims <= i unchanged
  ("memory": the copy-and-edit head with the outcome memory, whose indicator lookup reads the
  stone's features drawn before its indicator)."""
  kw = (dict(obs_head="gru+linear", copy_edit_head=True, outcome_memory=True)
        if obs_head == "memory" else dict(obs_head=obs_head))
  net = wm.WorldModel(testing.tiny_config(**kw))
  params = testing.random_params(net, scale=2.0)
  e = jax.random.normal(jax.random.key(0), (net.config.embed_dim,))
  rng = np.random.default_rng(0)
  head = {}
  if obs_head == "memory":
    head = dict(obs_ids=jnp.asarray(testing.random_obs_ids(rng, ())), actions=jnp.int32(20),
                state=jnp.asarray((rng.random(wm.memory.MEMORY_SIZE) < 0.5), jnp.float32))
  true = testing.random_obs_ids(rng, ())  # [39]
  shift = 1 + np.floor(rng.random(enc.OBS_DIM) * (enc.OBS_VOCAB_SIZES - 1)).astype(np.int32)
  other = (true + shift) % enc.OBS_VOCAB_SIZES  # differs from true in every dimension
  assert (other != true).all()
  dims = np.arange(enc.OBS_DIM)
  perturbed = np.where(dims[None, :] >= dims[:, None], other[None], true[None])  # [39 (i), 39]
  def logits_fn(n):
    lead = n.shape[:-1]
    ctx = {k: jnp.broadcast_to(v, lead + v.shape) for k, v in head.items()}
    return net.apply(params, jnp.broadcast_to(e, lead + e.shape), n, **ctx,
                     method=wm.WorldModel.obs_logits)
  logits_fn = testing.fast_jit(logits_fn)
  base = np.asarray(logits_fn(true[None]))[0]  # [39, V]
  pert = np.asarray(logits_fn(jnp.asarray(perturbed)))  # [39 (i), 39, V]
  mask = enc.OBS_VOCAB_MASK
  for i in range(enc.OBS_DIM):
    np.testing.assert_allclose(pert[i][: i + 1][mask[: i + 1]], base[: i + 1][mask[: i + 1]],
                               rtol=0, atol=1e-5, err_msg=f"dimension <= {i}")
  later_change = [np.abs(pert[i][i + 1:][mask[i + 1:]] - base[i + 1:][mask[i + 1:]]).max()
                  for i in range(enc.OBS_DIM - 1)]
  if obs_head == "linear":
    assert max(later_change) == 0.0  # no dependence between dimensions at all
  else:
    assert min(later_change) > 1e-3  # dims > i do depend on the true dim i
  assert np.isneginf(base[~mask]).all() and np.isfinite(base[mask]).all()
