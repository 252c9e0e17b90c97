"""Prediction heads: reward MLP and the autoregressive observation head.

Observation head (paper Fig. 3 and 6): h = ReLU(Dense_512(e_t)); the logits of
dimension i of o_{t+1} are

    logits_i = linear_i(h) + readout_i(s_i)        (obs_head = "gru+linear")
    logits_i = linear_i(h)                         (obs_head = "linear")
    logits_i = readout_i(s_i)                      (obs_head = "gru")

where linear_i is the i-th block of a dense layer h -> [39, V], readout_i is a
per-dimension dense layer [H_gru] -> [V], and s_i is the state of a GRU that
walks the dimensions in index order:

    s_{-1} = tanh(Dense_{H_gru}(h))                 (h enters only here)
    s_i    = GRU(s_{i-1}, x_i),  x_0 = <start>,  x_i = onehot(o_{t+1}[i-1])

The GRU input x_i is the one-hot of the (dimension, value) pair of the true
previous dimension (teacher forcing), i.e. a row of a table indexed by global
ids; dimension 0 gets a dedicated start row. So logits_i depend on o_{t+1}[:i]
only. Impossible categories (padding beyond a dimension's vocabulary) get -inf.

Two optional inputs, not in the paper, come from the world model's conditioning
(`conditioning`): `extra`, rows added to the GRU input of each dimension (the copy-and-edit
head's: what o_{t+1} starts from and where it can change), and `indicators`, a table the GRU
input of each stone's indicator dimension reads at the features just drawn for that stone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

from mbalchemy import prng
from mbalchemy.model import encoding as enc
from mbalchemy.model.config import ModelConfig
from mbalchemy.model.gru import gru_cell, gru_scan, split_gates
from mbalchemy.env import constants as C
from mbalchemy.model import conditioning
from mbalchemy.model import memory as memory_lib

START_ID = enc.OBS_VOCAB_TOTAL  # Global id of the GRU's start input (row 165).
_LOGIT_MASK = np.asarray(enc.OBS_VOCAB_MASK)  # [39, V] (numpy: no backend at import)


def mask_logits(logits: jax.Array) -> jax.Array:
  """Sets the padded categories of [..., 39, V] logits to -inf."""
  return jnp.where(_LOGIT_MASK, logits, -jnp.inf)


class RewardHead(nn.Module):
  """e_t [..., E] -> reward logits float32[..., 5] (one hidden ReLU layer)."""

  config: ModelConfig

  @nn.compact
  def __call__(self, e: jax.Array) -> jax.Array:
    dtype = jnp.dtype(self.config.dtype)
    h = nn.relu(nn.Dense(self.config.head_mlp_dim, dtype=dtype, name="hidden")(e))
    return nn.Dense(enc.NUM_REWARDS, dtype=dtype, name="logits")(h).astype(jnp.float32)


_INDICATOR_DIMS = np.eye(enc.OBS_DIM, dtype=np.float32)[
    [C.STONE_FEATURES * s + 3 for s in range(C.NUM_STONES)]]  # [3, 39]


class ObsHead(nn.Module):
  """e_t -> logits of the 39 dimensions of o_{t+1}; teacher-forced or sampled."""

  config: ModelConfig

  def setup(self):
    c = self.config
    dtype = jnp.dtype(c.dtype)
    self.use_linear = c.obs_head in ("gru+linear", "linear")
    self.use_gru = c.obs_head in ("gru+linear", "gru")
    self.hidden = nn.Dense(c.head_mlp_dim, dtype=dtype, name="hidden")
    if self.use_linear:
      self.linear = nn.DenseGeneral((enc.OBS_DIM, enc.MAX_VOCAB), dtype=dtype, name="linear")
    if self.use_gru:
      g = c.gru_hidden
      self.init_state = nn.Dense(g, dtype=dtype, name="init_state")
      # One-hot input times the GRU input kernel == a row of this table (+ b_i).
      self.gru_input = self.param("gru_input", nn.initializers.normal(g ** -0.5),
                                  (START_ID + 1, 3 * g))
      self.gru_w_h = self.param("gru_w_h", nn.initializers.orthogonal(), (g, 3 * g))
      self.gru_b_h = self.param("gru_b_h", nn.initializers.zeros, (3 * g,))
      self.readout_w = self.param("readout_w", nn.initializers.lecun_normal(batch_axis=(0,)),
                                  (enc.OBS_DIM, g, enc.MAX_VOCAB))
      self.readout_b = self.param("readout_b", nn.initializers.zeros,
                                  (enc.OBS_DIM, enc.MAX_VOCAB))
    if conditioning.head_reads_indicators(c):
      # GRU input of stone s's indicator dim from the indicator recorded for the features
      # just drawn for that stone (a lookup in `memory.indicator_table`).
      self.indicator_w = self.param("indicator_w", nn.initializers.normal(0.1),
                                    (C.NUM_STONES, memory_lib.INDICATOR_IDS, 3 * g))

  def _base(self, e):
    """h [..., 512], direct logits [..., 39, V] (zeros without the linear part), s_{-1}."""
    h = nn.relu(self.hidden(e))
    base = (self.linear(h).astype(jnp.float32) if self.use_linear
            else jnp.zeros(h.shape[:-1] + (enc.OBS_DIM, enc.MAX_VOCAB), jnp.float32))
    s0 = jnp.tanh(self.init_state(h)).astype(jnp.float32) if self.use_gru else None
    return base, s0

  def __call__(self, e: jax.Array, next_obs_ids: jax.Array, extra=None,
               indicators=None) -> jax.Array:
    """Teacher-forced logits.

    Args:
      e: [..., E] encodings e_t.
      next_obs_ids: int[..., 39] true ids of o_{t+1} (only dims < i reach dim i).
      extra: optional float32[..., 39, 3 G] added to the GRU inputs (`conditioning.CopyEditInputs`).
      indicators: optional [..., 27, 4] indicator table (`memory.indicator_table`): the GRU
        input of stone s's indicator dim then also reads the indicator recorded for the
        features of stone s in o_{t+1} (dims before it, as teacher forcing allows).

    Returns:
      float32[..., 39, V] logits, -inf on padded categories. An invalid id in
      next_obs_ids makes the logits of the following dimensions NaN.
    """
    base, s0 = self._base(e)
    if not self.use_gru:
      return mask_logits(base)
    valid = enc.obs_ids_valid(next_obs_ids)[..., :-1]  # [..., 38]
    start = jnp.zeros(valid.shape[:-1] + (1,), jnp.int32)
    # Local id of the previous dimension (dimension 0: slot 0 of the start row).
    prev = jnp.concatenate([start, jnp.where(valid, next_obs_ids[..., :-1], 0)], axis=-1)
    poison = jnp.concatenate([jnp.zeros(start.shape, jnp.float32),
                              jnp.where(valid, 0.0, jnp.nan)], axis=-1)
    # One one-hot contraction per gate with the per-dimension table: equal to
    # gru_input[global id of prev], but its gradient is dense (a gather over [..., 39]
    # indices back-propagates as a slow scatter). Dimension-major [39, ..., G] for the scan.
    onehot = jax.nn.one_hot(prev, enc.MAX_VOCAB, dtype=self.gru_input.dtype)
    poison = jnp.moveaxis(poison, -1, 0)[..., None]  # [39, ..., 1]
    x_gates = tuple(jnp.einsum("...dv,dvg->d...g", onehot, t) + poison
                    for t in split_gates(self._input_table()))  # 3 x [39, ..., G]
    if extra is not None:
      extra = extra.astype(x_gates[0].dtype)
      if indicators is not None:
        seen = jnp.einsum("...sk,...ki->...si", memory_lib.stone_keys(
            jax.nn.one_hot(next_obs_ids, enc.MAX_VOCAB, dtype=extra.dtype)), indicators)
        extra = extra + jnp.einsum("...si,sig,sd->...dg", seen, self.indicator_w,
                                   jnp.asarray(_INDICATOR_DIMS))
      x_gates = tuple(x + jnp.moveaxis(xe, -2, 0) for x, xe in zip(x_gates, split_gates(extra)))
    states = gru_scan(s0, x_gates, self.gru_w_h, self.gru_b_h)  # [39, ..., G]
    gru_logits = jnp.einsum("d...g,dgv->...dv", states, self.readout_w) + self.readout_b
    return mask_logits(base + gru_logits)

  def _input_table(self) -> jax.Array:
    """GRU input rows per (dimension, local id of the previous dimension): [39, V, 3G].

    Row [i, v] = gru_input[global id of value v of dimension i - 1]; dimension 0
    reads the start row at v = 0 (the only slot it uses). Slots beyond a
    dimension's vocabulary hold unrelated rows, never read: such ids are never
    drawn, and invalid teacher-forcing ids poison the logits instead.
    """
    rows = jnp.minimum(jnp.asarray(enc.OBS_OFFSETS)[:-1, None] + jnp.arange(enc.MAX_VOCAB),
                       START_ID - 1)  # [38, V]
    start_rows = jnp.where(jnp.arange(enc.MAX_VOCAB)[:, None] == 0, self.gru_input[START_ID], 0.0)
    return jnp.concatenate([start_rows[None], self.gru_input[rows]], axis=0)

  def sample(self, e: jax.Array, u: jax.Array, extra=None, indicators=None) -> jax.Array:
    """Samples o_{t+1} ids autoregressively over the dimensions, from given uniforms.

    Args:
      e: [E] one encoding e_t.
      u: float32 [K, 39] uniforms in [0, 1); dimension i of sample k is the
        inverse-CDF draw (`mbalchemy.prng.categorical`) of u[k, i].
      extra: optional float32[39, 3 G] added to the GRU inputs (`conditioning.CopyEditInputs`).
      indicators: optional [27, 4] indicator table, read as in `__call__` from the features
        drawn for the stone.

    Returns:
      int32[K, 39] ids, dimension i drawn from softmax(logits_i | sampled dims < i).
    """
    base, s0 = self._base(e)  # [39, V], [G]
    base = mask_logits(base)
    u = jnp.moveaxis(u, -1, 0)  # [39, K]
    if not self.use_gru:
      return prng.categorical(jnp.broadcast_to(base[:, None], u.shape + base.shape[-1:]), u).T
    table, w_h, b_h = self._input_table(), self.gru_w_h, self.gru_b_h

    if extra is None:
      extra = jnp.zeros((enc.OBS_DIM, table.shape[-1]), table.dtype)
    # The GRU inputs of the copy-and-edit head, split into the three gates before the loop:
    # XLA CPU emits a loop fusion that reads a dynamic slice of the scanned array *and* a
    # slice of its last axis (the gate split) as scalar code, ~10x slower than either alone
    # (the GRU update of B 64 searches' K = 3 draws: 126 us a step against 12 us, 2026-12-25).
    extra_gates = split_gates(extra.astype(table.dtype))  # 3 x [39, G]
    # Per dim: the indicator input's weights [4, 3G] (zeros except at the stones' indicator
    # dims), read from the last three drawn ids (the stone's features).
    ind_w = (jnp.einsum("sig,sd->dig", self.indicator_w, jnp.asarray(_INDICATOR_DIMS))
             if indicators is not None else jnp.zeros((enc.OBS_DIM, 1, table.shape[-1])))

    def body(carry, xs):
      s, last3 = carry  # [K, G], int32[K, 3] local ids of the previous three dimensions
      u_d, base_d, rw_d, rb_d, table_d, extra_d, ind_w_d, is_indicator_d = xs
      prev = last3[:, 2]
      # A one-hot product, not table_d[prev]: XLA CPU gathers are slow inside loops.
      # One [K, V] x [V, 3G] product (K rows are few; the split is cheap at this size).
      x_gates = tuple(x + x_extra for x, x_extra in zip(
          split_gates(jax.nn.one_hot(prev, enc.MAX_VOCAB, dtype=table_d.dtype) @ table_d),
          extra_d))
      if indicators is not None:

        def add_indicator(x_gates):
          f = jax.nn.one_hot(last3, memory_lib.FEATURE_IDS, dtype=table_d.dtype)  # [K, 3, 3]
          key = jnp.einsum("ka,kb,kc->kabc", f[:, 0], f[:, 1], f[:, 2]).reshape(
              (-1, memory_lib.NUM_KEYS))
          # The row of the stone's key, as a one-hot sum (exact): under the search's vmap a
          # product with the per-search table is a batched dot, slower at [K, 27, 4].
          seen = jnp.sum(key[:, :, None] * indicators.astype(table_d.dtype)[None], axis=1)
          return tuple(x + i for x, i in zip(x_gates, split_gates(seen @ ind_w_d)))

        # Only the 3 indicator dims read it (elsewhere ind_w_d is zero). The dim's flag is
        # not batched, so under vmap this stays a branch, not a select of both.
        x_gates = jax.lax.cond(is_indicator_d, add_indicator, lambda x_gates: x_gates, x_gates)
      s = gru_cell(s, x_gates, w_h, b_h)
      ids = prng.categorical(base_d + s @ rw_d + rb_d, u_d)  # [K]
      return (s, jnp.concatenate([last3[:, 1:], ids[:, None]], axis=1)), ids

    num_samples = u.shape[1]
    carry0 = (jnp.broadcast_to(s0, (num_samples,) + s0.shape),
              jnp.zeros((num_samples, 3), jnp.int32))
    xs = (u, base, self.readout_w, self.readout_b, table, extra_gates, ind_w.astype(table.dtype),
          jnp.asarray(_INDICATOR_DIMS.any(axis=0)))
    _, ids = jax.lax.scan(body, carry0, xs)  # [39, K]
    return ids.T
