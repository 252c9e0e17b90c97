"""A tiny tabular stochastic MDP as a `SearchModel`, with its exact Q-values.

Used by the tests: the search's root Q can be compared with the true
finite-horizon Q computed by backward induction.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.search import protocol


class TabularMDP(NamedTuple):
  """Tables of a finite MDP (the `params` of `toy_model`).

  Attributes:
    transition_probs: float32 `[S, A, S]`, P(s' | s, a), rows sum to 1.
    rewards: float32 `[S, A, S]`, reward of the transition (s, a, s').
  """
  transition_probs: chex.Array  # [S, A, S]
  rewards: chex.Array  # [S, A, S]


def three_state_mdp() -> TabularMDP:
  """3 states, 3 actions, every probability a multiple of 1/4 (so K = 4 systematic samples hold
  the exact expectation); rewards 1 for arriving in state 1, -0.5 in state 2, and two special
  transitions (0, 2, 0) worth 0.8 and (2, 1, 2) worth 2."""
  p = np.zeros((3, 3, 3), np.float32)
  p[0] = [[.25, .75, 0], [0, .5, .5], [1, 0, 0]]
  p[1] = [[0, 0, 1], [.5, .5, 0], [.25, 0, .75]]
  p[2] = [[.75, .25, 0], [0, 0, 1], [0, .5, .5]]
  r = np.zeros((3, 3, 3), np.float32)
  r[:, :, 1], r[:, :, 2] = 1.0, -0.5  # Reward of arriving in state 1 / 2.
  r[0, 2, 0], r[2, 1, 2] = 0.8, 2.0
  return TabularMDP(jnp.asarray(p), jnp.asarray(r))


@functools.lru_cache(maxsize=None)
def toy_model(num_actions: int, systematic: bool = False) -> protocol.SearchModel:
  """A `SearchModel` whose decision payload is the int32 state id.

  Cached: equal arguments give the same object, so jitted searches are reused.

  Args:
    num_actions: A, must match the tables passed as `params` to `search`.
    systematic: if False, the K samples are i.i.d. draws of P(. | s, a). If
      True, they are a systematic sample (one uniform offset, K evenly spaced
      quantiles): when every probability is a multiple of 1/K the merged
      weights are then exactly K * P, so the tree holds the exact expectation.

  Returns:
    A `SearchModel`; pass a `TabularMDP` as the search's `params`, and
    `Root(payload=state ids [B], step=[B], context=())`.
  """

  def expand(params: TabularMDP, key, root_context, node: protocol.NodeView,
             action, num_samples: int) -> protocol.Expansion:
    del root_context
    probs = params.transition_probs[node.payload, action]
    if systematic:
      offset = jax.random.uniform(key)
      quantiles = (jnp.arange(num_samples) + offset) / num_samples
      cdf = jnp.cumsum(probs)
      next_states = jnp.searchsorted(cdf, quantiles, side="right")
      next_states = jnp.minimum(next_states, probs.shape[0] - 1)
    else:
      next_states = jax.random.categorical(
          key, jnp.log(probs), shape=(num_samples,))
    next_states = next_states.astype(jnp.int32)
    rewards = params.rewards[node.payload, action, next_states]
    return protocol.Expansion(child_payloads=next_states, rewards=rewards,
                              chance_payload=(), merge_keys=next_states)

  return protocol.SearchModel(num_actions=num_actions, expand=expand,
                              init_chance_payload=protocol.no_chance_payload)


def exact_q_values(mdp: TabularMDP, steps_left: int, discount: float) -> np.ndarray:
  """Optimal finite-horizon Q by backward induction (float64, NumPy).

  Args:
    mdp: the tables.
    steps_left: h >= 1, the number of steps until the episode ends.
    discount: gamma.

  Returns:
    `[S, A]` Q*_h(s, a) = sum_s' P(s'|s,a) (R(s,a,s') + gamma V*_{h-1}(s')),
    with V*_0 = 0.
  """
  p = np.asarray(mdp.transition_probs, np.float64)
  r = np.asarray(mdp.rewards, np.float64)
  value = np.zeros(p.shape[0])
  q = None
  for _ in range(steps_left):
    q = np.einsum("sat,sat->sa", p, r + discount * value[None, None, :])
    value = q.max(axis=1)
  return q
