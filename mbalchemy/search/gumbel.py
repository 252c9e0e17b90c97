"""A Gumbel root: Gumbel-top-k sampling and sequential halving over the root actions.

Danihelka et al. 2022 ("Policy improvement by planning with Gumbel") replace the root's
exploration bonus and its visit-count policy by a schedule that is designed for small budgets:

1. draw g(a) ~ Gumbel(0) for every legal root action and keep the m actions with the largest
   g(a) + logits(a) (here the prior is uniform, so the logits are 0 and the top m by g);
2. split the budget of E expansions into ceil(log2 m) rounds; in each round every action still
   considered gets the same number of visits, and the better half (by g(a) + sigma(q(a)))
   goes on to the next round;
3. play the action with the largest g(a) + sigma(q(a)) among those visited most.

sigma(q) = (c_visit + max_b N(b)) * c_scale * q with q the min-max normalised Q. Below the
root the search keeps Algorithm 1's selection. With a uniform prior, step 3 is a sample from
the softmax of sigma(q) restricted to the surviving actions (the Gumbel-max trick), so the
played action keeps the exploration that the paper gets from its temperature T.

The schedule is `considered_visits`: at expansion i, the root selects, among the considered
actions whose visit count equals `considered_visits(m, E)[i]`, the one with the largest
g + sigma(q). Everything is static-shaped: one table row per possible m.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np


def considered_visits(num_considered: int, num_expansions: int) -> tuple[int, ...]:
  """The visit count that the root action selected at each expansion must have (length E).

  Sequential halving over m actions: rounds of ceil(log2 m); a round with k actions left gives
  each max(1, E // (ceil(log2 m) k)) visits, then k halves (never below 2). m <= 1: 0, 1, 2...
  """
  if num_considered <= 1:
    return tuple(range(num_expansions))
  rounds = math.ceil(math.log2(num_considered))
  out, level, k = [], 0, num_considered
  while len(out) < num_expansions:
    for _ in range(max(1, num_expansions // (rounds * k))):
      out.extend([level] * k)
      level += 1
    k = max(2, k // 2)
  return tuple(out[:num_expansions])


@functools.lru_cache(maxsize=None)
def visit_table(max_considered: int, num_expansions: int) -> np.ndarray:
  """int32 [max_considered + 1, E]: row m is `considered_visits(m, E)`."""
  return np.array([considered_visits(m, num_expansions) for m in range(max_considered + 1)],
                  np.int32)


def sigma(visits: chex.Array, normalized_q: chex.Array, c_visit: float, c_scale: float):
  """The monotone transform of the normalised Q values: (c_visit + max N) c_scale q."""
  return (c_visit + jnp.max(visits).astype(jnp.float32)) * c_scale * normalized_q


def considered(gumbel: chex.Array, legal: chex.Array, max_considered: int):
  """(bool [A] the m = min(max_considered, |legal|) legal actions of largest g, m)."""
  scores = jnp.where(legal, gumbel, -jnp.inf)
  rank = jnp.argsort(jnp.argsort(-scores))  # 0 for the largest.
  m = jnp.minimum(max_considered, jnp.sum(legal))
  return legal & (rank < m), m.astype(jnp.int32)


def _completed_q(visits, normalized_q):
  """Normalised Q with the unvisited actions at the mean of the visited ones (0.5 if none)."""
  seen = visits > 0
  mean = jnp.sum(jnp.where(seen, normalized_q, 0.0)) / jnp.maximum(jnp.sum(seen), 1)
  mean = jnp.where(jnp.any(seen), mean, 0.5)
  return jnp.where(seen, normalized_q, mean)


def root_action(gumbel, chosen, visits, normalized_q, target_visits, c_visit, c_scale):
  """int32 []: the root action of this expansion (among the `chosen` actions whose visit count
  is `target_visits`, the largest g + sigma(q); if none, the least visited chosen one)."""
  score = gumbel + sigma(visits, _completed_q(visits, normalized_q), c_visit, c_scale)
  eligible = chosen & (visits == target_visits)
  fallback = chosen & (visits == jnp.min(jnp.where(chosen, visits, jnp.iinfo(jnp.int32).max)))
  eligible = jnp.where(jnp.any(eligible), eligible, fallback)
  return jnp.argmax(jnp.where(eligible, score, -jnp.inf)).astype(jnp.int32)


def final_action(gumbel, chosen, visits, normalized_q, c_visit, c_scale):
  """int32 []: the played action, the largest g + sigma(q) among the most visited chosen."""
  score = gumbel + sigma(visits, _completed_q(visits, normalized_q), c_visit, c_scale)
  most = chosen & (visits == jnp.max(jnp.where(chosen, visits, -1)))
  return jnp.argmax(jnp.where(most, score, -jnp.inf)).astype(jnp.int32)


def draw(key: chex.PRNGKey, num_actions: int) -> chex.Array:
  """float32 [A] i.i.d. Gumbel(0) noise of one search."""
  return jax.random.gumbel(key, (num_actions,), jnp.float32)
