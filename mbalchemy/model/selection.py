"""The items an action touches, read from the one-hot observation (an input switch).

Symbolic Alchemy's dynamics act on the stone and the potion an action names:
action 1 + 13 s + 1 + p dips stone s into potion p, 1 + 13 s puts stone s in
the cauldron, 0 does nothing (`mbalchemy.env.constants`). The paper's token is
Dense([onehot(o_t), onehot(r_t), onehot(a_t)]), a sum of per-item terms, so the
network has to learn the product "slot named by a_t × that slot's features"
before it can learn what a potion colour does. `ModelConfig.action_features`
(off in the paper's preset) adds that product to the token instead: the one-hot
features of the stone and the potion that a_t selects (zeros where it selects
none) and the action's kind. A function of token t alone, so every path (the KV
cache, the planner's tree) supports it. `memory` and `heads` use the same slots.

Everything here is a one-hot contraction (no gather: XLA CPU gathers are slow
inside loops), in the model's compute dtype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbalchemy.env import constants as C

NUM_KINDS = 3  # no-op, cauldron, dip.
_STONE_SIZE = C.STONE_FEATURES
_POTION_SIZE = C.POTION_FEATURES


def action_slots(actions: jax.Array, dtype=jnp.float32):
  """Decode actions into one-hot slots.

  Args:
    actions: int[...] in [0, 40).

  Returns:
    stone: [..., 3] one-hot of the stone acted on (zeros for the no-op).
    potion: [..., 12] one-hot of the potion dipped into (zeros unless a dip).
    kind: [..., 3] one-hot of (no-op, cauldron, dip).
  """
  a = actions.astype(jnp.int32) - 1
  is_stone_action = a >= 0
  s = jnp.where(is_stone_action, a // C.ACTIONS_PER_STONE, -1)
  r = jnp.where(is_stone_action, a % C.ACTIONS_PER_STONE, -1)   # 0: cauldron, 1 + p: dip p.
  stone = jax.nn.one_hot(s, C.NUM_STONES, dtype=dtype)
  potion = jax.nn.one_hot(r - 1, C.NUM_POTIONS, dtype=dtype)     # -1 and -2 give zeros.
  kind = jax.nn.one_hot(jnp.where(is_stone_action, jnp.minimum(r, 1) + 1, 0), NUM_KINDS,
                        dtype=dtype)
  return stone, potion, kind


def _split(obs_onehot):
  """[..., 39, V] -> stones [..., 3, 5, V], potions [..., 12, 2, V]."""
  n = C.NUM_STONES * _STONE_SIZE
  lead = obs_onehot.shape[:-2]
  v = obs_onehot.shape[-1]
  return (obs_onehot[..., :n, :].reshape(lead + (C.NUM_STONES, _STONE_SIZE, v)),
          obs_onehot[..., n:, :].reshape(lead + (C.NUM_POTIONS, _POTION_SIZE, v)))


def selected_stone(obs_onehot: jax.Array, stone: jax.Array) -> jax.Array:
  """One-hot features [..., 5 V] of the stone `stone` ([..., 3] one-hot) picks."""
  stones, _ = _split(obs_onehot)
  picked = jnp.einsum("...s,...sfv->...fv", stone, stones)
  return picked.reshape(picked.shape[:-2] + (-1,))


def action_features(obs_onehot: jax.Array, actions: jax.Array) -> jax.Array:
  """[stone's features, potion's features, kind]: float[..., 7 V + 3].

  Args:
    obs_onehot: [..., 39, V] one-hot ids of o_t.
    actions: int[...] a_t.
  """
  stone, potion, kind = action_slots(actions, obs_onehot.dtype)
  _, potions = _split(obs_onehot)
  picked_potion = jnp.einsum("...p,...pfv->...fv", potion, potions)
  return jnp.concatenate([selected_stone(obs_onehot, stone),
                          picked_potion.reshape(picked_potion.shape[:-2] + (-1,)), kind], axis=-1)
