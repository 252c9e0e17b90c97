"""A batch of histories held for planning: the KV cache (Transformer backbone) or the GRU's
state, with the outcome memory's table where the model keeps one.

`prefill` encodes whole histories into a cache, `append` adds one token per history and returns
its encoding, and `head_context` gives what the heads (`inference.sample_next`, `log_prob`)
need besides that encoding. `cache_context` is the root context that a tree search attends to
(the planner's tree cache: `inference`'s docstring).
"""

from __future__ import annotations

from typing import Optional, Union

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbalchemy.model import conditioning
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model.inference import as_actions
from mbalchemy.model.inference import as_obs_ids
from mbalchemy.model.inference import as_reward_ids
from mbalchemy.model.inference import traced
from mbalchemy.model.world_model import WorldModel


@struct.dataclass
class KVCache:
  """Keys/values of a batch of histories (Transformer backbone).

  A model whose conditioning carries a state (`conditioning.has_state`) also keeps here its
  table after the last token (packed, `memory.pack`), and one that reads the last token
  (`conditioning.reads_last_token`) that token's o and a (the next token's table update and
  the observation head read them); they are None otherwise. `head_context(cache)` gives what
  `sample_next` / `log_prob` need.
  """

  kv: jax.Array  # [B, max_len, num_layers, 2, H, Dh]; entries >= length are unused
  length: jax.Array  # int32[B] tokens appended so far (= next position)
  memory: Optional[jax.Array] = None  # uint32[B, WORDS] table after the last token
  last_obs: Optional[jax.Array] = None  # int32[B, 39] o of the last token
  last_action: Optional[jax.Array] = None  # int32[B] a of the last token


@struct.dataclass
class RNNCache:
  """Recurrent state of a batch of histories (GRU backbone); memory fields as in `KVCache`."""

  state: jax.Array  # [B, rnn_layers, rnn_dim]
  length: jax.Array  # int32[B] tokens appended so far
  memory: Optional[jax.Array] = None
  last_obs: Optional[jax.Array] = None
  last_action: Optional[jax.Array] = None


Cache = Union[KVCache, RNNCache]


def init_cache(model: WorldModel, batch: int, max_len: int) -> Cache:
  """Empty cache for `batch` histories of up to `max_len` tokens."""
  c = model.config
  length = jnp.zeros((batch,), jnp.int32)
  extra = {}
  if conditioning.reads_last_token(c):
    extra = dict(last_obs=jnp.zeros((batch, enc.OBS_DIM), jnp.int32),
                 last_action=jnp.zeros((batch,), jnp.int32))
  if conditioning.has_state(c):
    extra["memory"] = jnp.zeros((batch, memory_lib.WORDS), jnp.uint32)
  if c.backbone == "transformer":
    kv = jnp.zeros((batch, max_len) + c.token_kv_shape, jnp.dtype(c.dtype))
    return KVCache(kv=kv, length=length, **extra)
  return RNNCache(state=jnp.zeros((batch, c.rnn_layers, c.rnn_dim), jnp.float32), length=length,
                  **extra)


def _next_memory(model: WorldModel, cache: Cache, obs_ids, action):
  """(table after the new token [B, MEMORY_SIZE] or None, the cache's new memory fields)."""
  c = model.config
  if not conditioning.has_state(c):
    return None, (dict(last_obs=obs_ids, last_action=action)
                  if conditioning.reads_last_token(c) else {})
  table = memory_lib.update_ids(cache.memory, cache.last_obs, cache.last_action, obs_ids,
                               cache.length)
  return table, dict(memory=memory_lib.pack(table), last_obs=obs_ids, last_action=action)


def head_context(model: WorldModel, cache: Cache) -> dict:
  """What the heads need besides e_t after `append`: {} unless the observation head reads the
  token (`conditioning.head_reads_token`); then obs (o_t ids [B, 39]) and action (a_t [B]),
  and with a conditioning state memory (the packed table after token t). Pass it as keyword
  arguments to `sample_next` / `log_prob` (index the batch entry for the unbatched
  `sample_next`)."""
  if not conditioning.head_reads_token(model.config):
    return {}
  ctx = dict(obs=cache.last_obs, action=cache.last_action)
  if conditioning.has_state(model.config):
    ctx["memory"] = cache.memory
  return ctx


