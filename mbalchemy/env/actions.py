"""Which actions of a state are worth considering, read from the observation.

Many of the 40 actions are certain no-ops or exact duplicates of another one:

* any action on a stone already in the cauldron, or a dip into a used potion,
  changes nothing (the simulator treats them as no-ops);
* two unused potions of the same colour have the same latent effect, so
  dipping a stone into either leads to the same state up to which of the two
  slots is marked used: every future is worth the same.

`distinct_actions` keeps one representative of each class: the no-op (and the
end-trial action if the level has one), and for every remaining stone its
cauldron action and a dip into the first unused potion of each colour present.
It reads only the observation, so a planner with a learned model can use it
exactly as one with the true simulator. Pruning the rest does not change the
value of any state of the real environment.
"""

from __future__ import annotations

import chex
import jax.numpy as jnp

from mbalchemy.env import constants as C
from mbalchemy.env.alchemy import split_observation


def distinct_actions(obs: chex.Array, num_actions: int = C.NUM_ACTIONS) -> chex.Array:
  """bool `[num_actions]`: one representative action of each distinct outcome.

  Args:
    obs: float `[39]`, a symbolic observation (spec §7).
    num_actions: 40, or 41 for levels with an end-trial action (index 0).

  Returns:
    bool `[num_actions]`; the no-op (and end-trial action) are always True.
  """
  chex.assert_shape(obs, (C.OBS_DIM,))
  if num_actions not in (C.NUM_ACTIONS, C.NUM_ACTIONS + 1):
    raise ValueError(f"distinct_actions: num_actions={num_actions}; expected "
                     f"{C.NUM_ACTIONS} or {C.NUM_ACTIONS + 1}.")
  stones, potions = split_observation(obs)
  stone_left = stones[:, 4] == 0                                       # [3]
  potion_left = potions[:, 1] == 0                                     # [12]
  colour = potions[:, 0]
  earlier = jnp.tril(jnp.ones((C.NUM_POTIONS, C.NUM_POTIONS), bool), k=-1)  # [p, q]: q < p.
  duplicate = jnp.any(earlier & (colour[:, None] == colour[None, :]) & potion_left[None, :],
                      axis=1)
  first_of_colour = potion_left & ~duplicate                           # [12]
  per_stone = jnp.concatenate([jnp.ones((1,), bool), first_of_colour])  # cauldron, potions
  stone_actions = stone_left[:, None] & per_stone[None, :]             # [3, 13]
  fixed = jnp.ones((1 + num_actions - C.NUM_ACTIONS,), bool)           # no-op (+ end trial)
  return jnp.concatenate([fixed, stone_actions.reshape(-1)])
