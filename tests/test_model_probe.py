"""The chemistry probe (targets, its cross-entropy, that it changes no prediction, its training
loss) and the other switches of the cpu experiments (positions="none", scale_embeddings)."""

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs.world_model import get_config
from mbalchemy import data, env as aenv, train
from mbalchemy import model as wm
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.model import probe, testing


def _chemistry(missing_edge=None, rotation=0):
  flags = np.ones(12, np.int32)
  if missing_edge is not None:
    flags[missing_edge] = 0
  return chem_lib.Chemistry(
      potion_perm=np.int32([2, 0, 1]), potion_signs=np.int32([1, -1, 1]),
      stone_signs=np.int32([-1, -1, 1]), rotation=np.int32(rotation),
      edges=chem_lib.edges_from_cube_edge_flags(flags))


def test_targets_of_a_hand_made_chemistry():
  perm, binary, rotation = probe.targets(_chemistry(missing_edge=4, rotation=2))
  np.testing.assert_array_equal(perm, [2, 0, 1])
  # potion signs +,-,+ ; stone signs -,-,+ ; the 12 cube edges with edge 4 (1-5) missing.
  np.testing.assert_array_equal(binary[:6], [1, 0, 1, 0, 0, 1])
  np.testing.assert_array_equal(binary[6:], [1, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1])
  assert int(rotation) == 2
  assert probe.NUM_LOGITS == 31


def test_nll_of_uniform_and_of_confident_logits():
  chem = jax.tree.map(lambda x: np.stack([x, x]), _chemistry(missing_edge=0))
  uniform = jnp.zeros((2, 5, probe.NUM_LOGITS))
  np.testing.assert_allclose(probe.nll(uniform, chem),
                             np.full((2, 5), 3 * math.log(3) + 18 * math.log(2) + math.log(4)),
                             rtol=1e-6)
  # Logits that put +-30 on each true class: NLL ~ 0; on the wrong classes: ~ 30 per target.
  perm, binary, rotation = probe.targets(chem)
  right = np.concatenate([30 * np.eye(3)[np.asarray(perm)].reshape(2, 9),
                          30 * (2 * np.asarray(binary) - 1),
                          30 * np.eye(4)[np.asarray(rotation)]], axis=-1)[:, None]
  assert float(probe.nll(jnp.asarray(right), chem).max()) < 1e-6
  wrong = np.concatenate([right[..., :9], -right[..., 9:27], right[..., 27:]], -1)
  np.testing.assert_allclose(probe.nll(jnp.asarray(wrong), chem), 18 * 30.0, rtol=1e-6)
  with pytest.raises(ValueError, match="does not match"):
    probe.nll(jnp.zeros((3, 5, probe.NUM_LOGITS)), chem)


def test_probe_adds_parameters_but_changes_no_prediction():
  with_probe = wm.WorldModel(testing.tiny_config(chemistry_probe=True))
  without = wm.WorldModel(testing.tiny_config())
  params = testing.random_params(with_probe, seed=3)
  assert set(params["params"]) - set(testing.random_params(without)["params"]) == {"probe"}
  stripped = {"params": {k: v for k, v in params["params"].items() if k != "probe"}}
  obs, rewards, actions = testing.random_batch(0, 2, 12)
  nll = jax.jit(wm.sequence_nll, static_argnums=0)
  a = nll(with_probe, params, obs, rewards, actions)
  b = nll(without, stripped, obs, rewards, actions)
  np.testing.assert_array_equal(a.total, b.total)
  chem = jax.tree.map(lambda x: np.stack([x, x]), _chemistry())
  both = jax.jit(wm.sequence_nll_and_probe, static_argnums=0)
  c, probe_nll = both(with_probe, params, obs, rewards, actions, chem)
  np.testing.assert_allclose(c.total, a.total, rtol=1e-6)
  assert probe_nll.shape == (2, 12) and np.isfinite(probe_nll).all()
  # The probe's gradient reaches the backbone, never the prediction heads.
  grads = jax.jit(jax.grad(lambda p: both(with_probe, p, obs, rewards, actions, chem)[1].sum()))(
      params)["params"]
  norm = lambda tree: sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(tree))
  assert norm(grads["token_embed"]) > 0 and norm(grads["probe"]) > 0
  assert norm(grads["obs_head"]) == 0 and norm(grads["reward_head"]) == 0
  with pytest.raises(ValueError, match="chemistry_probe=True"):
    without.apply(stripped, jnp.zeros((1, 2, 39), jnp.int32), jnp.zeros((1, 2), jnp.int32),
                  jnp.zeros((1, 2), jnp.int32), jnp.zeros((1, 2, 39), jnp.int32),
                  method=wm.WorldModel.with_probe)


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