def cache_context(cache: KVCache) -> tuple[jax.Array, jax.Array]:
  """(context_kv [B, L, num_layers, 2, H, Dh], context_mask bool[B, L]) of a KVCache."""
  if not isinstance(cache, KVCache):
    raise NotImplementedError("cache_context needs a KVCache (Transformer backbone)")
  max_len = cache.kv.shape[1]
  return cache.kv, jnp.arange(max_len)[None, :] < cache.length[:, None]


def append(model: WorldModel, params, cache: Cache, obs, reward, action):
  """Appends one token per history and returns its encoding.

  Args:
    model, params: the world model.
    cache: KVCache (Transformer) or RNNCache (GRU) with batch B.
    obs: [B, 39] o_t (values or ids); reward: [B] r_t; action: int[B] a_t.

  Returns:
    e_t float32[B, E]; the cache with the token appended. A full KVCache
    (length == max_len) is an error outside tracing; under jit the write is
    dropped and e_t is NaN.
  """
  obs_ids, reward_ids, action = as_obs_ids(obs), as_reward_ids(reward), as_actions(action)
  chex.assert_rank([obs_ids, reward_ids, action], [2, 1, 1])
  table, memory_fields = _next_memory(model, cache, obs_ids, action)
  if isinstance(cache, RNNCache):
    fn = lambda o, r, a, s, m: model.apply(params, o, r, a, s, m, method=WorldModel.rnn_step)
    e, state = jax.vmap(fn)(obs_ids, reward_ids, action, cache.state, table)
    return e, RNNCache(state=state, length=cache.length + 1, **memory_fields)
  max_len = cache.kv.shape[1]
  if not traced(cache.length) and bool(np.any(np.asarray(cache.length) >= max_len)):
    raise ValueError(f"KVCache is full: lengths {np.asarray(cache.length).tolist()} with "
                     f"max_len={max_len}; create it with a larger max_len")
  context_kv, context_mask = cache_context(cache)
  fn = lambda o, r, a, kv, m, p, mem: model.apply(params, o, r, a, kv, m, p, mem,
                                                  method=WorldModel.step)
  e, token_kv = jax.vmap(fn)(obs_ids, reward_ids, action, context_kv, context_mask, cache.length,
                             table)
  batch_idx = jnp.arange(cache.kv.shape[0])
  kv = cache.kv.at[batch_idx, cache.length].set(token_kv.astype(cache.kv.dtype), mode="drop")
  e = jnp.where((cache.length < max_len)[:, None], e, jnp.nan)
  return e, KVCache(kv=kv, length=cache.length + 1, **memory_fields)


def prefill(model: WorldModel, params, obs, rewards, actions, max_len: int):
  """Encodes whole histories and returns a cache holding them.

  Args:
    obs: [B, T, 39], rewards: [B, T], actions: int[B, T] (tokens 0..T-1).
    max_len: capacity of the returned cache (>= T).

  Returns:
    e float32[B, T, E] and a cache of length T. The Transformer uses one full
    forward; the GRU backbone scans `append`.
  """
  obs_ids, reward_ids, actions = as_obs_ids(obs), as_reward_ids(rewards), as_actions(actions)
  b, t = actions.shape
  if t > max_len:
    raise ValueError(f"prefill of {t} tokens does not fit max_len={max_len}")
  if model.config.backbone == "transformer":
    e, kv = model.apply(params, obs_ids, reward_ids, actions, method=WorldModel.encode)
    kv = jnp.pad(kv, [(0, 0), (0, max_len - t)] + [(0, 0)] * (kv.ndim - 2))
    memory_fields = {}
    if conditioning.reads_last_token(model.config):
      memory_fields = dict(last_obs=obs_ids[:, -1], last_action=actions[:, -1])
    if conditioning.has_state(model.config):
      table = memory_lib.sequence_memory(jax.nn.one_hot(obs_ids, enc.MAX_VOCAB), actions)
      memory_fields["memory"] = memory_lib.pack(table[:, -1])
    return e, KVCache(kv=kv.astype(jnp.dtype(model.config.dtype)),
                      length=jnp.full((b,), t, jnp.int32), **memory_fields)

  def body(cache, xs):
    e, cache = append(model, params, cache, *xs)
    return cache, e

  xs = (jnp.swapaxes(obs_ids, 0, 1), reward_ids.T, actions.T)
  cache, e = jax.lax.scan(body, init_cache(model, b, max_len), xs)
  return jnp.swapaxes(e, 0, 1), cache
