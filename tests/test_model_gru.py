"""The GRU: the hand-written backward of `gru_scan` against autodiff of a plain scan."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy.model.gru import GRULayer, gru_cell, gru_scan


def _plain_scan(h0, x_gates, w_h, b_h):
  def body(h, xg):
    h = gru_cell(h, xg, w_h, b_h)
    return h, h

  return jax.lax.scan(body, h0, x_gates)[1]


def _inputs(shape, hidden=8, seed=0):
  ks = jax.random.split(jax.random.key(seed), 6)
  h0 = jnp.tanh(jax.random.normal(ks[0], shape[1:] + (hidden,)))
  x_gates = tuple(jax.random.normal(k, shape + (hidden,)) for k in ks[1:4])
  w_h = jax.random.normal(ks[4], (hidden, 3 * hidden)) / np.sqrt(hidden)
  b_h = 0.1 * jax.random.normal(ks[5], (3 * hidden,))
  return h0, x_gates, w_h, b_h


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(5, 3), (7, 2, 3)])  # [T, ...]: extra batch axes as in the head
def test_gru_scan_matches_autodiff_of_plain_scan(shape):
  args = _inputs(shape)
  # A loss that weighs every step's state differently, so every cotangent is exercised.
  weights = jax.random.normal(jax.random.key(9), shape + (8,))
  loss = lambda f: lambda *a: jnp.sum(weights * f(*a))  # noqa: E731
  np.testing.assert_allclose(gru_scan(*args), _plain_scan(*args), rtol=1e-6, atol=1e-6)
  got = jax.jit(jax.grad(loss(gru_scan), argnums=(0, 1, 2, 3)))(*args)
  want = jax.grad(loss(_plain_scan), argnums=(0, 1, 2, 3))(*args)
  for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_gru_scan_gradient_numerically():
  """Finite differences (float64) on the custom VJP itself, in every argument."""
  with jax.enable_x64(True):
    args = jax.tree.map(lambda a: a.astype(jnp.float64), _inputs((4, 2), hidden=3, seed=1))
    jax.test_util.check_grads(gru_scan, args, order=1, modes=("rev",), atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_gru_layer_step_matches_full_sequence():
  layer = GRULayer(6)
  x = jax.random.normal(jax.random.key(0), (2, 5, 4))
  h0 = jnp.zeros((2, 6))
  params = layer.init(jax.random.key(1), x, h0)
  full = layer.apply(params, x, h0)
  h, steps = h0, []
  for t in range(5):
    h = layer.apply(params, x[:, t], h, method=GRULayer.step)
    steps.append(h)
  np.testing.assert_allclose(full, jnp.stack(steps, axis=1), rtol=1e-6, atol=1e-6)
