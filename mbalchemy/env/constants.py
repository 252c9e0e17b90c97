"""Fixed sizes and value tables of symbolic Alchemy (spec §1, §2, §6, §7).

Everything here is a plain Python / NumPy constant: importable without JAX
tracing and safe to close over in jitted code.
"""

from __future__ import annotations

import numpy as np

NUM_TRIALS = 10
STEPS_PER_TRIAL = 20
EPISODE_LENGTH = NUM_TRIALS * STEPS_PER_TRIAL  # 200 agent steps.

NUM_STONES = 3
NUM_POTIONS = 12
NUM_VERTICES = 8  # Vertices of the latent cube {-1, +1}^3.
NUM_AXES = 3
NUM_POTION_TYPES = 6  # Latent potion index l = 2k + (delta + 1) / 2.

STONE_FEATURES = 5  # f0, f1, f2, reward indicator, used flag.
POTION_FEATURES = 2  # colour, used flag.
OBS_DIM = NUM_STONES * STONE_FEATURES + NUM_POTIONS * POTION_FEATURES  # 39.

# Slot actions: 0 no-op, then per stone 1 cauldron + 12 potions (spec §6).
ACTIONS_PER_STONE = 1 + NUM_POTIONS
NUM_ACTIONS = 1 + NUM_STONES * ACTIONS_PER_STONE  # 40.

# Values written into the observation for a used slot (spec §7).
USED_STONE_VALUE = 2.0
USED_POTION_VALUE = 1.0

# Reward of each latent vertex: sum of coordinates, +12 at (+1, +1, +1).
VERTEX_COORDS = np.array(
    [[2 * ((v >> i) & 1) - 1 for i in range(NUM_AXES)] for v in range(NUM_VERTICES)],
    dtype=np.int32,
)  # [8, 3], entries in {-1, +1}; vertex idx = sum_i ((z_i + 1) / 2) 2^i.
BONUS = 12
VERTEX_REWARD = (
    VERTEX_COORDS.sum(axis=1) + BONUS * (VERTEX_COORDS.sum(axis=1) == 3)
).astype(np.float32)  # [8]: -3, -1, -1, 1, -1, 1, 1, 15.
# Reward indicator shown for a stone at each latent vertex: sum of coordinates / 3.
INDICATOR_BY_VERTEX = (VERTEX_COORDS.sum(axis=1) / 3.0).astype(np.float32)  # [8]
REWARD_VALUES = np.array([-3.0, -1.0, 0.0, 1.0, 15.0], dtype=np.float32)

# The 12 cube edges in the canonical order of spec §3.1.
CUBE_EDGES = np.array(
    [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7),
     (4, 5), (4, 6), (5, 7), (6, 7)],
    dtype=np.int32,
)


def _thirds(numerators) -> np.ndarray:
  """Exact float32 of n / 3 (computed in float64, then rounded once)."""
  return np.array([n / 3.0 for n in numerators], dtype=np.float64).astype(np.float32)


# Observation value sets per dimension (spec §7, fixtures/obs_value_sets.json).
_FEATURE_VALUES = {False: np.float32([-1, 1, 2]), True: np.float32([-1, 0, 1, 2])}
_INDICATOR_VALUES = np.concatenate([_thirds([-3, -1, 1, 3]), np.float32([2])])
_USED_VALUES = np.float32([0, 1])
_COLOUR_VALUES = np.concatenate([_thirds([c - 3 for c in range(6)]), np.float32([1])])


def obs_value_sets(rotation: bool) -> list[np.ndarray]:
  """The sorted set of values each of the 39 observation entries can take.

  Args:
    rotation: whether the level has the perceptual rotation of spec §3.6
      (then stone features also take the value 0).

  Returns:
    A list of 39 float32 arrays, sorted ascending.
  """
  stone = [_FEATURE_VALUES[bool(rotation)]] * 3 + [_INDICATOR_VALUES, _USED_VALUES]
  potion = [_COLOUR_VALUES, _USED_VALUES]
  return [v.copy() for v in stone * NUM_STONES + potion * NUM_POTIONS]
