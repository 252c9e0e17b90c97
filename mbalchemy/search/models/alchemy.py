"""What every Symbolic Alchemy adapter gives the search: legal actions, observation, cash-in.

The three adapters (`learned`, `posterior`, `true_chemistry`) differ in how they sample the next
step, not in what a decision node shows: each payload decodes to the 39-float observation, from
which the search's Alchemy-specific extras are read.

* legal actions: `mbalchemy.env.actions.distinct_actions` of the observation (one action per
  class of equivalent actions), when the adapter is built with `distinct_only=True`;
* the heuristic leaf value (`SearchConfig.leaf_value="cash_in"`): `cash_in_value`, the exact
  return of one fixed policy from the leaf, in closed form from its observation: put every stone
  whose reward indicator says it is worth more than 0 into the cauldron now, best first, one per
  step, while the trial lasts (left-over stones are lost at the trial's end). It is a lower bound
  on the optimal value inside the trial, costs no model call, and is the same for every adapter.
  Algorithm 1's zero leaf value counts a stone worth +15 only once the search has reached the step
  that cashes it, 3-4 levels down.
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
import numpy as np

from mbalchemy.env import actions as env_actions
from mbalchemy.env import constants as C
from mbalchemy.env.alchemy import split_observation
from mbalchemy.search import protocol

# Reward of a stone by its reward indicator (sum of latent coordinates / 3, spec §7).
_INDICATORS = np.array([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0], np.float32)
_REWARDS = np.array([-3.0, -1.0, 1.0, 15.0], np.float32)
assert all(_REWARDS[np.argmin(np.abs(_INDICATORS - ind))] == r
           for ind, r in zip(C.INDICATOR_BY_VERTEX, C.VERTEX_REWARD))


def stone_rewards(obs):
  """float32[..., 3]: the cauldron reward of each stone of `obs` (float[..., 39]); 0 if used."""
  stones, _ = split_observation(obs)
  nearest = jnp.argmin(jnp.abs(stones[..., 3:4] - _INDICATORS), axis=-1)
  return jnp.where(stones[..., 4] == 0, jnp.asarray(_REWARDS)[nearest], 0.0)


def cash_in_value(obs, step, discount: float, trial_length: int = C.STEPS_PER_TRIAL):
  """The return of cashing in the positive stones of `obs` from step `step`, best first.

  Args:
    obs: float[39] the leaf's observation; step: int32 [] its episode step.
    discount: gamma of the search.
    trial_length: steps per trial; the stones are lost at the trial's end.

  Returns:
    float32 []: sum_i gamma^i r_(i) over the positive stone rewards sorted in decreasing order,
    for the first `trial_end - step` of them.
  """
  rewards = -jnp.sort(-jnp.maximum(stone_rewards(obs), 0.0))          # [3], best first.
  steps_left = (step // trial_length + 1) * trial_length - step
  order = jnp.arange(C.NUM_STONES)
  weights = jnp.where(order < steps_left, discount ** order.astype(jnp.float32), 0.0)
  return jnp.sum(weights * rewards).astype(jnp.float32)


def search_model(expand: protocol.ExpandFn, init_chance_payload: protocol.InitChanceFn,
                 observation: Callable[[protocol.Payload], jnp.ndarray], distinct_only: bool,
                 num_actions: int = C.NUM_ACTIONS) -> protocol.SearchModel:
  """The `SearchModel` of an Alchemy adapter from its `expand` and its payloads' observation."""

  def legal_actions(payload):
    return env_actions.distinct_actions(observation(payload), num_actions)

  def heuristic_value(payload, step, discount, trial_length):
    return cash_in_value(observation(payload), step, discount, trial_length)

  return protocol.SearchModel(num_actions=num_actions, expand=expand,
                              init_chance_payload=init_chance_payload,
                              legal_actions=legal_actions if distinct_only else None,
                              observation=observation, heuristic_value=heuristic_value)
