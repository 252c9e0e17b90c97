"""Pure-JAX symbolic Alchemy (DeepMind's dm_alchemy, symbolic levels)."""

from mbalchemy.env.alchemy import (
    FIRST, LAST, MID, EnvState, Items, colour_of_latent_potion, observation, reset, reset_fixed,
    resample_future_items, sample_items, split_observation, step, validate_items)
from mbalchemy.env.chemistry import (
    GRAPH_PRIOR, GRAPHS, ROTATIONS, Chemistry, chemistry_from_dict, cube_edge_flags,
    edges_from_cube_edge_flags, graph_index, sample_chemistry, validate_chemistry)
from mbalchemy.env.constants import (
    EPISODE_LENGTH, NUM_ACTIONS, NUM_POTIONS, NUM_STONES, NUM_TRIALS, OBS_DIM, REWARD_VALUES,
    STEPS_PER_TRIAL, obs_value_sets)
from mbalchemy.env.levels import DEFAULT_LEVEL, LEVELS, EnvParams, make_params

__all__ = [
    "Chemistry", "DEFAULT_LEVEL", "EPISODE_LENGTH", "EnvParams", "EnvState", "FIRST", "GRAPHS",
    "GRAPH_PRIOR", "Items", "LAST", "LEVELS", "MID", "NUM_ACTIONS", "NUM_POTIONS", "NUM_STONES",
    "NUM_TRIALS", "OBS_DIM", "REWARD_VALUES", "ROTATIONS", "STEPS_PER_TRIAL", "chemistry_from_dict",
    "colour_of_latent_potion", "cube_edge_flags", "edges_from_cube_edge_flags", "graph_index",
    "make_params", "obs_value_sets", "observation", "reset", "reset_fixed", "resample_future_items",
    "sample_chemistry", "sample_items", "split_observation", "step", "validate_chemistry",
    "validate_items",
]
