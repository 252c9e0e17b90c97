"""The hash-mask Dropout: rate, scaling, determinism, independence of calls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbalchemy.model.layers import Dropout


def _apply(rate, x, seed=0, deterministic=False):
  return Dropout(rate).apply({}, x, deterministic, rngs={"dropout": jax.random.key(seed)})


def test_deterministic_and_zero_rate_are_identity():
  x = jax.random.normal(jax.random.key(0), (4, 5))
  np.testing.assert_array_equal(_apply(0.3, x, deterministic=True), x)
  np.testing.assert_array_equal(_apply(0.0, x), x)


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_drop_fraction_and_scaling(rate):
  n = 200_000
  y = np.asarray(_apply(rate, jnp.ones((n,))))
  dropped = y == 0.0
  # Binomial: 5 standard deviations.
  assert abs(dropped.mean() - rate) < 5 * np.sqrt(rate * (1 - rate) / n)
  np.testing.assert_allclose(y[~dropped], 1.0 / (1.0 - rate), rtol=1e-6)
  # Neighbouring elements are not correlated (counters are consecutive).
  d = dropped.astype(float)
  corr = np.corrcoef(d[:-1], d[1:])[0, 1]
  assert abs(corr) < 5 / np.sqrt(n)


def test_masks_depend_on_the_key_and_repeat_for_the_same_key():
  x = jnp.ones((1000,))
  a, b, c = _apply(0.5, x, seed=1), _apply(0.5, x, seed=1), _apply(0.5, x, seed=2)
  np.testing.assert_array_equal(a, b)
  assert (np.asarray(a) != np.asarray(c)).mean() > 0.4
  np.testing.assert_array_equal(jax.jit(lambda v: _apply(0.5, v, seed=1))(x), a)


def test_two_calls_in_one_module_draw_different_masks():
  class Twice(Dropout):
    def __call__(self, x, deterministic):
      return super().__call__(x, deterministic), super().__call__(x, deterministic)

  a, b = Twice(0.5).apply({}, jnp.ones((1000,)), False, rngs={"dropout": jax.random.key(0)})
  assert (np.asarray(a) != np.asarray(b)).mean() > 0.4


def test_bad_rate_is_an_error():
  with pytest.raises(ValueError, match="rate 1.0"):
    _apply(1.0, jnp.ones(3))
