"""The learned world model as a `SearchModel`, with a tree-structured KV cache.

Payloads (see `protocol`):

* decision payload: `Token(obs, reward)`, the ids of the node's last
  observation o and reward r (the first two parts of the next token), int8;
* chance payload: the keys/values of the chance node's own token (o, r, a),
  `[num_layers, 2, num_heads, head_dim]` (6 KB at paper size, float32);
* root context: `RootContext`, the keys/values of the real history's tokens
  0..t-1, padded to a static length (200) with a length field. The agent grows
  it by one token per real step (`append_token`); the search only reads it.

An expansion at decision node d (depth L, ancestors' token KVs gathered by the
search) with action a* runs ONE Transformer step on the token (o_d, r_d, a*) at
position `length + L`, attending over the valid root tokens, the L ancestors
and itself (`tree_step`, i.e. `WorldModel.step_split`), draws K samples (o', r') with
`mbalchemy.model.sample_next`, and returns the token's KV as the new chance
payload. Every token of the tree is encoded exactly once; an expansion costs
O(root length + D), whatever the size of the tree.

Layout. The root context is stored as one head-major array per layer and per
K/V, `[H, L, Dh]`, with zeros beyond its length, so that each expansion reads
it in place. XLA CPU would otherwise copy it inside the expansion loop: a
transpose of the token-major `KVCache` layout `[L, num_layers, 2, H, Dh]` for
the attention dots, a slice per layer of a stacked array, and a concatenation
of root and ancestors into one context (`mbalchemy.model.step`); together these
copies made an expansion ~5x slower. `root_context` converts a `KVCache`.

Timing convention (`mbalchemy.model.inference`): token t = (o_t, r_t, a_t),
with r_0 = 0, predicts (o_{t+1}, r_{t+1}).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mbalchemy.env import constants
from mbalchemy.env import optimum
from mbalchemy.model import belief as belief_lib
from mbalchemy.model import cache as cache_lib
from mbalchemy.model import conditioning
from mbalchemy.model import encoding as enc
from mbalchemy.model import inference
from mbalchemy.model import memory as memory_lib
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search import protocol
from mbalchemy.search.models import alchemy
from mbalchemy.search.models import particles as particles_lib
from mbalchemy.search.models.learned_belief import check_particle_head

# Default path length D for searches with the learned model: the search helper
# observed depths 6-13 at 1,250 expansions; each expansion gathers D token KVs.
DEFAULT_MAX_DEPTH = 16
# Bits per id in merge codes: every observation vocabulary and the reward
# vocabulary have at most 8 entries.
_BITS = 3
_IDS_PER_WORD = 10  # 30 bits of an int32 word.


class Token(NamedTuple):
  """Decision payload: ids of a history's last observation and reward.

  Attributes:
    obs: int8 `[..., 39]` per-dimension observation ids (`encoding`).
    reward: int8 `[...]` reward id.
    memory: for a model whose conditioning has a state (`conditioning.has_state`), the packed
      outcome memory after the history's last observation (`mbalchemy.model.memory`, uint32 `[..., WORDS]`); None otherwise.
    mask: with belief particles (`learned_belief.with_belief_particles`), the particles that
      explain the path from the root (`mbalchemy.search.models.particles`, uint32
      `[..., N / 32]`); else None.
  """
  obs: chex.Array  # [..., 39] int8
  reward: chex.Array  # [...] int8
  memory: chex.Array | None = None  # [..., WORDS] uint32
  mask: chex.Array | None = None  # [..., N / 32] uint32


class RootContext(NamedTuple):
  """Keys/values of a real history, head-major (a leading B axis when batched).

  Attributes:
    keys: per layer, `[..., H, L, Dh]` keys of tokens 0..length-1; zeros
      beyond `length` (masked anyway; zeros keep the attention finite).
    values: per layer, `[..., H, L, Dh]` values, likewise.
    length: int32 `[...]`, number of tokens (= the step t of the root).
    particles: a search's chemistry particles drawn from the belief head at the root
      (`learned_belief.with_belief_particles`), or None (the agent's history never holds them).
  """
  keys: tuple[chex.Array, ...]  # num_layers x [..., H, L, Dh]
  values: tuple[chex.Array, ...]  # num_layers x [..., H, L, Dh]
  length: chex.Array  # [...] int32
  particles: particles_lib.BeliefParticles | None = None


def merge_codes(obs_ids: chex.Array, reward_ids: chex.Array) -> chex.Array:
  """Packs (observation ids, reward id) into 4 int32 words, injectively.

  Args:
    obs_ids: int `[..., 39]`, each id in [0, 8).
    reward_ids: int `[...]`, in [0, 8).

  Returns:
    int32 `[..., 4]`; equal iff all 40 ids are equal (ids outside [0, 8) are
    masked to 3 bits and may collide: only valid ids are injective).
  """
  ids = jnp.concatenate([obs_ids, reward_ids[..., None]], axis=-1).astype(jnp.int32)
  num_ids = ids.shape[-1]
  words = -(-num_ids // _IDS_PER_WORD)
  ids = jnp.pad(ids, [(0, 0)] * (ids.ndim - 1) + [(0, words * _IDS_PER_WORD - num_ids)])
  ids = jnp.reshape(ids & ((1 << _BITS) - 1), ids.shape[:-1] + (words, _IDS_PER_WORD))
  shifts = _BITS * jnp.arange(_IDS_PER_WORD, dtype=jnp.int32)
  return jnp.sum(ids << shifts, axis=-1).astype(jnp.int32)


# ---------------------------------------------------------------------------- one token


def tree_step(net: WorldModel, params, obs, reward, action, root: RootContext, ancestor_kv,
              ancestor_mask, depth, memory=None):
  """One token against the root history and its tree ancestors (unbatched).

  Equal to `mbalchemy.model.step` on the concatenated context (attention does
  not depend on the order of context entries) at position `root.length + depth`.

  Args:
    net, params: the Transformer world model.
    obs: int `[39]` ids of o (the search holds ids, not values).
    reward: int `[]` id of r.
    action: int `[]` a.
    root: unbatched `RootContext` (per layer `[H, L, Dh]`, length `[]`).
    ancestor_kv: `[N, num_layers, 2, H, Dh]` KVs of the node's ancestors (N >= 1).
    ancestor_mask: bool `[N]`, the real ancestors.
    depth: int `[]`, the number of real ancestors.
    memory: with a conditioning state, the table after this token (packed or not).

  Returns:
    e float32 `[E]`, token_kv `[num_layers, 2, H, Dh]`; NaN if an id is invalid.
  """
  chex.assert_rank([obs, reward, action, ancestor_kv, ancestor_mask, *root.keys, *root.values],
                   [1, 0, 0, 5, 1] + [3] * (2 * len(root.keys)))
  obs, reward, action = (jnp.asarray(x, jnp.int32) for x in (obs, reward, action))
  root_mask = jnp.arange(root.keys[0].shape[-2]) < root.length
  return net.apply(params, obs, reward, action, tuple(root.keys), tuple(root.values), root_mask,
                   ancestor_kv, ancestor_mask, root.length + depth, inference.as_memory(memory),
                   method=WorldModel.step_split)


# ---------------------------------------------------------------------------- root context


def init_root_context(net: WorldModel, max_len: int = constants.EPISODE_LENGTH) -> RootContext:
  """An empty (unbatched) root context for up to `max_len` tokens."""
  c = net.config
  zeros = lambda: tuple(jnp.zeros((c.num_heads, max_len, c.head_dim), jnp.dtype(c.dtype))
                        for _ in range(c.num_layers))
  return RootContext(keys=zeros(), values=zeros(), length=jnp.int32(0))


def append_token(net: WorldModel, params, root: RootContext, obs, reward, action,
                 memory=None) -> RootContext:
  """Appends token (o, r, a) at position `root.length` (unbatched; vmap it).

  Args:
    net, params: the world model.
    root: unbatched `RootContext`.
    obs: int `[39]` ids; reward: int `[]` id; action: int `[]`.
    memory: with a conditioning state, the table after this token (packed or not).

  Returns:
    The context with one more token. A full context (length == L) is left
    unchanged except for its length, whose overflow then masks nothing new:
    the caller must size it for the episode.
  """
  c = net.config
  no_ancestor = jnp.zeros((1,) + c.token_kv_shape, root.keys[0].dtype)
  _, token_kv = tree_step(net, params, obs, reward, action, root, no_ancestor,
                          jnp.zeros((1,), bool), jnp.int32(0), memory)  # [layers, 2, H, Dh]
  put = lambda x, new: x.at[:, root.length].set(new.astype(x.dtype), mode="drop")
  return RootContext(keys=tuple(put(x, token_kv[i, 0]) for i, x in enumerate(root.keys)),
                     values=tuple(put(x, token_kv[i, 1]) for i, x in enumerate(root.values)),
                     length=root.length + 1)


def root_context(cache: cache_lib.KVCache) -> RootContext:
  """Converts a batched `KVCache` (kv `[B, L, layers, 2, H, Dh]`) to a `RootContext`."""
  if not isinstance(cache, cache_lib.KVCache):
    raise TypeError(f"root_context: cache is a {type(cache).__name__}; expected a KVCache "
                    "(Transformer backbone).")
  valid = jnp.arange(cache.kv.shape[1])[None, :] < cache.length[:, None]  # [B, L]
  kv = jnp.where(valid[:, :, None, None, None, None], cache.kv, 0)
  kv = jnp.transpose(kv, (2, 3, 0, 4, 1, 5))  # [layers, 2, B, H, L, Dh]
  return RootContext(keys=tuple(kv[:, 0]), values=tuple(kv[:, 1]),
                     length=jnp.asarray(cache.length, jnp.int32))


def truncate_root(context: RootContext, capacity: int) -> RootContext:
  """The first `capacity` (static) token slots of a root context (any batch shape).

  The attention of every expansion reads the root context's whole capacity, so
  a search from a history of t tokens reads less with a capacity just >= t
  (`mbalchemy.agents.learned_planner` picks one of a few capacities per step).
  The caller guarantees length <= capacity: later tokens are dropped.
  """
  if not 1 <= capacity <= context.keys[0].shape[-2]:
    raise ValueError(f"truncate_root: capacity={capacity}; expected 1..{context.keys[0].shape[-2]}.")
  cut = lambda x: x[..., :capacity, :]
  return RootContext(keys=tuple(map(cut, context.keys)), values=tuple(map(cut, context.values)),
                     length=jnp.minimum(context.length, capacity), particles=context.particles)


def learned_root(context, obs, reward, memory=None) -> protocol.Root:
  """`Root` of B real histories for `learned_model`.

  Args:
    context: batched `RootContext`, or a `KVCache` (converted with
      `root_context`), holding tokens 0..t-1 of each history.
    obs: `[B, 39]` o_t, values (float) or ids (int).
    reward: `[B]` r_t (0 at t = 0), values (float) or ids (int).
    memory: with a conditioning state, the tables after o_t, `[B, MEMORY_SIZE]` or packed
      uint32 `[B, WORDS]` (`mbalchemy.model.memory.update` on the cache's last token). When
      `context` is a `KVCache` that carries a memory (a model with a conditioning state), None
      computes it from the cache and o_t.

  Returns:
    `Root(payload=Token, step=context.length, context=RootContext)`.
  """
  if isinstance(context, cache_lib.KVCache):
    if memory is None and context.memory is not None:
      memory = memory_lib.update_ids(context.memory, context.last_obs, context.last_action,
                                     inference.as_obs_ids(obs), context.length)
    context = root_context(context)
  if not isinstance(context, RootContext):
    raise TypeError(f"learned_root: context is a {type(context).__name__}; expected a "
                    "RootContext or a KVCache.")
  obs_ids = inference.as_obs_ids(obs)
  reward_ids = inference.as_reward_ids(reward)
  batch = context.length.shape[0] if jnp.ndim(context.length) == 1 else None
  if batch is None or obs_ids.shape != (batch, enc.OBS_DIM) or reward_ids.shape != (batch,):
    raise ValueError(f"learned_root: context.length {jnp.shape(context.length)}, obs "
                     f"{obs_ids.shape}, reward {reward_ids.shape}; expected [B], "
                     f"[B, {enc.OBS_DIM}] and [B].")
  if memory is not None and memory.dtype != jnp.uint32:
    memory = memory_lib.pack(memory)
  payload = Token(obs=obs_ids.astype(jnp.int8), reward=reward_ids.astype(jnp.int8), memory=memory)
  return protocol.Root(payload=payload, step=context.length, context=context)


# ---------------------------------------------------------------------------- the model


def _check_net(net: WorldModel) -> None:
  if not isinstance(net, WorldModel):
    raise TypeError(f"learned_model: net is a {type(net).__name__}; expected a WorldModel.")
  if net.config.backbone != "transformer":
    raise ValueError(f"learned_model: net.config.backbone={net.config.backbone!r}; the tree "
                     "KV cache needs the 'transformer' backbone.")


@functools.lru_cache(maxsize=None)
def learned_model(net: WorldModel, episode_length: int = constants.EPISODE_LENGTH,
                  distinct_only: bool = True,
                  leaf_values: str | None = None,
                  belief_particles: int = 0) -> protocol.SearchModel:
  """A `SearchModel` sampling (o', r') from the Transformer world model `net`.

  Cached: equal arguments give the same object, so jitted searches are reused.
  Pass the world-model parameters (`{'params': ...}`) as `params` to `search`,
  a root from `learned_root`, and a `SearchConfig` with a bounded `max_depth`
  (e.g. `DEFAULT_MAX_DEPTH`): each expansion gathers D ancestor KVs.

  Args:
    net: the (unbound) `WorldModel`, Transformer backbone.
    episode_length: children at step `episode_length` are marked terminal.
    distinct_only: restrict the search to `mbalchemy.env.actions.distinct_actions`
      of each node's (predicted) observation: no certain no-ops, one potion per
      colour (the default, as in every planner). False: all 40 actions (Algorithm 1 as
      printed).
    leaf_values: each expansion also gives its K children's values (`Expansion.values`, at
      the heads' `value_discount`), for the same `SearchConfig.leaf_value`: "learned", the
      value head's estimate (`ModelConfig.value_head`, `mbalchemy.model.value`); "revealed",
      the trial optimum under one chemistry drawn per child from the belief head
      (`ModelConfig.belief_head`, `mbalchemy.model.belief`); None: no values.
    belief_particles: with "revealed", N > 0 draws the chemistries from N particles per
      search instead (`mbalchemy.search.models.particles`: drawn from the belief head at the
      root by `with_belief_particles`, conditioned in the tree by each sampled step); 0 runs
      the head on every child.

  Returns:
    A `SearchModel` with |A| = 40, decision payload `Token`, chance payload one
    token's KV `[num_layers, 2, num_heads, head_dim]` (the model's dtype) and
    root context `RootContext`.
  """
  _check_net(net)
  needs = {None: True, "learned": net.config.value_head, "revealed": net.config.belief_head}
  if leaf_values not in needs:
    raise ValueError(f"learned_model: leaf_values={leaf_values!r}; expected None, 'learned' or "
                     "'revealed'.")
  if not needs[leaf_values]:
    raise ValueError(f"learned_model(leaf_values={leaf_values!r}) needs a world model with a "
                     f"{'value' if leaf_values == 'learned' else 'belief'} head "
                     "(ModelConfig.value_head / belief_head, e.g. the cpu_icl_value preset).")
  if belief_particles:
    if leaf_values != "revealed":
      raise ValueError(f"learned_model: belief_particles={belief_particles} prices leaves by "
                       f"revealed values; got leaf_values={leaf_values!r}.")
    particles_lib.check_count(belief_particles)
    check_particle_head(net)
  value_discount = net.config.value_discount
  kv_shape = net.config.token_kv_shape
  kv_dtype = jnp.dtype(net.config.dtype)

  def init_chance_payload(params, context):
    del params, context
    return jnp.zeros(kv_shape, kv_dtype)

  use_memory = conditioning.has_state(net.config)

  def expand(params, key, context: RootContext, node: protocol.NodeView, action,
             num_samples: int) -> protocol.Expansion:
    if use_memory and node.payload.memory is None:
      raise ValueError("learned_model: this model's conditioning carries the outcome memory "
                       "(conditioning.has_state), so its roots need the memory table "
                       "(learned_root(..., memory=...))")
    table = memory_lib.unpack(node.payload.memory) if use_memory else None
    e, token_kv = tree_step(net, params, node.payload.obs, node.payload.reward, action, context,
                            node.ancestor_chance, node.ancestor_mask, node.depth, table)
    obs_ids, reward_ids = inference.sample_next(net, params, key, e, num_samples,
                                                obs=node.payload.obs, action=action, memory=table)
    child_table = child_memory = None
    if use_memory:  # Each child's table: this one plus the transition to its observation.
      child_memory = jax.vmap(memory_lib.update_packed, in_axes=(None, None, None, 0, None))(
          node.payload.memory, node.payload.obs, action, obs_ids, node.step + 1)
      if leaf_values is not None and not belief_particles:  # The heads read the children's.
        child_table = memory_lib.unpack(child_memory)
    child_values = child_mask = None
    e_k = jnp.broadcast_to(e, (num_samples,) + e.shape)  # Children share e_t, not o_{t+1}.
    if belief_particles:
      if node.payload.mask is None or context.particles is None:
        raise ValueError("learned_model(belief_particles=N): the root needs its particles "
                         "(learned_belief.with_belief_particles).")
      obs, child_obs = enc.decode_obs(node.payload.obs), enc.decode_obs(obs_ids)
      child_mask = jax.vmap(lambda o: particles_lib.condition(
          context.particles, node.payload.mask, obs, action, o, node.step + 1))(child_obs)
      child_values = jax.vmap(lambda m, k, o: particles_lib.revealed_value(
          context.particles, m, k, o, node.step + 1, value_discount))(
              child_mask, jax.random.split(jax.random.fold_in(key, 1), num_samples), child_obs)
    elif leaf_values == "learned":
      child_values = net.apply(params, e_k, obs_ids, child_table, node.step + 1,
                               method=WorldModel.value)
    elif leaf_values == "revealed":
      logits = net.apply(params, e_k, obs_ids, child_table, node.step + 1,
                         method=WorldModel.belief)
      keys = jax.random.split(jax.random.fold_in(key, 1), 2 * num_samples)
      chemistry = jax.vmap(lambda lg, k: belief_lib.draw(lg, k, net.config.belief_frame))(
          logits, keys[:num_samples])
      states = jax.vmap(belief_lib.state_showing, in_axes=(0, 0, 0, None))(
          chemistry, keys[num_samples:], enc.decode_obs(obs_ids), node.step + 1)
      child_values = jax.vmap(lambda s: optimum.trial_value(s, value_discount))(states)
    terminal = jnp.broadcast_to(node.step + 1 >= episode_length, (num_samples,))
    return protocol.Expansion(
        child_payloads=Token(obs=obs_ids.astype(jnp.int8), reward=reward_ids.astype(jnp.int8),
                             memory=child_memory, mask=child_mask),
        rewards=enc.decode_reward(reward_ids),
        chance_payload=token_kv.astype(kv_dtype),
        merge_keys=merge_codes(obs_ids, reward_ids),
        terminal=terminal, values=child_values)

  return alchemy.search_model(expand, init_chance_payload,
                              lambda payload: enc.decode_obs(payload.obs), distinct_only)
