"""Training-side properties: overfitting, jit == no jit, batched == single, dropout, config."""


import ml_collections
import numpy as np
import optax
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.model import encoding as enc
from mbalchemy.model import testing

# Entropy of uniform predictions over every vocabulary (39 dims + reward), in nats.
UNIFORM_NLL = float(np.log(enc.OBS_VOCAB_SIZES).sum() + np.log(enc.NUM_REWARDS))  # 52.66


@pytest.mark.slow
def test_overfits_a_tiny_batch_from_the_real_init():
  """From init_params the loss starts near uniform and drops > 20x in 200 Adam steps."""
  net = wm.WorldModel(testing.tiny_config(dropout_rate=0.0, num_layers=1))
  obs, rew, act = testing.random_batch(0, 4, 8)
  steps = 200

  @testing.fast_jit
  def train(key):
    params = wm.init_params(net, key)
    opt = optax.adam(1e-2)
    loss_fn = lambda p: wm.sequence_nll(net, p, obs, rew, act).total.mean()

    def body(carry, _):
      p, s = carry
      loss, grads = jax.value_and_grad(loss_fn)(p)
      updates, s = opt.update(grads, s, p)
      return (optax.apply_updates(p, updates), s), loss

    (params, _), losses = jax.lax.scan(body, (params, opt.init(params)), None, length=steps)
    return losses, loss_fn(params)

  losses, final = train(jax.random.key(0))
  losses = np.asarray(losses)
  assert np.isfinite(losses).all()
  assert 0.8 * UNIFORM_NLL < losses[0] < 1.3 * UNIFORM_NLL, losses[0]
  assert float(final) < losses[0] / 20, (losses[0], float(final))


@pytest.fixture(scope="module")
def dropout_model_outputs():
  """One compilation for the mode tests, run with two dropout keys."""
  net = wm.WorldModel(testing.tiny_config(dropout_rate=0.3, num_layers=1))
  params = testing.random_params(net)
  obs, rew, act = testing.random_batch(0, 3, 4)

  @testing.fast_jit
  def run(params, key):
    return dict(logits=wm.apply(net, params, obs[:, :-1], rew[:, :-1], act, obs[:, 1:]),
                train=wm.sequence_nll(net, params, obs, rew, act, dropout_key=key).total)

  k1, k2 = jax.random.split(jax.random.key(0))
  outs = [jax.tree_util.tree_map(np.asarray, run(params, k)) for k in (k1, k1, k2)]
  return net, params, (obs, rew, act), outs


@pytest.mark.slow
def test_jit_equals_no_jit_and_batched_equals_single(dropout_model_outputs):
  """Eager apply on the first sequence alone == row 0 of the jitted batched apply."""
  net, params, (obs, rew, act), outs = dropout_model_outputs
  single = wm.apply(net, params, obs[:1, :-1], rew[:1, :-1], act[:1], obs[:1, 1:])
  for j, s in zip(outs[0]["logits"], single):
    s = np.asarray(s)
    finite = np.isfinite(s)
    np.testing.assert_array_equal(np.isfinite(j[:1]), finite)
    np.testing.assert_allclose(j[:1][finite], s[finite], rtol=0, atol=1e-5)


def test_dropout_only_in_training_mode(dropout_model_outputs):
  _, _, (obs, rew, _), (out1, out1_again, out2) = dropout_model_outputs
  for a, b in zip(out1["logits"], out2["logits"]):
    np.testing.assert_array_equal(a, b)  # evaluation mode ignores the key
  tr1, tr1_again, tr2 = out1["train"], out1_again["train"], out2["train"]
  np.testing.assert_array_equal(tr1, tr1_again)  # training mode is a function of the key
  ids, rids = wm.encode_obs_checked(obs), wm.encode_reward_checked(rew)
  ev = np.asarray(wm.nll_from_logits(*out1["logits"], ids[:, 1:], rids[:, 1:]).total)
  assert np.isfinite(tr1).all() and np.isfinite(ev).all()
  assert (np.abs(tr1 - ev) > 1e-4).mean() > 0.9  # dropout changes (almost) every step
  assert (np.abs(tr1 - tr2) > 1e-4).mean() > 0.9  # and depends on the key


