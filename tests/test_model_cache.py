"""Incremental decoding: KV cache and the single-token step equal the full forward."""

import functools

import numpy as np
import pytest
import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.model import testing

B, T = 3, 7
TOL = 1e-5


def _setup(**kw):
  net = wm.WorldModel(testing.tiny_config(**kw))
  params = testing.random_params(net)
  obs, rew, act = testing.random_batch(0, B, T)
  return net, params, obs[:, :-1], rew[:, :-1], act


def _prefill(net, params, obs, rew, act, max_len):
  return testing.fast_jit(functools.partial(wm.prefill, net, max_len=max_len))(params, obs, rew, act)


@pytest.mark.parametrize("kw", [dict(), dict(layer_norm="pre"), dict(backbone="gru"),
                                dict(action_features=True),
                                dict(backbone="gru", action_features=True),
                                dict(copy_edit_head=True),
                                dict(layer_norm="pre", outcome_memory=True, copy_edit_head=True,
                                     action_features=True),
                                dict(outcome_memory=True),
                                dict(backbone="gru", outcome_memory=True, copy_edit_head=True)])
@pytest.mark.slow
def test_cached_decoding_equals_full_forward(kw):
  """Appending T tokens one at a time (scanned) from an empty cache, and `prefill`, give the
  encodings and K/V of one full causal forward; the heads on the cached encodings (with the
  cache's `head_context`) give the training loss."""
  net, params, obs, rew, act = _setup(**kw)

  @testing.fast_jit
  def run(obs, rew, act):
    def body(cache, xs):
      e, cache = wm.append(net, params, cache, *xs)
      return cache, (e, wm.head_context(net, cache))
    xs = (jnp.swapaxes(obs, 0, 1), rew.T, act.T)
    cache, (e_inc, ctx) = jax.lax.scan(body, wm.init_cache(net, B, T + 2), xs)
    e_inc, ctx = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (e_inc, ctx))
    e_pre, cache_pre = wm.prefill(net, params, obs, rew, act, max_len=T + 2)
    lp = wm.log_prob(net, params, e_inc[:, :-1], obs[:, 1:], rew[:, 1:],
                     **jax.tree.map(lambda x: x[:, :-1], ctx))
    nll = wm.sequence_nll(net, params, obs, rew, act[:, :-1]).total
    return wm.encode(net, params, obs, rew, act), e_inc, e_pre, cache, cache_pre, (lp, nll)

  (e_full, kv_full), e_inc, e_pre, cache, cache_pre, (lp, nll) = run(obs, rew, act)
  np.testing.assert_allclose(e_inc, e_full, rtol=0, atol=TOL)
  np.testing.assert_allclose(e_pre, e_full, rtol=0, atol=TOL)
  np.testing.assert_allclose(-lp, nll, rtol=1e-5, atol=1e-4)
  np.testing.assert_array_equal(cache.length, [T] * B)
  if net.config.outcome_memory:  # prefill's table, last token = the appended one's
    for name in ("memory", "last_obs", "last_action"):
      np.testing.assert_array_equal(getattr(cache_pre, name), getattr(cache, name))
  if net.config.backbone == "transformer":
    np.testing.assert_allclose(cache.kv[:, :T], kv_full, rtol=0, atol=TOL)
    assert (np.asarray(cache.kv[:, T:]) == 0).all()


@pytest.mark.slow
def test_step_with_gathered_tree_context_equals_full_forward():
  """The planner's layout: root cache + ancestors' token_kvs gathered from a node array.

  The root history (4 tokens) is prefilled; each later token is stepped (vmapped
  over the batch) with a context made of the root cache (NaN in its unused
  slots) and its ancestors' token_kvs gathered, in reverse order, from a node
  array whose other entries are garbage. Every encoding equals the full
  forward of the same sequence.
  """
  net, params, obs, rew, act = _setup()
  n_root, max_root = 4, 6
  depth = T - n_root  # 3 tree tokens below the root
  num_nodes = 8
  rng = np.random.default_rng(0)
  slots = rng.permutation(num_nodes)[:depth]  # node array index of tree token d
  garbage = 1e3 * rng.standard_normal((B, num_nodes) + net.config.token_kv_shape)

  @testing.fast_jit
  def run(obs, rew, act, nodes):
    e_full, _ = wm.encode(net, params, obs, rew, act)
    _, cache = wm.prefill(net, params, obs[:, :n_root], rew[:, :n_root], act[:, :n_root],
                          max_root)
    root_kv, root_mask = wm.cache_context(cache)  # [B, 6, ...], [B, 6]
    root_kv = jnp.where(root_mask[:, :, None, None, None, None], root_kv, jnp.nan)
    step = jax.vmap(functools.partial(wm.step, net, params))
    es = []
    for d in range(depth):
      t = n_root + d
      ancestors = np.full(depth, slots[0])  # padded gather indices (masked below)
      ancestors[:d] = slots[:d][::-1]
      ctx_kv = jnp.concatenate([root_kv, nodes[:, ancestors]], axis=1)  # [B, 6 + 3, ...]
      ctx_mask = jnp.concatenate(
          [root_mask, jnp.broadcast_to(jnp.arange(depth) < d, (B, depth))], axis=1)
      e, token_kv = step(obs[:, t], rew[:, t], act[:, t], ctx_kv, ctx_mask,
                         jnp.full((B,), t, jnp.int32))
      es.append(e)
      nodes = nodes.at[:, slots[d]].set(token_kv)
    return e_full[:, n_root:], jnp.stack(es, axis=1), token_kv

  e_full, e_tree, token_kv = run(obs, rew, act, jnp.asarray(garbage, jnp.float32))
  np.testing.assert_allclose(e_tree, e_full, rtol=0, atol=TOL)
  assert token_kv.shape == (B,) + net.config.token_kv_shape


def test_token_kv_layout_and_size():
  paper = wm.ModelConfig()
  assert paper.token_kv_shape == (3, 2, 4, 64)
  assert paper.token_kv_bytes() == 3 * 2 * 256 * 4 == 6144
  assert paper.replace(dtype="bfloat16").token_kv_bytes() == 3072
  net = wm.WorldModel(testing.tiny_config())
  cache = wm.init_cache(net, 5, 11)
  assert cache.kv.shape == (5, 11) + net.config.token_kv_shape
  assert cache.length.shape == (5,) and cache.length.dtype == jnp.int32


def test_full_cache_and_wrong_backbone_are_errors():
  net, params, obs, rew, act = _setup()
  _, cache = _prefill(net, params, obs[:, :2], rew[:, :2], act[:, :2], 2)
  with pytest.raises(ValueError, match="KVCache is full"):
    wm.append(net, params, cache, obs[:, 2], rew[:, 2], act[:, 2])
  e, cache2 = testing.fast_jit(functools.partial(wm.append, net))(params, cache, obs[:, 2], rew[:, 2],
                                                         act[:, 2])
  assert np.isnan(np.asarray(e)).all()  # never a silent truncation under jit
  np.testing.assert_array_equal(cache2.kv, cache.kv)  # the write was dropped
  gru = wm.WorldModel(testing.tiny_config(backbone="gru"))
  gru_params = testing.random_params(gru)
  with pytest.raises(NotImplementedError, match="Transformer backbone"):
    wm.step(gru, gru_params, obs[0, 0], rew[0, 0], act[0, 0],
            jnp.zeros((2,) + net.config.token_kv_shape), jnp.zeros((2,), bool), 0)
  with pytest.raises(ValueError, match="does not fit"):
    wm.prefill(net, params, obs, rew, act, max_len=T - 1)
