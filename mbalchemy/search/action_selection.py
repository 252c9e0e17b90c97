"""Small pure functions of Algorithm 1: scores, tie-breaking, merging, policy.

All functions are unbatched (one node) and jittable.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp


def selection_scores(visits: chex.Array, values: chex.Array, c1: float,
                     c2: float, legal: chex.Array | None = None,
                     prior: chex.Array | None = None) -> chex.Array:
  """Algorithm 1's selection score of every action at one decision node.

    score(a) = Q(a) + (1/|A|) * sqrt(sum_b N(b)) / (1 + N(a))
                      * (C1 + log((C2 + 1 + sum_b N(b)) / C2)).

  The uniform prior is the 1/|A|; actions never tried have Q = 0 (zero value
  prior), so at a fresh node (all N = 0) every score is 0 and all tie.

  With a `legal` mask the uniform prior is over the legal actions (1/|legal|)
  and illegal actions score -inf, so they are never selected. A `prior`
  P(a) replaces the uniform one (PUCT's place for it); P = 1/|legal| on the
  legal actions gives the same scores.

  Args:
    visits: N(a), int or float `[A]`.
    values: Q(a), float `[A]`.
    c1: C1.
    c2: C2 (> 0).
    legal: optional bool `[A]`, at least one True (None: all legal).
    prior: optional float `[A]`, the prior P(a) (None: uniform over `legal`).

  Returns:
    float32 `[A]` scores.
  """
  chex.assert_rank([visits, values], 1)
  chex.assert_equal_shape([visits, values])
  n = visits.astype(jnp.float32)
  total = jnp.sum(n)
  exploration = (jnp.sqrt(total) / (1.0 + n)
                 * (c1 + jnp.log((c2 + 1.0 + total) / c2)))
  if prior is not None:
    chex.assert_equal_shape([visits, prior])
    scores = values.astype(jnp.float32) + exploration * prior.astype(jnp.float32)
    return scores if legal is None else jnp.where(legal, scores, -jnp.inf)
  if legal is None:
    return values.astype(jnp.float32) + exploration / n.shape[0]
  chex.assert_equal_shape([visits, legal])
  num_legal = jnp.maximum(jnp.sum(legal), 1).astype(jnp.float32)
  scores = values.astype(jnp.float32) + exploration / num_legal
  return jnp.where(legal, scores, -jnp.inf)


def normalize_values(visits: chex.Array, values: chex.Array, value_min: chex.Array,
                     value_max: chex.Array) -> chex.Array:
  """MuZero's min-max Q normalisation at one node (Schrittwieser et al. 2020).

  Visited actions get (Q - min) / (max - min) with the range of all Q values
  backed up in the tree so far (Q unchanged while max <= min); unvisited
  actions get 0, the bottom of the normalised range.

  Args:
    visits: N(a) `[A]`.
    values: Q(a) `[A]`.
    value_min: float32 [] smallest Q in the tree (+inf if none).
    value_max: float32 [] largest Q in the tree (-inf if none).

  Returns:
    float32 `[A]`.
  """
  chex.assert_rank([visits, values], 1)
  spread = value_max - value_min
  has_range = spread > 0
  scaled = jnp.where(has_range, (values - value_min) / jnp.where(has_range, spread, 1.0),
                     values)
  return jnp.where(visits > 0, scaled, 0.0).astype(jnp.float32)


def argmax_random_tie(scores: chex.Array, tie_bits: chex.Array) -> chex.Array:
  """Index of a maximum of `scores` `[A]`, uniform among exact ties; int32 [].

  Among the maximal entries, the one with the largest random priority
  `tie_bits` wins; with i.i.d. uniform priorities every tied index is equally
  likely (exact up to collisions of 31-bit priorities, which are resolved
  towards the lowest index).

  Args:
    scores: float `[A]`.
    tie_bits: uint32 `[A]` random words (e.g. `jax.random.bits(key, (A,))`).
  """
  chex.assert_rank([scores, tie_bits], 1)
  priority = (tie_bits >> 1).astype(jnp.int32)  # Non-negative.
  priority = jnp.where(scores == jnp.max(scores), priority, -1)
  return jnp.argmax(priority).astype(jnp.int32)


def select_action(visits: chex.Array, values: chex.Array, tie_bits: chex.Array,
                  c1: float, c2: float, legal: chex.Array | None = None,
                  prior: chex.Array | None = None) -> chex.Array:
  """a* = argmax of `selection_scores`, ties uniformly at random; int32 [].

  Args:
    visits: N(a) `[A]`.
    values: Q(a) `[A]`.
    tie_bits: uint32 `[A]` random words (see `argmax_random_tie`).
    c1: C1.
    c2: C2.
    legal: optional bool `[A]` mask of selectable actions.
    prior: optional float `[A]` prior (see `selection_scores`).
  """
  return argmax_random_tie(selection_scores(visits, values, c1, c2, legal, prior), tie_bits)


def sample_weighted(weights: chex.Array, u: chex.Array) -> chex.Array:
  """Index k drawn with probability weights[k] / sum(weights); int32 [].

  Inverse-CDF sampling: the number of k with cumsum(weights)[k] <= u * sum,
  written with a [K, K] mask (no cumsum op) since K is small.

  Args:
    weights: non-negative int or float `[K]`, not all zero.
    u: float32 [] uniform in [0, 1).
  """
  chex.assert_rank(weights, 1)
  w = weights.astype(jnp.float32)
  num = w.shape[0]
  lower = jnp.arange(num)[None, :] <= jnp.arange(num)[:, None]  # [k, i]: i <= k.
  cdf = jnp.sum(jnp.where(lower, w[None, :], 0.0), axis=1)
  k = jnp.sum(cdf <= u * cdf[-1])
  # Guard float rounding as u -> 1: never past the last positive weight.
  last = num - 1 - jnp.argmax((w > 0)[::-1])
  return jnp.minimum(k, last).astype(jnp.int32)


def merge_weights(merge_keys: Any, rewards: chex.Array) -> chex.Array:
  """Merges identical samples: the count of each first occurrence.

  Samples j and k are identical iff every leaf of `merge_keys` is equal at j
  and k (all trailing entries) and rewards[j] == rewards[k]. The first sample
  of each group gets the group's size, the others 0, so the weights always sum
  to K and the weighted mean of anything equals the plain mean over samples.

  Args:
    merge_keys: pytree with leaves `[K, ...]` (any dtype, compared exactly).
    rewards: float `[K]`.

  Returns:
    int32 `[K]` weights.
  """
  chex.assert_rank(rewards, 1)
  num = rewards.shape[0]
  same = rewards[:, None] == rewards[None, :]
  for leaf in jax.tree.leaves(merge_keys):
    flat = jnp.reshape(leaf, (num, -1))
    same &= jnp.all(flat[:, None, :] == flat[None, :, :], axis=-1)
  earlier = jnp.tril(jnp.ones((num, num), bool), k=-1)  # earlier[k, j]: j < k.
  is_first = ~jnp.any(same & earlier, axis=1)
  return jnp.where(is_first, jnp.sum(same, axis=1), 0).astype(jnp.int32)


def root_action_probs(visits: chex.Array, temperature: float,
                      legal: chex.Array | None = None) -> chex.Array:
  """Action probabilities N(a)^(1/T) / sum_b N(b)^(1/T) at the root.

  T = 0 gives the uniform distribution over the most visited actions (argmax
  with random ties). If no action was visited, the result is uniform (over the
  `legal` actions if a mask is given).

  Args:
    visits: root visit counts `[A]`.
    temperature: static float T >= 0.
    legal: optional bool `[A]`, at least one True.

  Returns:
    float32 `[A]`, summing to 1.
  """
  chex.assert_rank(visits, 1)
  n = visits.astype(jnp.float32)
  if temperature == 0.0:
    weights = (n == jnp.max(n)).astype(jnp.float32)
  else:
    # In log space: N^(1/T) overflows float32 for N ~ 1e4 and T ~ 0.5.
    log_n = jnp.where(n > 0, jnp.log(jnp.where(n > 0, n, 1.0)), -jnp.inf)
    logits = log_n / temperature
    weights = jnp.where(n > 0, jnp.exp(logits - jnp.max(logits)), 0.0)
  total = jnp.sum(weights)
  if legal is None:
    uniform = jnp.full_like(n, 1.0 / n.shape[0])
  else:
    uniform = legal.astype(jnp.float32) / jnp.maximum(jnp.sum(legal), 1)
  return jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), uniform)


def best_value_probs(visits: chex.Array, values: chex.Array,
                     legal: chex.Array | None = None) -> chex.Array:
  """Uniform over the visited root actions of highest Q (`SearchConfig.played_action="value"`,
  the played action for a Bellman backup, whose visits do not rank the actions by value);
  uniform over the `legal` ones if none was visited."""
  visited = visits > 0
  best = visited & (values == jnp.max(jnp.where(visited, values, -jnp.inf)))
  fallback = jnp.ones_like(visited) if legal is None else legal
  weights = jnp.where(jnp.any(visited), best, fallback).astype(jnp.float32)
  return weights / jnp.maximum(jnp.sum(weights), 1.0)
