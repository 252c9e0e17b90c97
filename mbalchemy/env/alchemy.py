"""Pure-JAX symbolic Alchemy, step-identical to dm_alchemy (spec §1–§8).

gymnax conventions: `reset(key, params) -> (obs, state)` and
`step(key, state, action, params) -> (obs, state, reward, done, info)`, all
unbatched and pure; batch with `jax.vmap(step, in_axes=(0, 0, 0, None))`.

The whole episode's randomness is drawn at reset: the chemistry and the items
of all 10 trials (`Items`). `step` is deterministic. This is distributionally
identical to dm_alchemy (whose draws never depend on actions, spec §9) and
gives the fixed mode for free: `reset_fixed(chemistry, items, params)`.

Out-of-range actions. At the Python boundary (concrete values) `step`
raises `ValueError`. Inside `jit` an action outside `[0, num_actions)` is a
no-op: the state is unchanged except that a step is used, reward is 0, and
`info["invalid_action"]` is True. Stepping a finished episode (`t == 200`)
changes nothing and returns reward 0 and done True; use `wrappers` to reset.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C
from mbalchemy.env.levels import EnvParams

# Step types, as in dm_env.
FIRST, MID, LAST = 0, 1, 2


@struct.dataclass
class Items:
  """Items of every trial of an episode, in latent terms (spec §4)."""
  stones: chex.Array   # int32[10, 3]: latent vertex index of each stone slot.
  potions: chex.Array  # int32[10, 12]: latent potion index l = 2k + (delta+1)/2.


@struct.dataclass
class EnvState:
  """Full state of one episode. Never shown to the agent except via `observation`."""
  chemistry: chem_lib.Chemistry
  items: Items
  stones: chex.Array         # int32[3]: current latent vertex of each stone slot.
  stone_exists: chex.Array   # bool[3]
  potion_exists: chex.Array  # bool[12]
  t: chex.Array              # int32[]: agent steps taken, 0..200.

  @property
  def trial(self):
    """Index of the current trial (9 after the last step)."""
    return jnp.minimum(self.t // C.STEPS_PER_TRIAL, C.NUM_TRIALS - 1)

  @property
  def potions(self):
    """int32[12]: latent potion type of each slot in the current trial."""
    return self.items.potions[self.trial]


def sample_items(key: chex.PRNGKey, params: EnvParams) -> Items:
  """Draws the items of all trials: i.i.d. uniform stones and potions (spec §4)."""
  del params  # Same for every level.
  # One call for all 150 draws (cheap inside searches that resample often): the low 3 bits
  # are exactly uniform over 8 vertices; a 32-bit word mod 6 is uniform to within 1e-9.
  bits = jax.random.bits(key, (C.NUM_TRIALS, C.NUM_STONES + C.NUM_POTIONS), jnp.uint32)
  stones = bits[:, :C.NUM_STONES] & (C.NUM_VERTICES - 1)
  potions = bits[:, C.NUM_STONES:] % C.NUM_POTION_TYPES
  return Items(stones=stones.astype(jnp.int32), potions=potions.astype(jnp.int32))


def _start_trial(state: EnvState, trial) -> EnvState:
  return state.replace(
      stones=state.items.stones[trial],
      stone_exists=jnp.ones(C.NUM_STONES, bool),
      potion_exists=jnp.ones(C.NUM_POTIONS, bool))


def observation(state: EnvState, params: EnvParams) -> chex.Array:
  """float32[39] `symbolic_obs` of a state (spec §7)."""
  del params
  chem = state.chemistry
  # Stones: f = M^-1 (s * z); indicator = sum(z) / 3.
  z = jnp.asarray(C.VERTEX_COORDS)[state.stones]                    # [3, 3]
  aligned = (chem.stone_signs * z).astype(jnp.float32)              # [3, 3]
  inv_rot = jnp.asarray(chem_lib.INVERSE_ROTATIONS)[chem.rotation]  # [3, 3]
  features = aligned @ inv_rot.T                                    # [3, 3]
  indicator = jnp.asarray(C.INDICATOR_BY_VERTEX)[state.stones]     # [3]
  stone_obs = jnp.concatenate([features, indicator[:, None]], axis=1)
  stone_obs = jnp.where(state.stone_exists[:, None], stone_obs, C.USED_STONE_VALUE)
  stone_obs = jnp.concatenate(
      [stone_obs, (~state.stone_exists).astype(jnp.float32)[:, None]], axis=1)  # [3, 5]
  # Potions: latent (k, delta) -> perceived (p, d) = (perm^-1[k], delta * sigma[k]).
  colour = colour_of_latent_potion(chem)[state.potions]              # [12]
  colour_obs = jnp.where(state.potion_exists, jnp.asarray(_COLOUR_VALUE)[colour],
                         C.USED_POTION_VALUE)
  potion_obs = jnp.stack([colour_obs, (~state.potion_exists).astype(jnp.float32)], axis=1)
  return jnp.concatenate([stone_obs.reshape(-1), potion_obs.reshape(-1)])


def split_observation(obs: chex.Array) -> tuple[chex.Array, chex.Array]:
  """The stones float[..., 3, 5] and the potions float[..., 12, 2] of observations float[..., 39]
  (the layout `observation` writes: per stone 3 perceived coordinates, the reward indicator and
  the used flag; per potion its colour and the used flag)."""
  cut = C.NUM_STONES * C.STONE_FEATURES
  lead = obs.shape[:-1]
  return (obs[..., :cut].reshape(lead + (C.NUM_STONES, C.STONE_FEATURES)),
          obs[..., cut:].reshape(lead + (C.NUM_POTIONS, C.POTION_FEATURES)))


_COLOUR_VALUE = (np.arange(6) / 3.0 - 1.0).astype(np.float32)


def colour_of_latent_potion(chem: chem_lib.Chemistry) -> chex.Array:
  """int32[6]: perceived colour index c = 2p + (d+1)/2 of each latent potion l."""
  latent = jnp.arange(C.NUM_POTION_TYPES)
  k, delta = latent // 2, 2 * (latent % 2) - 1
  inv_perm = jnp.argsort(chem.potion_perm)
  p = inv_perm[k]
  d = delta * chem.potion_signs[k]
  return (2 * p + (d + 1) // 2).astype(jnp.int32)


def reset_fixed(chemistry: chem_lib.Chemistry, items: Items,
                params: EnvParams) -> tuple[chex.Array, EnvState]:
  """Starts an episode with an explicit chemistry and explicit items of all trials.

  Concrete inputs are validated (ValueError naming the bad value); traced
  inputs (inside jit/vmap) are trusted.
  """
  if _is_concrete(chemistry, items):
    chem_lib.validate_chemistry(chemistry, rotation_allowed=params.rotation)
    validate_items(items)
  chemistry = jax.tree.map(jnp.asarray, chemistry)
  items = jax.tree.map(lambda x: jnp.asarray(x, jnp.int32), items)
  state = EnvState(chemistry=chemistry, items=items,
                   stones=items.stones[0], stone_exists=jnp.ones(C.NUM_STONES, bool),
                   potion_exists=jnp.ones(C.NUM_POTIONS, bool), t=jnp.zeros((), jnp.int32))
  return observation(state, params), state


def reset(key: chex.PRNGKey, params: EnvParams) -> tuple[chex.Array, EnvState]:
  """Starts an episode with a chemistry and items drawn from the level's prior."""
  k_chem, k_items = jax.random.split(key)
  return reset_fixed(chem_lib.sample_chemistry(k_chem, params), sample_items(k_items, params), params)


