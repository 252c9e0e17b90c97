"""Shared fixtures: paths to the dm_alchemy reference data and small rollout helpers."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from mbalchemy import env as aenv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIXTURES = os.environ.get("MBALCHEMY_FIXTURES", os.path.join(ROOT, "..", "shared", "fixtures"))
L_EVAL = "perceptual_mapping_randomized_with_random_bottleneck"
L_ROT = "perceptual_mapping_randomized_with_rotation_and_random_bottleneck"


def pytest_collection_modifyitems(config, items):
  """Tests marked slow run first (order otherwise kept): pytest-xdist hands out the rest, all
  short, as workers free up, so the workers finish together."""
  del config
  items.sort(key=lambda item: item.get_closest_marker("slow") is None)


def fast_compile_env(**overrides) -> dict:
  """`os.environ` for a subprocess that runs a binary on a few episodes, whose time goes to
  compiling: XLA's backend optimisations off (the run ~20 % shorter here). For tests that check
  the plumbing, or compare runs made under the same flags, never figures made under others."""
  env = dict(os.environ, **overrides)
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
  return env


def load_fixture(name: str) -> dict:
  path = os.path.join(FIXTURES, name)
  if not os.path.exists(path):
    pytest.fail(f"reference fixture missing: {path} (set MBALCHEMY_FIXTURES)")
  with open(path) as f:
    return json.load(f)


def items_from_trials(trials) -> aenv.Items:
  return aenv.Items(stones=np.array([t["stones"] for t in trials], np.int32),
                    potions=np.array([t["potions"] for t in trials], np.int32))


def random_history(level: str, num_episodes: int, seed: int):
  """Uniform-random rollouts with every state: (states [T+1, B], obs [T+1, B, 39],
  actions [T, B], rewards [T, B], dones [T, B], infos)."""
  params = aenv.make_params(level)

  @jax.jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    obs0, s0 = jax.vmap(aenv.reset, in_axes=(0, None))(jax.random.split(k_reset, num_episodes), params)
    actions = jax.random.randint(k_act, (aenv.EPISODE_LENGTH, num_episodes), 0, params.num_actions)

    def body(s, a):
      o, s, r, d, info = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))(None, s, a, params)
      return s, (s, o, r, d, info)

    _, (states, obs, rewards, dones, infos) = jax.lax.scan(body, s0, actions)
    cat = lambda first, rest: jax.numpy.concatenate([first[None], rest])
    return jax.tree.map(cat, s0, states), cat(obs0, obs), actions, rewards, dones, infos

  return jax.device_get(run(jax.random.key(seed)))