def test_loss_adds_the_weighted_probe_and_config_checks():
  config = get_config("smoke")
  config.model.chemistry_probe, config.train.probe_weight = True, 0.25
  net, _, spec = train.build(config)
  params = testing.random_params(net)
  batch = jax.jit(data.validation_batch, static_argnums=(0, 1, 2))(spec, 0, 2)
  loss, parts = jax.jit(lambda p, b: train.loss_parts(net, p, b, probe_weight=0.25))(params, batch)
  np.testing.assert_allclose(loss, parts["total"] + 0.25 * parts["probe"], rtol=1e-6)
  assert parts["probe"] > 0
  for model_probe, weight, source, match in [(True, 0.0, "generate", "positive weight"),
                                             (False, 0.1, "generate", "positive weight"),
                                             (True, -1.0, "generate", "expected >= 0"),
                                             (True, 0.1, "files", "data.source='generate'")]:
    bad = ml_collections.ConfigDict(config.to_dict())
    bad.model.chemistry_probe, bad.train.probe_weight, bad.data.source = model_probe, weight, source
    with pytest.raises(ValueError, match=match):
      train.build(bad)


def test_position_and_embedding_switches():
  """scale_embeddings multiplies the token embeddings by sqrt(d_model); with positions="none" a
  run of identical tokens gets identical encodings (only positions could tell them apart)."""
  obs_ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(0), (1, 4)))
  rew, act = jnp.zeros((1, 4), jnp.int32), jnp.arange(4, dtype=jnp.int32)[None]
  plain = wm.WorldModel(testing.tiny_config())
  scaled = wm.WorldModel(testing.tiny_config(scale_embeddings=True))
  params = testing.random_params(plain)
  embed = lambda net: net.apply(params, obs_ids, rew, act, method=wm.WorldModel.embed)
  np.testing.assert_allclose(embed(scaled), 4.0 * embed(plain), rtol=1e-6)  # d_model 16.
  same = (jnp.repeat(obs_ids[:, :1], 4, axis=1), rew, jnp.zeros_like(act))
  encode = lambda net: net.apply(params, *same, method=wm.WorldModel.encode)[0][0]
  e_none, e_sin = encode(wm.WorldModel(testing.tiny_config(positions="none"))), encode(plain)
  np.testing.assert_allclose(e_none, jnp.broadcast_to(e_none[0], e_none.shape), rtol=1e-5, atol=1e-6)
  assert np.abs(e_sin - e_sin[0]).max() > 1e-2
  with pytest.raises(ValueError, match="positions"):
    testing.tiny_config(positions="learned")


def test_token_shift_adds_a_dense_map_of_the_previous_token():
  """token_shift: with its weights zeroed the model is the plain one (bit for bit); the backbone
  input at t is x_t + W x_{t-1} (checked with positions off and a one-layer identity probe: the
  backbone's first token is unchanged); the single-token paths and the planner refuse it."""
  cfg = dict(layer_norm="pre", positions="none")
  plain, shifted = wm.WorldModel(testing.tiny_config(**cfg)), wm.WorldModel(
      testing.tiny_config(token_shift=True, **cfg))
  params = testing.random_params(shifted)
  assert "shift_embed" in params["params"]
  obs_ids = jnp.asarray(testing.random_obs_ids(np.random.default_rng(1), (2, 6)))
  rew, act = jnp.zeros((2, 6), jnp.int32), jnp.int32([[3, 1, 4, 1, 5, 9], [2, 6, 5, 3, 5, 8]])
  encode = lambda net, p: net.apply(p, obs_ids, rew, act, method=wm.WorldModel.encode)[0]
  zeroed = jax.tree.map(lambda a: a, params)
  zeroed["params"]["shift_embed"]["kernel"] = jnp.zeros_like(params["params"]["shift_embed"]["kernel"])
  base = {"params": {k: v for k, v in params["params"].items() if k != "shift_embed"}}
  np.testing.assert_array_equal(encode(shifted, zeroed), encode(plain, base))
  e_shift, e_plain = encode(shifted, params), encode(plain, base)
  np.testing.assert_array_equal(e_shift[:, 0], e_plain[:, 0])  # x_{-1} = 0: token 0 unchanged.
  assert np.abs(e_shift[:, 1:] - e_plain[:, 1:]).min() > 0  # Every later token moves.
  # The backbone's input is x_t + W x_{t-1}: feeding x + W shift(x) to the plain backbone agrees.
  x = plain.apply(base, obs_ids, rew, act, method=wm.WorldModel.embed)
  kernel = params["params"]["shift_embed"]["kernel"]
  x_in = x + jnp.pad(x[:, :-1], [(0, 0), (1, 0), (0, 0)]) @ kernel
  manual = plain.apply(base, x_in, method=wm.WorldModel.backbone)[0]
  np.testing.assert_allclose(shifted.apply(params, x, method=wm.WorldModel.backbone)[0], manual,
                             rtol=1e-5, atol=1e-6)
  with pytest.raises(NotImplementedError, match="token_shift"):
    wm.append(shifted, params, wm.init_cache(shifted, 2, 8), obs_ids[:, 0], rew[:, 0], act[:, 0])
  from mbalchemy.search import learned
  with pytest.raises(ValueError, match="token_shift"):
    learned.learned_model(shifted)
  with pytest.raises(ValueError, match="token_shift"):
    testing.tiny_config(token_shift=True, backbone="gru")