def resample_future_items(key: chex.PRNGKey, state: EnvState, params: EnvParams) -> EnvState:
  """Redraws the items of every trial after the current one (for simulators
  that must not peek at the episode's future, e.g. oracle planning models)."""
  fresh = sample_items(key, params)
  later = (jnp.arange(C.NUM_TRIALS) > state.t // C.STEPS_PER_TRIAL)[:, None]
  items = jax.tree.map(lambda old, new: jnp.where(later, new, old), state.items, fresh)
  return state.replace(items=items)


def step(key: chex.PRNGKey, state: EnvState, action, params: EnvParams
         ) -> tuple[chex.Array, EnvState, chex.Array, chex.Array, dict[str, Any]]:
  """One agent step (spec §5, §6).

  Args:
    key: unused (the dynamics are deterministic); kept for the gymnax signature.
    state: unbatched `EnvState`.
    action: int scalar in [0, params.num_actions).
    params: `EnvParams`.

  Returns:
    obs float32[39] (showing the new trial's items on steps 20, 40, ..., 180),
    new state, reward float32[], done bool[] (True on step 200),
    info with `discount`, `step_type` (MID/LAST), `new_trial` (obs shows
    fresh items) and `invalid_action` (out-of-range action, treated as no-op).
  """
  del key
  if _is_concrete(action):
    _check_action(action, params)
  action = jnp.asarray(action, jnp.int32)
  invalid_action = (action < 0) | (action >= params.num_actions)
  running = state.t < C.EPISODE_LENGTH
  if params.end_trial_action:
    end_trial = (action == 0) & ~invalid_action & running
    slot_action = action - 1
  else:
    end_trial = jnp.zeros((), bool)
    slot_action = action

  # Decode the slot action (spec §6): a' = a - 1, s = a' // 13, q = a' % 13.
  a = slot_action - 1
  acts = (a >= 0) & ~invalid_action & running
  s = jnp.clip(a // C.ACTIONS_PER_STONE, 0, C.NUM_STONES - 1)
  q = jnp.where(a >= 0, a % C.ACTIONS_PER_STONE, 0)
  p = jnp.clip(q - 1, 0, C.NUM_POTIONS - 1)
  stone_ok = acts & state.stone_exists[s]
  cauldron = stone_ok & (q == 0)
  dip = stone_ok & (q > 0) & state.potion_exists[p]

  # Potion effect (spec §5): move along axis k toward delta if the edge exists.
  z = state.stones[s]
  latent = state.potions[p]
  k, delta_bit = latent // 2, latent % 2
  moves = (((z >> k) & 1) != delta_bit) & state.chemistry.edges[z, k]
  new_z = jnp.where(dip & moves, z ^ (1 << k), z)

  reward = jnp.where(cauldron, jnp.asarray(C.VERTEX_REWARD)[z], 0.0).astype(jnp.float32)
  state = state.replace(
      stones=state.stones.at[s].set(new_z),
      stone_exists=state.stone_exists.at[s].set(state.stone_exists[s] & ~cauldron),
      potion_exists=state.potion_exists.at[p].set(state.potion_exists[p] & ~dip))

  # Advance time; a trial boundary loads the next trial's items.
  boundary = (state.t // C.STEPS_PER_TRIAL + 1) * C.STEPS_PER_TRIAL
  t = jnp.where(end_trial, boundary, state.t + running.astype(jnp.int32))
  new_trial = running & (t % C.STEPS_PER_TRIAL == 0) & (t < C.EPISODE_LENGTH)
  next_trial = jnp.minimum(t // C.STEPS_PER_TRIAL, C.NUM_TRIALS - 1)
  state = jax.tree.map(lambda fresh, old: jnp.where(new_trial, fresh, old),
                       _start_trial(state, next_trial), state)
  state = state.replace(t=t)
  done = t >= C.EPISODE_LENGTH
  info = {
      "discount": jnp.where(done, 0.0, 1.0).astype(jnp.float32),
      "step_type": jnp.where(done, LAST, MID).astype(jnp.int32),
      "new_trial": new_trial,
      "invalid_action": invalid_action,
  }
  return observation(state, params), state, reward, done, info


def validate_items(items: Items) -> None:
  """Raises ValueError if concrete `items` have the wrong shape or range."""
  for name, shape, high in (("stones", (C.NUM_TRIALS, C.NUM_STONES), C.NUM_VERTICES),
                            ("potions", (C.NUM_TRIALS, C.NUM_POTIONS), C.NUM_POTION_TYPES)):
    v = np.asarray(getattr(items, name))
    if v.shape != shape:
      raise ValueError(f"items.{name} must have shape {shape}, got {v.shape}")
    if not np.issubdtype(v.dtype, np.integer) or v.min() < 0 or v.max() >= high:
      raise ValueError(f"items.{name} must be integers in [0, {high}), got values "
                       f"{sorted(set(v.ravel().tolist()))} (dtype {v.dtype})")


def _check_action(action, params: EnvParams) -> None:
  a = np.asarray(action)
  if a.shape != () or not np.issubdtype(a.dtype, np.integer):
    raise ValueError(f"action must be an integer scalar, got {a!r} (dtype {a.dtype})")
  if not 0 <= int(a) < params.num_actions:
    raise ValueError(f"action {int(a)} is out of range: expected an integer in "
                     f"[0, {params.num_actions}) for level {params.level!r}")


def _is_concrete(*trees) -> bool:
  return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))
