"""Reference policies that need no model: uniform random and the random heuristic."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbalchemy.agents.base import Policy
from mbalchemy.env.alchemy import split_observation
from mbalchemy.env.plans import stone_action

_EMPTY = ()


def _no_state(params, key, env_params):
  del params, key, env_params
  return _EMPTY


def _uniform_act(params, key, agent_state, obs, reward, t, env_state, env_params):
  del params, obs, reward, t, env_state
  return jax.random.randint(key, (), 0, env_params.num_actions), agent_state


uniform_random = Policy(name="uniform_random", init=_no_state, act=_uniform_act)
"""Uniform over all actions (how the paper's training data is generated)."""


def _heuristic_act(params, key, agent_state, obs, reward, t, env_state, env_params):
  """dm_alchemy's RandomActionBot (threshold 2), from the observation only (spec §10).

  While some remaining stone has reward < 2 (indicator < 1) and some potion
  remains, dip a uniformly random such stone into a uniformly random remaining
  potion; otherwise cash one remaining positive stone per step, then no-op.
  """
  del params, reward, t, env_state
  stones, potions = split_observation(obs)
  stone_left = stones[:, 4] == 0
  indicator = stones[:, 3]
  candidate_stone = stone_left & (indicator < 1 - 1e-3)
  potion_left = potions[:, 1] == 0
  k_stone, k_potion = jax.random.split(key)
  stone = jax.random.categorical(k_stone, jnp.where(candidate_stone, 0.0, -jnp.inf))
  potion = jax.random.categorical(k_potion, jnp.where(potion_left, 0.0, -jnp.inf))
  dip = stone_action(stone, potion, env_params)
  positive = stone_left & (indicator > 0)
  cash = stone_action(jnp.argmax(positive), -1, env_params)
  noop = int(env_params.end_trial_action)
  action = jnp.where(candidate_stone.any() & potion_left.any(), dip,
                     jnp.where(positive.any(), cash, noop))
  return action.astype(jnp.int32), agent_state


random_heuristic = Policy(name="random_heuristic", init=_no_state, act=_heuristic_act)
