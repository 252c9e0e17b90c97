"""The counter-based hash generator of `mbalchemy.prng` (statistical, fixed seeds).

Tolerances are what a correct generator passes with probability > 0.999.
"""

import numpy as np
import pytest
import scipy.stats
import jax
import jax.numpy as jnp

from mbalchemy import prng

N = 200_000


def test_key_words_typed_and_raw_keys():
  typed = jax.random.key(7)
  raw = jax.random.PRNGKey(7)
  np.testing.assert_array_equal(prng.key_words(typed), prng.key_words(raw))
  assert prng.key_words(typed).dtype == jnp.uint32
  batch = jax.random.split(typed, 5)
  assert prng.key_words(batch).shape == (5, 2)
  with pytest.raises(ValueError, match="expected"):
    prng.key_words(jnp.zeros((1,), jnp.uint32))


def test_uniforms_are_uniform_and_decorrelated():
  u = np.asarray(prng.uniforms(jax.random.key(0), (N,)), np.float64)
  assert u.min() >= 0.0 and u.max() < 1.0
  assert scipy.stats.kstest(u, "uniform").pvalue > 1e-3
  # Adjacent counters and the same counter under adjacent seeds are uncorrelated:
  # |corr| of N pairs is ~ N(0, 1/N); 4.5 / sqrt(N) is a 1e-5 false-alarm bound.
  bound = 4.5 / np.sqrt(N)
  assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < bound
  v = np.asarray(prng.uniforms(jax.random.fold_in(jax.random.key(0), 1), (N,)), np.float64)
  assert abs(np.corrcoef(u, v)[0, 1]) < bound
  # Pairs fill the unit square evenly (chi-square over a 16 x 16 grid).
  cells = (np.floor(u[0::2] * 16) * 16 + np.floor(u[1::2] * 16)).astype(int)
  counts = np.bincount(cells, minlength=256)
  assert scipy.stats.chisquare(counts).pvalue > 1e-3


def test_uniforms_deterministic_and_key_dependent():
  a = prng.uniforms(jax.random.key(3), (4, 5))
  np.testing.assert_array_equal(a, prng.uniforms(jax.random.key(3), (4, 5)))
  assert not np.array_equal(a, prng.uniforms(jax.random.key(4), (4, 5)))
  assert a.shape == (4, 5) and a.dtype == jnp.float32


def test_categorical_by_hand():
  logits = jnp.log(jnp.asarray([0.25, 0.0, 0.5, 0.25]))  # category 1 impossible
  u = jnp.asarray([0.0, 0.2499, 0.25, 0.7499, 0.75, 0.9999999, 1.0 - 2.0 ** -24])
  np.testing.assert_array_equal(prng.categorical(jnp.broadcast_to(logits, (7, 4)), u),
                                [0, 0, 2, 2, 3, 3, 3])
  # Trailing impossible categories: a u above the rounded mass gives the last possible one.
  tail = jnp.asarray([0.0, 0.0, -jnp.inf, -jnp.inf])
  assert int(prng.categorical(tail, jnp.float32(0.9999999))) == 1


def test_categorical_frequencies_match_probabilities():
  probs = np.asarray([0.5, 0.2, 0.0, 0.15, 0.1, 0.05])
  logits = jnp.log(jnp.asarray(probs, jnp.float32))
  u = prng.uniforms(jax.random.key(11), (N,))
  ids = np.asarray(prng.categorical(jnp.broadcast_to(logits, (N, 6)), u))
  counts = np.bincount(ids, minlength=6)
  assert counts[2] == 0
  keep = probs > 0
  assert scipy.stats.chisquare(counts[keep], N * probs[keep]).pvalue > 1e-3
