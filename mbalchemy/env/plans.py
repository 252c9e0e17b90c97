"""A trial's optimal plan as actions, and what a plan made for one chemistry returns under
another.

`plan_actions` turns the optimal allocation of the present items (`optimum.allocate`) into
the actions that carry it out: the dips along each stone's chosen path, in stone order, then a
cauldron action for every stone that ends positive. The exact oracle replays it for each fresh
trial.

`plan_return` plays a plan's dips in a state whose chemistry may differ from the one the plan
was made for (the same observation under another hypothesis), then cashes the stones that show
a positive reward there, best first, within the trial's steps: the return of committing to the
dips of one chemistry's optimum when the truth is another (open loop for the dips, closed loop
for the cashing, which reads what the stones show). Under the plan's own chemistry it is the
optimum (`optimum.trial_value` when the plan fits and beats cashing now). Averaged over two
independent draws of a posterior it is a value that pays for not knowing, where
`optimum.trial_value` under one draw is the value of being told the chemistry.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from mbalchemy.env import constants as C
from mbalchemy.env import optimum
from mbalchemy.env.alchemy import step as env_step
from mbalchemy.env.levels import EnvParams


def stone_action(stone, potion, env_params: EnvParams):
  """Action index putting stone slot `stone` into potion slot `potion` (-1: cauldron)."""
  offset = int(env_params.end_trial_action)
  return offset + 1 + C.ACTIONS_PER_STONE * stone + 1 + potion


def plan_actions(chemistry, stones, potions, env_params: EnvParams, stone_exists=None,
                 potion_exists=None, options: int | None = None,
                 alloc: optimum.Allocation | None = None):
  """The optimal allocation of the present items as a trial's actions.

  Args:
    chemistry: the `Chemistry` the plan is made for.
    stones: int32[3] latent vertices; potions: int32[12] latent potion types.
    env_params: `EnvParams` (for the action layout).
    stone_exists, potion_exists: bool[3], bool[12] (None: all present, a fresh trial).
    options: `optimum.allocate`'s options (None: exact).
    alloc: that allocation, when the caller has it already.

  Returns:
    (actions int32[20]: the dips, then the cauldron actions, padded with no-ops;
    the `optimum.Allocation`).
  """
  if alloc is None:
    alloc = optimum.allocate(chemistry, stones, potions, stone_exists, potion_exists, options)
  present = potions if potion_exists is None else jnp.where(potion_exists, potions, -1)
  exists = jnp.ones(C.NUM_STONES, bool) if stone_exists is None else stone_exists
  # Dips: the chosen paths' potion types, compacted in stone order.
  dip_types = jnp.asarray(optimum.PATH_TYPES)[stones, alloc.paths].reshape(-1)  # [21]
  dip_stone = jnp.repeat(jnp.arange(C.NUM_STONES), optimum.MAX_PATH)
  is_dip = dip_types >= 0
  order = jnp.argsort(~is_dip, stable=True)
  dip_types, dip_stone, is_dip = dip_types[order], dip_stone[order], is_dip[order]
  # The r-th dip of type l uses the r-th present slot holding l.
  same_before = jnp.tril(dip_types[:, None] == dip_types[None, :], -1).sum(-1)   # [21]
  holds = present[None, :] == dip_types[:, None]                                 # [21, 12]
  slot_rank = jnp.cumsum(holds, axis=-1) - 1
  slot = jnp.argmax(holds & (slot_rank == same_before[:, None]), -1)
  dips = jnp.where(is_dip, stone_action(dip_stone, slot, env_params), -1)
  # Then cash every stone whose final vertex is worth more than 0.
  cash = jnp.where((alloc.final_value > 0) & exists,
                   stone_action(jnp.arange(C.NUM_STONES), -1, env_params), -1)
  plan = jnp.concatenate([dips, cash])                                           # [24]
  plan = plan[jnp.argsort(plan < 0, stable=True)][:C.STEPS_PER_TRIAL]
  noop = int(env_params.end_trial_action)
  return jnp.where(plan < 0, noop, plan).astype(jnp.int32), alloc


def next_action(state, env_params: EnvParams) -> chex.Array:
  """int32 []: the first action of the best plan for the rest of the trial from `state` if its
  chemistry is the truth (mid-trial: the present items, the steps left).

  The optimal allocation's plan (`plan_actions`, exact) when its dips and cash-ins fit in the
  steps left and it returns more than cashing the present positive stones now; else the best
  present positive stone into the cauldron; a no-op when no stone is worth anything. Played at
  every step of a trial under the true chemistry it collects `optimum.trial_value(state, 1.0,
  None)` (the simulator is deterministic given the chemistry; tested against the exact oracle).
  """
  alloc = optimum.allocate(state.chemistry, state.stones, state.potions, state.stone_exists,
                           state.potion_exists, None)
  actions, _ = plan_actions(state.chemistry, state.stones, state.potions, env_params,
                            state.stone_exists, state.potion_exists, alloc=alloc)
  planned, now = optimum.plan_or_cash_now(state, alloc, 1.0)
  now_rewards = optimum.present_stone_rewards(state)
  best_now = jnp.argmax(now_rewards)
  cash = jnp.where(now_rewards[best_now] > 0, stone_action(best_now, -1, env_params),
                   int(env_params.end_trial_action))
  return jnp.where(planned > now, actions[0], cash).astype(jnp.int32)


def is_dip(actions, env_params: EnvParams) -> chex.Array:
  """bool[...]: the actions that put a stone into a potion (not the cauldron, not a no-op)."""
  a = jnp.asarray(actions) - int(env_params.end_trial_action) - 1
  return (a >= 0) & (a % C.ACTIONS_PER_STONE != 0)


def plan_return(actions, state, discount: float, env_params: EnvParams) -> chex.Array:
  """float32 []: the return of `actions`' dips played from `state`, then the cash-in.

  Args:
    actions: int32[20], e.g. `plan_actions` for another chemistry; its cauldron actions and
      no-ops are skipped (the cashing is decided on what the stones show after the dips).
    state: the `EnvState` to play in (its chemistry is the truth here).
    discount: gamma; the dips take the first steps, the cash-in the next ones.
    env_params: `EnvParams`.
  """
  chex.assert_shape(actions, (C.STEPS_PER_TRIAL,))
  dip = is_dip(actions, env_params)
  dips = actions[jnp.argsort(~dip, stable=True)]
  left = optimum.steps_left(state.t)
  n = jnp.minimum(jnp.sum(dip), left)

  def body(k, s):
    _, after, _, _, _ = env_step(None, s, dips[k], env_params)
    return jax.tree.map(lambda new, old: jnp.where(k < n, new, old), after, s)

  final = jax.lax.fori_loop(0, C.STEPS_PER_TRIAL, body, state)
  rewards = optimum.present_stone_rewards(final)
  return optimum.cash_in_return(rewards, n, left, discount).astype(jnp.float32)
