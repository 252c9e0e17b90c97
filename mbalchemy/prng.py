"""Cheap counter-based random numbers for the hot loops of search and sampling.

On CPU one threefry call costs about as much as a small model layer: at 64
searches in lockstep, drawing the 39 x K Gumbel vectors of `sample_next` with
`jax.random` took a third of an expansion. Inside the loops we therefore draw
from a counter-based hash seeded by the caller's key: the key is turned into
two uint32 seed words once (`key_words`, no threefry call), and every random
word is `hash_bits(seed, counter)` for a distinct counter. Categoricals are then
drawn by inverting the CDF with one uniform each (`categorical`), not with one
Gumbel per category.

The hash (two rounds of Wellons' lowbias32 mixer) is not a cryptographic
generator; it is a well-mixed hash whose outputs pass the statistical tests of
this repository (`tests/test_model_sampling.py`, `tests/test_prng.py`).
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

# Names the sampling scheme of `mbalchemy.model.sample_next` in sweep settings, so that
# results drawn another way (e.g. before this module, with threefry Gumbels) never mix.
SAMPLER = "hash-inverse-cdf"


def key_words(keys: chex.PRNGKey) -> chex.Array:
  """uint32 `[..., 2]`: two words of each key's data (threefry keys: all of it).

  Accepts typed keys (`jax.random.key`) and raw uint32 keys
  (`jax.random.PRNGKey`), batched or not.
  """
  if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
    keys = jax.random.key_data(keys)
  keys = jnp.asarray(keys)
  if keys.ndim < 1 or keys.shape[-1] < 2:
    raise ValueError(f"key_words: key data has shape {keys.shape}; expected [..., >= 2] words.")
  return keys[..., :2].astype(jnp.uint32)


def hash_bits(seed: chex.Array, counter: chex.Array) -> chex.Array:
  """uint32 pseudo-random words from a uint32 `[2]` seed and int counters.

  Distinct counters give independent-looking words; the same (seed, counter)
  always gives the same word.

  Args:
    seed: uint32 `[2]`.
    counter: int `[...]`.

  Returns:
    uint32 `[...]`, same shape as `counter`.
  """
  def mix(x):
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)

  c = jnp.asarray(counter).astype(jnp.uint32) * jnp.uint32(0x9E3779B9)
  return mix(seed[0] ^ mix(seed[1] ^ c))


def bits_to_uniform(bits: chex.Array) -> chex.Array:
  """float32 uniforms in [0, 1) from uint32 words (24 high bits)."""
  return (bits >> 8).astype(jnp.float32) * jnp.float32(2.0 ** -24)


def uniforms(key: chex.PRNGKey, shape: tuple[int, ...]) -> chex.Array:
  """float32 `shape` uniforms in [0, 1) from one (unbatched) key, by `hash_bits`."""
  counters = jnp.reshape(jnp.arange(math.prod(shape), dtype=jnp.uint32), shape)
  return bits_to_uniform(hash_bits(key_words(key), counters))


def categorical(logits: chex.Array, u: chex.Array) -> chex.Array:
  """Inverse-CDF draw from softmax(`logits`) over the last axis; int32 `[...]`.

  Category k is drawn iff cdf(k - 1) <= u < cdf(k), so a category of
  probability 0 (logit -inf) is never drawn; a u at or above the rounded total
  mass gives the last category of non-zero probability.

  Args:
    logits: float `[..., V]`, at least one finite entry per row.
    u: float `[...]` uniforms in [0, 1).
  """
  probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
  cdf = jnp.cumsum(probs, axis=-1)
  drawn = jnp.sum(cdf <= u[..., None], axis=-1)
  num = logits.shape[-1]
  last = num - 1 - jnp.argmax(jnp.flip(probs > 0, axis=-1), axis=-1)
  return jnp.minimum(drawn, last).astype(jnp.int32)
