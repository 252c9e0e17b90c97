"""The world model of Pinon et al. 2022 (§2.3, Fig. 3, Table 3) as a Flax module.

Token t is Dense([onehot(o_t) over the 39 padded vocabularies, onehot(r_t),
onehot(a_t)]) plus sinusoidal positions for the Transformer; plus Dense of the
items a_t selects with `action_features` (`selection`), and Dense of the outcome
memory and its reads with `outcome_memory` (`memory`). The backbone turns tokens
0..t into e_t, from which the heads predict (o_{t+1}, r_{t+1}). The reward and
the observation are independent given e_t (with `copy_edit_head` the observation
head also reads o_t, a_t and the memory: `heads.CopyEditInputs`).

All inputs here are ids (see `encoding`); the public functions in `inference`
also accept values. A token containing an id outside its vocabulary (e.g. -1
from `encoding.encode_obs`) makes its encoding and those of all later tokens
NaN, so an out-of-vocabulary value can never pass as a silent category.

Methods (call with `model.apply(params, ..., method=...)`):
  __call__  training forward, teacher-forced logits of the whole sequence;
  encode    ids -> e [B, T, E] and every token's K/V;
  backbone  token embeddings -> e (used by the gradient-causality test);
  step      one token against an explicit K/V context (Transformer);
  rnn_step  one token against a recurrent state (GRU backbone);
  obs_logits / reward_logits / sample   the heads on given encodings;
  sequence_memory / head_inputs   the outcome memory of whole sequences, the head's inputs;
  value / belief / with_values   the value and belief heads (`ModelConfig.value_head`,
            `belief_head`) on given encodings, and the training forward with them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from mbalchemy import prng
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model import selection
from mbalchemy.model.config import ModelConfig
from mbalchemy.model.heads import CopyEditInputs, ObsHead, RewardHead
from mbalchemy.model.gru import GRULayer
from mbalchemy.model.layers import LN_EPSILON, Dropout, TransformerLayer, sinusoidal_positions
from mbalchemy.model.belief import BeliefHead
from mbalchemy.model.value import ValueHead


class WorldModel(nn.Module):
  """p(o_{t+1}, r_{t+1} | o_<=t, r_<=t, a_<=t) with a causal backbone.

  Attributes:
    config: the architecture (`ModelConfig`).
  """

  config: ModelConfig

  def setup(self):
    c = self.config
    dtype = jnp.dtype(c.dtype)
    self.token_embed = nn.Dense(c.embed_dim, dtype=dtype)
    self.input_drop = Dropout(c.dropout_rate)
    if c.action_features:
      self.select_embed = nn.Dense(c.embed_dim, use_bias=False, dtype=dtype)
    if c.outcome_memory:
      self.memory_embed = nn.Dense(c.embed_dim, use_bias=False, dtype=dtype)
    if c.copy_edit_head:
      self.copy_edit = CopyEditInputs(c)
    if c.backbone == "transformer":
      self.layers = [TransformerLayer(c) for _ in range(c.num_layers)]
      if c.layer_norm == "pre":
        self.final_norm = nn.LayerNorm(epsilon=LN_EPSILON, dtype=dtype)
    else:
      self.rnn = [GRULayer(c.rnn_dim) for _ in range(c.rnn_layers)]
    self.reward_head = RewardHead(c)
    self.obs_head = ObsHead(c)
    if c.value_head:
      self.value_head = ValueHead(c.value_hidden, c.dtype)
    if c.belief_head:
      self.belief_head = BeliefHead(c.value_hidden, c.dtype, read_e=c.belief_inputs == "all")

  # -- inputs -------------------------------------------------------------------------------

  def embed(self, obs_ids: jax.Array, reward_ids: jax.Array, actions: jax.Array,
            memory=None) -> jax.Array:
    """Token embeddings without positions: Dense of the concatenated one-hots.

    Args:
      obs_ids: int[..., 39] ids of o_t (int[..., T, 39] with `outcome_memory` and no
        `memory`).
      reward_ids: int[...] ids of r_t.
      actions: int[...] a_t in [0, 40).
      memory: with `outcome_memory`, the table after token t [..., MEMORY_SIZE]; None computes
        it from whole sequences (`memory.sequence_memory`).

    Returns:
      [..., E] tokens (finite even for out-of-range ids; see `token_valid`).
    """
    c = self.config
    dtype = jnp.dtype(c.dtype)
    obs_onehot = jax.nn.one_hot(obs_ids, enc.MAX_VOCAB, dtype=dtype)  # [..., 39, V]
    onehot = jnp.concatenate([
        obs_onehot.reshape(obs_ids.shape[:-1] + (enc.OBS_DIM * enc.MAX_VOCAB,)),
        jax.nn.one_hot(reward_ids, enc.NUM_REWARDS, dtype=dtype),
        jax.nn.one_hot(actions, enc.NUM_ACTIONS, dtype=dtype),
    ], axis=-1)  # [..., 39 * V + 5 + 40]
    x = self.token_embed(onehot)
    if c.action_features:
      x = x + self.select_embed(selection.action_features(obs_onehot, actions))
    if c.outcome_memory:
      if memory is None:
        memory = memory_lib.sequence_memory(obs_onehot, actions)
      features, _ = memory_lib.token_features(memory.astype(dtype), obs_onehot, actions)
      x = x + self.memory_embed(features)
    return x

  @staticmethod
  def token_valid(obs_ids: jax.Array, reward_ids: jax.Array, actions: jax.Array) -> jax.Array:
    """bool[...]: every id of the token is inside its vocabulary."""
    return (enc.obs_ids_valid(obs_ids).all(-1)
            & (reward_ids >= 0) & (reward_ids < enc.NUM_REWARDS)
            & (actions >= 0) & (actions < enc.NUM_ACTIONS))

  # -- backbone -----------------------------------------------------------------------------

  def _positions(self, t):
    """Sinusoidal position encodings [..., d_model] of positions t."""
    return sinusoidal_positions(t, self.config.d_model)

  def backbone(self, x_BxTxE: jax.Array, deterministic: bool = True):
    """Causal backbone over token embeddings (positions are added here).

    Args:
      x_BxTxE: [B, T, E] token embeddings of positions 0..T-1.
      deterministic: no dropout when True (else needs a 'dropout' rng).

    Returns:
      e: float32[B, T, E] encodings.
      kv: [B, T, num_layers, 2, H, Dh] keys/values of every token (Transformer),
        None for the GRU backbone.
    """
    c = self.config
    if c.backbone == "transformer":
      t = x_BxTxE.shape[-2]
      x = x_BxTxE
      x = x + self._positions(jnp.arange(t)).astype(x.dtype)
      x = self.input_drop(x, deterministic=deterministic)
      kvs = []
      for layer in self.layers:
        x, kv = layer(x, deterministic)
        kvs.append(kv)
      if c.layer_norm == "pre":
        x = self.final_norm(x)
      return x.astype(jnp.float32), jnp.stack(kvs, axis=2)
    x = self.input_drop(x_BxTxE, deterministic=deterministic)
    for i, layer in enumerate(self.rnn):
      x = layer(x, jnp.zeros(x.shape[:-2] + (c.rnn_dim,), x.dtype))
      if i + 1 < len(self.rnn):
        x = self.input_drop(x, deterministic=deterministic)
    return x.astype(jnp.float32), None

  def sequence_memory(self, obs_ids, actions):
    """The outcome memory after each token, [B, T, MEMORY_SIZE] (None without the switch)."""
    if not self.config.outcome_memory:
      return None
    return memory_lib.sequence_memory(jax.nn.one_hot(obs_ids, enc.MAX_VOCAB), actions)

  def head_inputs(self, obs_ids, actions, memory=None) -> dict:
    """Keyword arguments of the observation head from o_t, a_t and the memory ({} without
    `copy_edit_head`): `extra`, the per-dimension GRU inputs [..., 39, 3 G], and with
    `outcome_memory` `indicators`, the indicator table [..., 27, 4] (`ObsHead`)."""
    c = self.config
    if not c.copy_edit_head:
      return {}
    obs_onehot = jax.nn.one_hot(obs_ids, enc.MAX_VOCAB)
    if not c.outcome_memory:
      return dict(extra=self.copy_edit(obs_onehot, actions))
    if memory is None:
      raise ValueError("ModelConfig.outcome_memory=True: the head needs the memory table")
    memory = memory.astype(jnp.float32)
    exact = memory_lib.exact_outcome(memory, obs_onehot, actions)
    return dict(extra=self.copy_edit(obs_onehot, actions, exact),
                indicators=memory_lib.indicator_table(memory))

  def encode(self, obs_ids, reward_ids, actions, deterministic: bool = True, memory=None):
    """ids [B, T, 39], [B, T], [B, T] -> (e [B, T, E], kv or None); see `backbone`.

    A token with an out-of-range id makes e and kv NaN from that token on
    (poisoning the outputs rather than the input keeps earlier, valid tokens
    finite: masked attention would otherwise multiply NaN values by 0).
    """
    e, kv = self.backbone(self.embed(obs_ids, reward_ids, actions, memory), deterministic)
    bad = jnp.cumsum(~self.token_valid(obs_ids, reward_ids, actions), axis=-1) > 0  # [B, T]
    e = jnp.where(bad[..., None], jnp.nan, e)
    if kv is not None:
      kv = jnp.where(bad.reshape(bad.shape + (1,) * (kv.ndim - 2)), jnp.nan, kv)
    return e, kv

  def step(self, obs_ids, reward_id, action, context_kv, context_mask, position, memory=None):
    """One token of the Transformer against an explicit per-layer K/V context.

    Args:
      obs_ids: int[39] ids of o_t.
      reward_id: int[] id of r_t.
      action: int[] a_t.
      context_kv: [L, num_layers, 2, H, Dh] K/V of the context tokens (any
        order; e.g. a root history cache concatenated with tree ancestors).
      context_mask: bool[L], True where context_kv holds a real token.
      position: int[] absolute position t of this token (= number of real
        tokens before it in its sequence).
      memory: with `outcome_memory`, float[MEMORY_SIZE] the table after this token
        (`memory.update`); ignored otherwise.

    Returns:
      e_t: float32[E].
      token_kv: [num_layers, 2, H, Dh] this token's own keys/values. Both are
        NaN if an id of the token is out of range (and then so is every
        descendant that attends to it). Masked-out context entries never
        matter, whatever they hold (even NaN).
    """
    c = self.config
    if c.backbone != "transformer":
      raise NotImplementedError(
          "WorldModel.step needs the Transformer backbone (explicit K/V context); "
          "the GRU backbone steps a recurrent state with rnn_step / append instead.")
    return self._step_token(obs_ids, reward_id, action, position,
                            lambda i, layer, x: layer.step(x, context_kv[:, i], context_mask),
                            memory)

  def _check_memory(self, memory):
    if self.config.outcome_memory and memory is None:
      raise ValueError("ModelConfig.outcome_memory=True: a single-token step needs the memory "
                       "table after the token (mbalchemy.model.memory.update)")

  def _step_token(self, obs_ids, reward_id, action, position, layer_step, memory=None):
    """Shared body of `step` / `step_split`; layer_step(i, layer, x) -> (x, kv)."""
    c = self.config
    self._check_memory(memory)
    x = self.embed(obs_ids, reward_id, action, memory)
    x = x + self._positions(position).astype(x.dtype)
    token_kv = []
    for i, layer in enumerate(self.layers):
      x, kv = layer_step(i, layer, x)
      token_kv.append(kv)
    if c.layer_norm == "pre":
      x = self.final_norm(x)
    valid = self.token_valid(obs_ids, reward_id, action)
    e = jnp.where(valid, x.astype(jnp.float32), jnp.nan)
    return e, jnp.where(valid, jnp.stack(token_kv, axis=0), jnp.nan)

  def step_split(self, obs_ids, reward_id, action, root_keys, root_values, root_mask,
                 ancestor_kv, ancestor_mask, position, memory=None):
    """`step` with a two-part context: a head-major root plus token-major ancestors.

    The tree search's layout (`mbalchemy.search.models.learned`): the real history's
    cache is read in place and the node's ancestors are gathered per expansion.

    Args:
      obs_ids, reward_id, action, position: as in `step`.
      root_keys, root_values: per layer, [H, L, Dh] root keys/values.
      root_mask: bool[L], valid root entries.
      ancestor_kv: [N, num_layers, 2, H, Dh] ancestors' keys/values.
      ancestor_mask: bool[N], valid ancestors.
      memory: as in `step`.

    Returns:
      e_t float32[E] and token_kv [num_layers, 2, H, Dh], as in `step`.
    """
    c = self.config
    if c.backbone != "transformer":
      raise NotImplementedError("WorldModel.step_split needs the Transformer backbone.")
    return self._step_token(
        obs_ids, reward_id, action, position,
        lambda i, layer, x: layer.step_split(x, root_keys[i], root_values[i], root_mask,
                                             ancestor_kv[:, i], ancestor_mask), memory)

  def rnn_step(self, obs_ids, reward_id, action, state, memory=None):
    """One token of the GRU backbone: state [rnn_layers, rnn_dim] -> (e_t [E], state)."""
    if self.config.backbone != "gru":
      raise NotImplementedError("rnn_step needs the GRU backbone; use step for the Transformer")
    self._check_memory(memory)
    x = self.embed(obs_ids, reward_id, action, memory)
    x = x + jnp.where(self.token_valid(obs_ids, reward_id, action), 0.0, jnp.nan).astype(x.dtype)
    new = []
    for i, layer in enumerate(self.rnn):
      x = layer.step(x, state[i].astype(x.dtype))
      new.append(x)
    return x.astype(jnp.float32), jnp.stack(new, axis=0).astype(state.dtype)

  # -- heads --------------------------------------------------------------------------------

  def obs_logits(self, e: jax.Array, next_obs_ids: jax.Array, obs_ids=None, actions=None,
                 memory=None) -> jax.Array:
    """e [..., E], ids of o_{t+1} [..., 39] -> teacher-forced logits float32[..., 39, V].

    With `copy_edit_head` the head also needs o_t's ids, a_t and (with `outcome_memory`) the
    memory after token t, with e's leading shape.
    """
    return self.obs_head(e, next_obs_ids, **self._head_extra(obs_ids, actions, memory))

  def _head_extra(self, obs_ids, actions, memory):
    if not self.config.copy_edit_head:
      return {}
    if obs_ids is None or actions is None:
      raise ValueError("ModelConfig.copy_edit_head=True: the observation head needs o_t's ids "
                       "and a_t (obs_ids=, actions=)")
    return self.head_inputs(obs_ids, actions, memory)

  def value(self, e: jax.Array, next_obs_ids: jax.Array, next_memory, position) -> jax.Array:
    """The value head (`mbalchemy.model.value`): float32[...] the estimated revealed value of
    the state after token t, from e_t [..., E], the ids of o_{t+1} [..., 39], with
    `outcome_memory` the table after o_{t+1} [..., MEMORY_SIZE] (else None) and t + 1."""
    if not self.config.value_head:
      raise ValueError("WorldModel.value needs ModelConfig.value_head=True")
    return self.value_head(e, next_obs_ids, self._next_memory(next_memory), position)

  def belief(self, e: jax.Array, next_obs_ids: jax.Array, next_memory, position):
    """The belief head (`mbalchemy.model.belief`): `Factors` of logits, the learned posterior
    over the chemistry after o_{t+1}; inputs as `value`'s."""
    if not self.config.belief_head:
      raise ValueError("WorldModel.belief needs ModelConfig.belief_head=True")
    return self.belief_head(e, next_obs_ids, self._next_memory(next_memory), position)

  def _next_memory(self, next_memory):
    if not self.config.outcome_memory:
      return None
    if next_memory is None:
      raise ValueError("ModelConfig.outcome_memory=True: the value and belief heads need the "
                       "memory table after o_{t+1}")
    return next_memory

  def reward_logits(self, e: jax.Array) -> jax.Array:
    """e [..., E] -> logits of r_{t+1}, float32[..., 5]."""
    return self.reward_head(e)

  def sample(self, e: jax.Array, key: jax.Array, num_samples: int, obs_ids=None, action=None,
             memory=None):
    """e [E] -> K draws of (o_{t+1} ids int32[K, 39], r_{t+1} ids int32[K]).

    With `copy_edit_head`: obs_ids int[39] of o_t, action int[] a_t and (with
    `outcome_memory`) the memory after token t are needed too.

    Randomness: `key` seeds the counter-based hash of `mbalchemy.prng` (no
    threefry call), one uniform per drawn category.
    """
    # One hashed uniform per draw (`mbalchemy.prng`): columns 0..38 the observation
    # dimensions, column 39 the reward.
    u = prng.uniforms(key, (num_samples, enc.OBS_DIM + 1))
    obs = self.obs_head.sample(e, u[:, :enc.OBS_DIM], **self._head_extra(obs_ids, action, memory))
    rew = prng.categorical(jnp.broadcast_to(self.reward_head(e), (num_samples, enc.NUM_REWARDS)),
                           u[:, enc.OBS_DIM])
    return obs, rew

  def __call__(self, obs_ids, reward_ids, actions, next_obs_ids, deterministic: bool = True):
    """Training forward: token t predicts (o_{t+1}, r_{t+1}).

    Args:
      obs_ids: int[B, T, 39] ids of o_0..o_{T-1}.
      reward_ids: int[B, T] ids of r_0..r_{T-1}.
      actions: int[B, T] a_0..a_{T-1}.
      next_obs_ids: int[B, T, 39] ids of o_1..o_T (teacher forcing and targets).
      deterministic: no dropout when True (else needs a 'dropout' rng).

    Returns:
      obs_logits: float32[B, T, 39, V] (-inf on padded categories).
      reward_logits: float32[B, T, 5].
    """
    memory = self.sequence_memory(obs_ids, actions)
    e, _ = self.encode(obs_ids, reward_ids, actions, deterministic, memory)
    head = self.head_inputs(obs_ids, actions, memory)
    return self.obs_head(e, next_obs_ids, **head), self.reward_head(e)

  def with_values(self, obs_ids, reward_ids, actions, next_obs_ids, deterministic: bool = True,
                  detach_values: bool = False):
    """`__call__` plus the value and belief heads for the state after every token.

    Args:
      obs_ids, reward_ids, actions, next_obs_ids, deterministic: as in `__call__`.
      detach_values: stop the heads' gradients at e_t (fine-tuning the heads alone on a
        trained world model).

    Returns:
      (obs_logits, reward_logits, heads): `heads` holds "value", float32[B, T] (entry t
      estimates the revealed value of s_{t+1}, `mbalchemy.model.value`) and "belief", the
      `belief.Factors` of logits [B, T, size] after o_{t+1}, for the heads the model has.
    """
    memory = next_memory = None
    if self.config.outcome_memory:  # Tables after o_0..o_T; a_T (never used) padded.
      all_obs = jnp.concatenate([obs_ids, next_obs_ids[..., -1:, :]], axis=-2)
      all_actions = jnp.concatenate([actions, jnp.zeros_like(actions[..., :1])], axis=-1)
      tables = self.sequence_memory(all_obs, all_actions)
      memory, next_memory = tables[..., :-1, :], tables[..., 1:, :]
    e, _ = self.encode(obs_ids, reward_ids, actions, deterministic, memory)
    head = self.head_inputs(obs_ids, actions, memory)
    obs_logits, reward_logits = self.obs_head(e, next_obs_ids, **head), self.reward_head(e)
    head_e = jax.lax.stop_gradient(e) if detach_values else e
    position = jnp.arange(1, obs_ids.shape[-2] + 1)
    heads = {}
    if self.config.value_head:
      heads["value"] = self.value(head_e, next_obs_ids, next_memory, position)
    if self.config.belief_head:
      heads["belief"] = self.belief(head_e, next_obs_ids, next_memory, position)
    return obs_logits, reward_logits, heads
