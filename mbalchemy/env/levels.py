"""Level names and the static `EnvParams` they define (spec §0)."""

from __future__ import annotations

from flax import struct

from mbalchemy.env import constants as C

DEFAULT_LEVEL = "perceptual_mapping_randomized_with_random_bottleneck"

# name -> (randomize potion/stone maps, random bottleneck graph, rotation)
LEVELS = {
    # L-EVAL: the level of DeepMind's evaluation set and of the published numbers.
    "perceptual_mapping_randomized_with_random_bottleneck": (True, True, False),
    # L-ROT: adds the 45-degree perceptual rotation.
    "perceptual_mapping_randomized_with_rotation_and_random_bottleneck": (True, True, True),
    # Full cube (all 12 edges).
    "perceptual_mapping_randomized": (True, False, False),
    "perceptual_mapping_randomized_with_rotation": (True, False, True),
    # Fixed (identity) potion and stone maps.
    "all_fixed": (False, False, False),
    "all_fixed_with_random_bottleneck": (False, True, False),
}


@struct.dataclass
class EnvParams:
  """Static description of a level. Hashable: safe as a jit static argument."""
  level: str = struct.field(pytree_node=False, default=DEFAULT_LEVEL)
  randomize_maps: bool = struct.field(pytree_node=False, default=True)
  random_graph: bool = struct.field(pytree_node=False, default=True)
  rotation: bool = struct.field(pytree_node=False, default=False)
  end_trial_action: bool = struct.field(pytree_node=False, default=False)

  @property
  def num_actions(self) -> int:
    """40 slot actions, 41 with the optional end-trial action (action 0)."""
    return C.NUM_ACTIONS + int(self.end_trial_action)


def make_params(level: str = DEFAULT_LEVEL, *, end_trial_action: bool = False) -> EnvParams:
  """`EnvParams` of a named level (an `alchemy/` prefix is accepted).

  Raises:
    ValueError: for an unknown level name, listing the known ones.
  """
  name = level.removeprefix("alchemy/")
  if name not in LEVELS:
    raise ValueError(f"unknown level {level!r}; expected one of {sorted(LEVELS)}")
  randomize_maps, random_graph, rotation = LEVELS[name]
  return EnvParams(level=name, randomize_maps=randomize_maps, random_graph=random_graph,
                   rotation=rotation, end_trial_action=bool(end_trial_action))