def test_model_config_validation_and_conversion():
  paper = wm.ModelConfig()
  assert (paper.num_layers, paper.d_model, paper.num_heads, paper.mlp_dim) == (3, 256, 4, 256)
  assert (paper.dropout_rate, paper.head_mlp_dim, paper.gru_hidden) == (0.1, 512, 32)
  assert (paper.backbone, paper.obs_head, paper.rnn_layers, paper.rnn_dim) == (
      "transformer", "gru+linear", 3, 512)
  assert wm.ModelConfig.from_dict(paper.to_dict()) == paper
  cd = ml_collections.ConfigDict(paper.to_dict())
  cd.obs_head = "linear"
  assert wm.ModelConfig.from_dict(cd) == paper.replace(obs_head="linear")
  assert hash(paper) == hash(wm.ModelConfig())  # usable as a static jit argument
  with pytest.raises(ValueError, match="unknown ModelConfig keys \\['lr'\\]"):
    wm.ModelConfig.from_dict(dict(lr=1e-4))
  with pytest.raises(ValueError, match="backbone='lstm'.*expected one of"):
    wm.ModelConfig(backbone="lstm")
  with pytest.raises(ValueError, match="obs_head='mlp'"):
    wm.ModelConfig(obs_head="mlp")
  with pytest.raises(ValueError, match="not divisible"):
    wm.ModelConfig(d_model=10, num_heads=4)
  with pytest.raises(ValueError, match="dropout_rate"):
    wm.ModelConfig(dropout_rate=1.0)
  assert wm.ModelConfig(backbone="gru").embed_dim == 512


def test_parameter_count_at_paper_size():
  """Shapes of the paper model (no compilation: eval_shape)."""
  net = wm.WorldModel(wm.ModelConfig())
  shapes = jax.eval_shape(lambda k: wm.init_params(net, k), jax.random.key(0))["params"]
  assert shapes["token_embed"]["kernel"].shape == (39 * 7 + 5 + 40, 256)
  assert shapes["obs_head"]["linear"]["kernel"].shape == (512, 39, 7)
  assert shapes["obs_head"]["gru_w_h"].shape == (32, 96)
  assert shapes["reward_head"]["logits"]["kernel"].shape == (512, 5)
  assert len([k for k in shapes if k.startswith("layers_")]) == 3
  n = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
  d, f, h, g, v = 256, 256, 512, 32, 39 * 7
  token = (v + 5 + 40) * d + d
  layer = 3 * (d * d + d) + (d * d + d) + (d * f + f) + (f * d + d) + 4 * d
  obs_head = (d * h + h) + (h * v + v) + (h * g + g) + 166 * 3 * g + g * 3 * g + 3 * g + (
      39 * g * 7 + v)
  reward_head = (d * h + h) + (h * 5 + 5)
  assert n == token + 3 * layer + obs_head + reward_head == 1_719_303


def test_bfloat16_compute_stays_close_to_float32():
  """dtype="bfloat16" (same parameters): float32 logits/NLL, K/V in bfloat16, small drift."""
  obs, rew, act = testing.random_batch(0, 2, 6)
  nets = {dt: wm.WorldModel(testing.tiny_config(dtype=dt)) for dt in ("float32", "bfloat16")}
  params = testing.random_params(nets["float32"])

  @testing.fast_jit
  def run(params):
    out = {}
    for dt, net in nets.items():
      nll = wm.sequence_nll(net, params, obs, rew, act).total
      _, kv = wm.encode(net, params, obs[:, :-1], rew[:, :-1], act)
      out[dt] = (nll, kv)
    return out

  out = run(params)
  nll32, kv32 = out["float32"]
  nll16, kv16 = out["bfloat16"]
  assert nll16.dtype == jnp.float32 and kv16.dtype == jnp.bfloat16 and kv32.dtype == jnp.float32
  assert np.isfinite(np.asarray(nll16)).all()
  np.testing.assert_allclose(nll16, nll32, rtol=0.02, atol=0.5)
