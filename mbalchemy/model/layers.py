"""Building blocks: sinusoidal positions and a causal Transformer layer with an
explicit key/value interface (the GRU pieces live in `gru`).

Key/value layout (used by `WorldModel.step` and the planner's tree cache): a
token's keys and values in one layer are `[2, num_heads, head_dim]` (index 0 =
K, 1 = V); over all layers `[num_layers, 2, num_heads, head_dim]`; a context of
L tokens is token-major, `[L, num_layers, 2, num_heads, head_dim]`, so that
stacking or concatenating token K/Vs along axis 0 builds a context.
Attention is permutation invariant over its keys (positions enter through the
input embeddings), so context entries may come in any order.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import flax.linen as nn

from mbalchemy import prng
from mbalchemy.model.config import ModelConfig

LN_EPSILON = 1e-5  # PyTorch's LayerNorm default.


def sinusoidal_positions(positions: jax.Array, dim: int) -> jax.Array:
  """Vaswani et al. positions: PE[p, 2i] = sin(p / 10000^(2i/dim)), PE[p, 2i+1] = cos(.).

  Args:
    positions: int[...] absolute positions (any shape, may be traced).
    dim: even embedding width.

  Returns:
    float32[..., dim].
  """
  inv_freq = jnp.exp(-math.log(10000.0) * jnp.arange(0, dim, 2, dtype=jnp.float32) / dim)
  angles = jnp.asarray(positions, jnp.float32)[..., None] * inv_freq  # [..., dim / 2]
  return jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1).reshape(angles.shape[:-1] + (dim,))


class Dropout(nn.Module):
  """Inverted dropout (as `nn.Dropout`) with masks from `mbalchemy.prng.hash_bits`.

  `nn.Dropout` draws its mask with threefry, which on CPU cost ~20x more than the
  hash (measured on the attention probabilities [25, 4, 200, 200]: 98 ms vs
  4.5 ms), about a sixth of the paper-size training step. Element i of the
  (row-major) input is dropped iff hash(key, i) < rate * 2^32, so the mask is a
  pure function of the 'dropout' rng and the global index: identical however
  the batch is sharded.
  """

  rate: float

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
    if deterministic or self.rate == 0.0:
      return x
    if not 0.0 <= self.rate < 1.0:
      raise ValueError(f"dropout rate {self.rate} must be in [0, 1)")
    if x.size >= 2**32:
      raise ValueError(f"Dropout: {x.size} elements exceed the 2^32 counters of the hash")
    counters = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape)
    bits = prng.hash_bits(prng.key_words(self.make_rng("dropout")), counters)
    keep = bits >= jnp.uint32(min(round(self.rate * 2.0**32), 2**32 - 1))
    return jnp.where(keep, x / jnp.asarray(1.0 - self.rate, x.dtype), jnp.zeros((), x.dtype))


def _softmax_f32(logits: jax.Array) -> jax.Array:
  return jax.nn.softmax(logits.astype(jnp.float32), axis=-1)


class TransformerLayer(nn.Module):
  """One encoder layer (self-attention + ReLU feed-forward), post- or pre-LN.

  Post-LN: a = LN1(x + drop(attn(x))), y = LN2(a + drop(ffn(a))).
  Pre-LN:  a = x + drop(attn(LN1(x))), y = a + drop(ffn(LN2(a))).
  Keys and values are computed from the attention input (x, or LN1(x) pre-LN).
  """

  config: ModelConfig

  def setup(self):
    c = self.config
    dtype = jnp.dtype(c.dtype)
    hd = (c.num_heads, c.head_dim)
    self.query = nn.DenseGeneral(hd, dtype=dtype, name="query")
    self.key = nn.DenseGeneral(hd, dtype=dtype, name="key")
    self.value = nn.DenseGeneral(hd, dtype=dtype, name="value")
    self.out = nn.DenseGeneral(c.d_model, axis=(-2, -1), dtype=dtype, name="out")
    self.ffn_in = nn.Dense(c.mlp_dim, dtype=dtype, name="ffn_in")
    self.ffn_out = nn.Dense(c.d_model, dtype=dtype, name="ffn_out")
    self.ln1 = nn.LayerNorm(epsilon=LN_EPSILON, dtype=dtype, name="ln1")
    self.ln2 = nn.LayerNorm(epsilon=LN_EPSILON, dtype=dtype, name="ln2")
    self.drop = Dropout(c.dropout_rate)

  def _ffn(self, x, deterministic):
    h = nn.relu(self.ffn_in(x))
    return self.ffn_out(self.drop(h, deterministic=deterministic))

  def _finish(self, x, attn_out, deterministic):
    """Residual adds, norms and feed-forward after the attention output."""
    if self.config.layer_norm == "post":
      a = self.ln1(x + self.drop(attn_out, deterministic=deterministic))
      return self.ln2(a + self.drop(self._ffn(a, deterministic), deterministic=deterministic))
    a = x + self.drop(attn_out, deterministic=deterministic)
    return a + self.drop(self._ffn(self.ln2(a), deterministic), deterministic=deterministic)

  def _attn_input(self, x):
    return x if self.config.layer_norm == "post" else self.ln1(x)

  def __call__(self, x_BxTxD: jax.Array, deterministic: bool) -> tuple[jax.Array, jax.Array]:
    """Causal self-attention over a full sequence.

    Args:
      x_BxTxD: [B, T, D] input tokens.
      deterministic: disables dropout when True (else needs a 'dropout' rng).

    Returns:
      y: [B, T, D] output tokens.
      kv: [B, T, 2, H, Dh] keys (index 0) and values (index 1) of every token.
    """
    u = self._attn_input(x_BxTxD)
    q, k, v = self.query(u), self.key(u), self.value(u)  # [B, T, H, Dh]
    t = x_BxTxD.shape[-2]
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(self.config.head_dim)
    causal = jnp.tril(jnp.ones((t, t), bool))
    logits = jnp.where(causal, logits.astype(jnp.float32), jnp.finfo(jnp.float32).min)
    probs = self.drop(_softmax_f32(logits), deterministic=deterministic).astype(v.dtype)
    attn = self.out(jnp.einsum("bhqk,bkhd->bqhd", probs, v))
    return self._finish(x_BxTxD, attn, deterministic), jnp.stack([k, v], axis=-3)

  def step(self, x_D: jax.Array, context_kv: jax.Array,
           context_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One token attending to an explicit context and to itself (no dropout).

    Args:
      x_D: [D] the new token.
      context_kv: [L, 2, H, Dh] keys/values of the context tokens in this layer.
      context_mask: bool[L], True for valid context entries.

    Returns:
      y: [D] output token.
      token_kv: [2, H, Dh] this token's key and value in this layer.
    """
    c = self.config
    empty = jnp.zeros((c.num_heads, 0, c.head_dim), x_D.dtype)
    return self.step_split(x_D, empty, empty, jnp.zeros((0,), bool), context_kv, context_mask)

  def step_split(self, x_D: jax.Array, root_k: jax.Array, root_v: jax.Array,
                 root_mask: jax.Array, ancestor_kv: jax.Array,
                 ancestor_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`step` with the context in two parts, read in place (no concatenation).

    The tree search's layout: a head-major root history plus token-major tree
    ancestors. One softmax runs over the root, ancestor and self logits, so the
    result equals `step` on the concatenated context.

    Args:
      x_D: [D] the new token.
      root_k, root_v: [H, L, Dh] root keys/values of this layer.
      root_mask: bool[L], valid root entries.
      ancestor_kv: [N, 2, H, Dh] token-major ancestor keys/values of this layer.
      ancestor_mask: bool[N], valid ancestors.

    Returns:
      y: [D] output token; token_kv: [2, H, Dh] this token's key and value.
    """
    u = self._attn_input(x_D)
    q, k, v = self.query(u), self.key(u), self.value(u)  # [H, Dh]
    scale = 1.0 / math.sqrt(self.config.head_dim)
    low = jnp.finfo(jnp.float32).min
    num_root = root_k.shape[-2]
    logits_root = jnp.einsum("hd,hld->hl", q, root_k.astype(q.dtype)).astype(jnp.float32)
    logits_root = jnp.where(root_mask, logits_root * scale, low)  # [H, L]
    anc_k = ancestor_kv[:, 0].astype(q.dtype)  # [N, H, Dh]
    # Zeroed where masked: 0 * (NaN garbage) would not be 0.
    anc_v = jnp.where(ancestor_mask[:, None, None], ancestor_kv[:, 1].astype(v.dtype), 0)
    logits_anc = jnp.einsum("hd,nhd->hn", q, anc_k).astype(jnp.float32)
    logits_anc = jnp.where(ancestor_mask, logits_anc * scale, low)  # [H, N]
    logit_self = jnp.einsum("hd,hd->h", q, k).astype(jnp.float32) * scale  # [H]
    logits = jnp.concatenate([logits_root, logits_anc, logit_self[:, None]], axis=-1)
    probs = _softmax_f32(logits).astype(v.dtype)
    mixed = (jnp.einsum("hl,hld->hd", probs[:, :num_root], root_v.astype(v.dtype))
             + jnp.einsum("hn,nhd->hd", probs[:, num_root:-1], anc_v)
             + probs[:, -1:] * v)  # [H, Dh]
    y = self._finish(x_D, self.out(mixed), deterministic=True)
    return y, jnp.stack([k, v], axis=0)
