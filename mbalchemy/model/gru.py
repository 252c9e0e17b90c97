"""The GRU: a pure cell, a scan over a sequence with a hand-written backward, a layer.

Gates are ordered r, z, n (the formulation of PyTorch and Flax):

    r = s(xr + h W_hr + b_hr),  z = s(xz + h W_hz + b_hz),
    n = tanh(xn + r * (h W_hn + b_hn)),  h' = (1 - z) * n + z * h,

where (xr, xz, xn) = x W_i + b_i are precomputed input projections, so callers
can project a whole sequence at once or read them from a table (the
observation head's teacher-forced inputs are one-hot rows).

Two choices make this fast on XLA CPU, where the observation head's GRU (39
steps over every token of the batch) was the largest part of the training step:

* the three gates stay separate [..., H] arrays: fused elementwise loops that
  read column blocks of one [..., 3H] array ran ~4x slower;
* `gru_scan` has a custom VJP: the forward loop saves only the states, the
  backward recomputes every step's gates at once outside its loop, its loop
  carries dL/dh and emits only that, and the weight gradients are one
  contraction over all steps afterwards (each extra per-step output of a
  loop costs a full pass over a [T, N, H] buffer).

Measured on the paper-size head (N = 50,000 tokens, H = 32, 2 CPU cores; BUILD.md):
forward 1.35 s -> 0.38 s, forward + backward 3.3 s -> 2.0 s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn


def split_gates(w: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """[..., 3H] -> the r, z, n blocks, each [..., H]."""
  hid = w.shape[-1] // 3
  return w[..., :hid], w[..., hid:2 * hid], w[..., 2 * hid:]


def _gates(h, x_gates, w_h, b_h):
  """(r, z, n, hn) of one step; hn = h W_hn + b_hn (kept for the backward)."""
  xr, xz, xn = x_gates
  (w_r, w_z, w_n), (b_r, b_z, b_n) = split_gates(w_h), split_gates(b_h)
  r = jax.nn.sigmoid(xr + jnp.dot(h, w_r) + b_r)
  z = jax.nn.sigmoid(xz + jnp.dot(h, w_z) + b_z)
  hn = jnp.dot(h, w_n) + b_n
  return r, z, jnp.tanh(xn + r * hn), hn


def gru_cell(h: jax.Array, x_gates, w_h: jax.Array, b_h: jax.Array) -> jax.Array:
  """One GRU update.

  Args:
    h: [..., H] previous state.
    x_gates: (xr, xz, xn), each [..., H]: input projections of the three gates.
    w_h: [H, 3H] recurrent kernel.
    b_h: [3H] recurrent bias.

  Returns:
    [..., H] new state.
  """
  x_gates = tuple(x.astype(h.dtype) for x in x_gates)
  r, z, n, _ = _gates(h, x_gates, w_h.astype(h.dtype), b_h.astype(h.dtype))
  return (1.0 - z) * n + z * h


def gru_scan(h0: jax.Array, x_gates, w_h: jax.Array, b_h: jax.Array) -> jax.Array:
  """The GRU over the leading axis of its inputs.

  Args:
    h0: [..., H] initial state.
    x_gates: (xr, xz, xn), each [T, ..., H].
    w_h: [H, 3H]; b_h: [3H] (all cast to h0's dtype).

  Returns:
    [T, ..., H]: the state after each step (equal to scanning `gru_cell`).
  """
  cast = lambda a: a.astype(h0.dtype)  # noqa: E731
  return _gru_scan(h0, tuple(map(cast, x_gates)), cast(w_h), cast(b_h))


@jax.custom_vjp
def _gru_scan(h0, x_gates, w_h, b_h):
  return _scan_fwd(h0, x_gates, w_h, b_h)[0]


def _scan_fwd(h0, x_gates, w_h, b_h):
  def body(h, xg):
    r, z, n, _ = _gates(h, xg, w_h, b_h)
    h_new = (1.0 - z) * n + z * h
    return h_new, h_new

  _, hs = jax.lax.scan(body, h0, x_gates)
  return hs, (h0, hs, x_gates, w_h, b_h)


def _scan_bwd(res, g_hs):
  h0, hs, x_gates, w_h, b_h = res
  h_prev = jnp.concatenate([h0[None], hs[:-1]], axis=0)  # [T, ..., H]
  # Every step's gates at once (no loop): the states are known.
  r, z, n, hn = _gates(h_prev, x_gates, w_h, b_h)
  w_r, w_z, w_n = split_gates(w_h)

  def pre_activations(dh, hp, r, z, n, hn):
    """Gradients of the gate pre-activations given dL/dh' (elementwise)."""
    da_n = dh * (1.0 - z) * (1.0 - n * n)  # = dL/dxn
    da_z = dh * (hp - n) * z * (1.0 - z)
    da_r = da_n * hn * r * (1.0 - r)
    return da_r, da_z, da_n, da_n * r  # the last: dL/d(h W_hn + b_hn)

  def body(dh_next, xs):
    g, hp, r, z, n, hn = xs
    dh = dh_next + g  # dL/dh' of this step
    da_r, da_z, _, dhn = pre_activations(dh, hp, r, z, n, hn)
    dhp = dh * z + jnp.dot(da_r, w_r.T) + jnp.dot(da_z, w_z.T) + jnp.dot(dhn, w_n.T)
    return dhp, dh

  # The loop emits only dL/dh' per step; the rest is recomputed outside it.
  dh0, dh = jax.lax.scan(body, jnp.zeros_like(h0), (g_hs, h_prev, r, z, n, hn), reverse=True)
  da_r, da_z, da_n, dhn = pre_activations(dh, h_prev, r, z, n, hn)
  hid = h0.shape[-1]
  flat = lambda a: a.reshape(-1, hid)  # noqa: E731
  hp = flat(h_prev)
  dw = jnp.concatenate([hp.T @ flat(d) for d in (da_r, da_z, dhn)], axis=1)
  db = jnp.concatenate([flat(d).sum(0) for d in (da_r, da_z, dhn)])
  return dh0, (da_r, da_z, da_n), dw.astype(w_h.dtype), db.astype(b_h.dtype)


_gru_scan.defvjp(_scan_fwd, _scan_bwd)


class GateDense(nn.Module):
  """Dense x -> [3H] with `nn.Dense`'s parameters (`kernel` [I, 3H], `bias` [3H]),
  returned as the three gate blocks (r, z, n), each [..., H]."""

  features: int

  @nn.compact
  def __call__(self, x: jax.Array):
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.features,))
    return tuple(jnp.dot(x, k) + b for k, b in zip(split_gates(kernel), split_gates(bias)))


class GRULayer(nn.Module):
  """A GRU over the time axis, with its cell exposed for single steps."""

  hidden: int

  def setup(self):
    h = self.hidden
    self.w_i = GateDense(3 * h, name="input")  # x -> 3 x [H] (kernel and bias b_i).
    self.w_h = self.param("w_h", nn.initializers.orthogonal(), (h, 3 * h))
    self.b_h = self.param("b_h", nn.initializers.zeros, (3 * h,))

  def __call__(self, x_BxTxI: jax.Array, h0_BxH: jax.Array) -> jax.Array:
    """Runs over T. Returns [B, T, H], the state after each input."""
    x_gates = tuple(jnp.swapaxes(x, 0, 1) for x in self.w_i(x_BxTxI))  # 3 x [T, B, H]
    hs = gru_scan(h0_BxH, x_gates, self.w_h, self.b_h)
    return jnp.swapaxes(hs, 0, 1)

  def step(self, x_I: jax.Array, h: jax.Array) -> jax.Array:
    """One step: x [..., I], h [..., H] -> new h [..., H]."""
    return gru_cell(h, self.w_i(x_I), self.w_h, self.b_h)
