"""Exact trial-wise oracle: knows the chemistry, maximises each trial's reward.

The optimal plan of a trial (`mbalchemy.env.optimum.allocate`: dips along the chosen paths,
then cashing every positive stone) is computed once per trial (under a `lax.cond` on the
shared step counter) and replayed step by step: the simulator is deterministic given the
chemistry. Privileged: reads the true env state.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy.agents.base import Policy
from mbalchemy.agents.baselines import stone_action
from mbalchemy.env import constants as C
from mbalchemy.env import optimum


@struct.dataclass
class OraclePlan:
  actions: chex.Array  # int32[20]: the current trial's actions, by step in trial.


def trial_plan(chemistry, stones, potions, env_params):
  """Optimal action sequence for a fresh trial.

  Args:
    chemistry: the episode's `Chemistry`.
    stones: int32[3] latent vertices; potions: int32[12] latent potion types.
    env_params: `EnvParams` (for the action layout).

  Returns:
    (actions int32[20] padded with no-ops, the trial's optimal reward float32[]).
  """
  alloc = optimum.allocate(chemistry, stones, potions)
  # Dips: the chosen paths' potion types, compacted in stone order.
  dip_types = jnp.asarray(optimum.PATH_TYPES)[stones, alloc.paths].reshape(-1)  # [21]
  dip_stone = jnp.repeat(jnp.arange(3), optimum.MAX_PATH)
  is_dip = dip_types >= 0
  order = jnp.argsort(~is_dip, stable=True)
  dip_types, dip_stone, is_dip = dip_types[order], dip_stone[order], is_dip[order]
  # The r-th dip of type l uses the r-th slot holding l.
  same_before = jnp.tril(dip_types[:, None] == dip_types[None, :], -1).sum(-1)   # [21]
  slot_rank = jnp.cumsum(potions[None, :] == dip_types[:, None], axis=-1) - 1   # [21, 12]
  slot = jnp.argmax((potions[None, :] == dip_types[:, None]) & (slot_rank == same_before[:, None]), -1)
  dips = jnp.where(is_dip, stone_action(dip_stone, slot, env_params), -1)
  # Then cash every stone whose final vertex is worth more than 0.
  cash = jnp.where(alloc.final_value > 0, stone_action(jnp.arange(3), -1, env_params), -1)
  plan = jnp.concatenate([dips, cash])                                           # [24]
  plan = plan[jnp.argsort(plan < 0, stable=True)][:C.STEPS_PER_TRIAL]
  noop = int(env_params.end_trial_action)
  return jnp.where(plan < 0, noop, plan).astype(jnp.int32), alloc.best


def _init(params, key, env_params):
  del params, key, env_params
  return OraclePlan(actions=jnp.zeros(C.STEPS_PER_TRIAL, jnp.int32))


def _act(params, key, agent_state, obs, reward, t, env_state, env_params):
  del params, key, obs, reward
  step_in_trial = t % C.STEPS_PER_TRIAL

  def replan(_):
    actions, _ = trial_plan(env_state.chemistry, env_state.stones, env_state.potions, env_params)
    return OraclePlan(actions=actions)

  agent_state = jax.lax.cond(step_in_trial == 0, replan, lambda s: s, agent_state)
  return agent_state.actions[step_in_trial], agent_state


# The row keeps its committed name, "oracle".
exact_oracle = Policy(name="oracle", init=_init, act=_act, privileged=True)
