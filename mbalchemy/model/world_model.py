"""The world model of Pinon et al. 2022 (§2.3, Fig. 3, Table 3) as a Flax module.

Token t is Dense([onehot(o_t) over the 39 padded vocabularies, onehot(r_t),
onehot(a_t)]) plus sinusoidal positions for the Transformer. The backbone turns
tokens 0..t into e_t, from which the heads predict (o_{t+1}, r_{t+1}); the reward
and the observation are independent given e_t.

The additions that are not in the paper plug in at one place, `conditioning`: its
module adds terms to the tokens, inputs to the observation head and a state (the
`state=` / `next_state=` arguments below, None for the paper's model).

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
  sequence_state / head_inputs   the conditioning's state of whole sequences, the head's inputs;
  value / belief / with_values   the value and belief heads (`ModelConfig.value_head`,
            `belief_head`) on given encodings, and the training forward with them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from mbalchemy import prng
from mbalchemy.model import encoding as enc
from mbalchemy.model.conditioning import Conditioning
from mbalchemy.model.config import ModelConfig
from mbalchemy.model.heads import ObsHead, RewardHead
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
    # The additions' layers keep their place at the top of the parameters (share_scope).
    self.conditioning = Conditioning(c)
    nn.share_scope(self, self.conditioning)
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
            state=None) -> jax.Array:
    """Token embeddings without positions: Dense of the concatenated one-hots, plus the
    conditioning's terms (`Conditioning.add_to_tokens`).

    Args:
      obs_ids: int[..., 39] ids of o_t (whole sequences int[..., T, 39] for a state-carrying
        conditioning and no `state`).
      reward_ids: int[...] ids of r_t.
      actions: int[...] a_t in [0, 40).
      state: the conditioning's state after token t, or None (computed from whole sequences).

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
    return self.conditioning.add_to_tokens(self.token_embed(onehot), obs_onehot, actions, state)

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

  def sequence_state(self, obs_ids, actions):
    """The conditioning's state after each token, [B, T, ...] (None for the paper's model)."""
    return self.conditioning.sequence_state(obs_ids, actions)

  def head_inputs(self, obs_ids, actions, state=None) -> dict:
    """Keyword arguments of the observation head besides e_t ({} for the paper's model;
    `Conditioning.head_inputs`)."""
    return self.conditioning.head_inputs(obs_ids, actions, state)

  def encode(self, obs_ids, reward_ids, actions, deterministic: bool = True, state=None):
    """ids [B, T, 39], [B, T], [B, T] -> (e [B, T, E], kv or None); see `backbone`.

    A token with an out-of-range id makes e and kv NaN from that token on
    (poisoning the outputs rather than the input keeps earlier, valid tokens
    finite: masked attention would otherwise multiply NaN values by 0).
    """
    e, kv = self.backbone(self.embed(obs_ids, reward_ids, actions, state), deterministic)
    bad = jnp.cumsum(~self.token_valid(obs_ids, reward_ids, actions), axis=-1) > 0  # [B, T]
    e = jnp.where(bad[..., None], jnp.nan, e)
    if kv is not None:
      kv = jnp.where(bad.reshape(bad.shape + (1,) * (kv.ndim - 2)), jnp.nan, kv)
    return e, kv

  def step(self, obs_ids, reward_id, action, context_kv, context_mask, position, state=None):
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
      state: the conditioning's state after this token (for the outcome memory, its table
        float[MEMORY_SIZE], `memory.update`); None for a model without one.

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
                            state)

  def _step_token(self, obs_ids, reward_id, action, position, layer_step, state=None):
    """Shared body of `step` / `step_split`; layer_step(i, layer, x) -> (x, kv)."""
    c = self.config
    self.conditioning.check_step_state(state)
    x = self.embed(obs_ids, reward_id, action, state)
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
                 ancestor_kv, ancestor_mask, position, state=None):
    """`step` with a two-part context: a head-major root plus token-major ancestors.

    The tree search's layout (`mbalchemy.search.models.learned`): the real history's
    cache is read in place and the node's ancestors are gathered per expansion.

    Args:
      obs_ids, reward_id, action, position: as in `step`.
      root_keys, root_values: per layer, [H, L, Dh] root keys/values.
      root_mask: bool[L], valid root entries.
      ancestor_kv: [N, num_layers, 2, H, Dh] ancestors' keys/values.
      ancestor_mask: bool[N], valid ancestors.
      state: as in `step`.

    Returns:
      e_t float32[E] and token_kv [num_layers, 2, H, Dh], as in `step`.
    """
    c = self.config
    if c.backbone != "transformer":
      raise NotImplementedError("WorldModel.step_split needs the Transformer backbone.")
    return self._step_token(
        obs_ids, reward_id, action, position,
        lambda i, layer, x: layer.step_split(x, root_keys[i], root_values[i], root_mask,
                                             ancestor_kv[:, i], ancestor_mask), state)

  def rnn_step(self, obs_ids, reward_id, action, state, conditioning_state=None):
    """One token of the GRU backbone: state [rnn_layers, rnn_dim] -> (e_t [E], state);
    conditioning_state as `step`'s state."""
    if self.config.backbone != "gru":
      raise NotImplementedError("rnn_step needs the GRU backbone; use step for the Transformer")
    self.conditioning.check_step_state(conditioning_state)
    x = self.embed(obs_ids, reward_id, action, conditioning_state)
    x = x + jnp.where(self.token_valid(obs_ids, reward_id, action), 0.0, jnp.nan).astype(x.dtype)
    new = []
    for i, layer in enumerate(self.rnn):
      x = layer.step(x, state[i].astype(x.dtype))
      new.append(x)
    return x.astype(jnp.float32), jnp.stack(new, axis=0).astype(state.dtype)

  # -- heads --------------------------------------------------------------------------------

  def obs_logits(self, e: jax.Array, next_obs_ids: jax.Array, obs_ids=None, actions=None,
                 state=None) -> jax.Array:
    """e [..., E], ids of o_{t+1} [..., 39] -> teacher-forced logits float32[..., 39, V].

    A conditioning whose head reads the token (`conditioning.head_reads_token`) also needs
    o_t's ids, a_t and its state after token t, with e's leading shape.
    """
    return self.obs_head(e, next_obs_ids, **self.head_inputs(obs_ids, actions, state))

  def value(self, e: jax.Array, next_obs_ids: jax.Array, next_state, position) -> jax.Array:
    """The value head (`mbalchemy.model.value`): float32[...] the estimated revealed value of
    the state after token t, from e_t [..., E], the ids of o_{t+1} [..., 39], the
    conditioning's state after o_{t+1} (None without one) and t + 1."""
    if not self.config.value_head:
      raise ValueError("WorldModel.value needs ModelConfig.value_head=True")
    return self.value_head(e, next_obs_ids, self.conditioning.heads_state(next_state), position)

  def belief(self, e: jax.Array, next_obs_ids: jax.Array, next_state, position):
    """The belief head (`mbalchemy.model.belief`): `Factors` of logits, the learned posterior
    over the chemistry after o_{t+1}; inputs as `value`'s."""
    if not self.config.belief_head:
      raise ValueError("WorldModel.belief needs ModelConfig.belief_head=True")
    return self.belief_head(e, next_obs_ids, self.conditioning.heads_state(next_state), position)

  def reward_logits(self, e: jax.Array) -> jax.Array:
    """e [..., E] -> logits of r_{t+1}, float32[..., 5]."""
    return self.reward_head(e)

  def sample(self, e: jax.Array, key: jax.Array, num_samples: int, obs_ids=None, action=None,
             state=None):
    """e [E] -> K draws of (o_{t+1} ids int32[K, 39], r_{t+1} ids int32[K]).

    obs_ids int[39] of o_t, action int[] a_t and the conditioning's state after token t: as
    in `obs_logits`.

    Randomness: `key` seeds the counter-based hash of `mbalchemy.prng` (no
    threefry call), one uniform per drawn category.
    """
    # One hashed uniform per draw (`mbalchemy.prng`): columns 0..38 the observation
    # dimensions, column 39 the reward.
    u = prng.uniforms(key, (num_samples, enc.OBS_DIM + 1))
    obs = self.obs_head.sample(e, u[:, :enc.OBS_DIM], **self.head_inputs(obs_ids, action, state))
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
    state = self.sequence_state(obs_ids, actions)
    e, _ = self.encode(obs_ids, reward_ids, actions, deterministic, state)
    head = self.head_inputs(obs_ids, actions, state)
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
    state, next_state = self.conditioning.sequence_states(obs_ids, actions, next_obs_ids)
    e, _ = self.encode(obs_ids, reward_ids, actions, deterministic, state)
    head = self.head_inputs(obs_ids, actions, state)
    obs_logits, reward_logits = self.obs_head(e, next_obs_ids, **head), self.reward_head(e)
    head_e = jax.lax.stop_gradient(e) if detach_values else e
    position = jnp.arange(1, obs_ids.shape[-2] + 1)
    heads = {}
    if self.config.value_head:
      heads["value"] = self.value(head_e, next_obs_ids, next_state, position)
    if self.config.belief_head:
      heads["belief"] = self.belief(head_e, next_obs_ids, next_state, position)
    return obs_logits, reward_logits, heads
