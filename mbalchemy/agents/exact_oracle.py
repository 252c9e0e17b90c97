"""Exact trial-wise oracle: knows the chemistry, maximises each trial's reward.

The optimal plan of a trial (`mbalchemy.env.plans.plan_actions`: dips along the paths of
`optimum.allocate`, then cashing every positive stone) is computed once per trial (under a `lax.cond` on the
shared step counter) and replayed step by step: the simulator is deterministic given the
chemistry. Privileged: reads the true env state.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy.agents.base import Policy
from mbalchemy.env import constants as C
from mbalchemy.env import plans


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
  actions, alloc = plans.plan_actions(chemistry, stones, potions, env_params)
  return actions, alloc.best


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
