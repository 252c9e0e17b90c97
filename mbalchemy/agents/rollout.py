"""Running policies on the simulator: random chemistries or fixed episodes.

`rollout` is one jitted `lax.scan` over the 200 steps of a batch of episodes
in lockstep (`act` vmapped with the step counter unbatched). The drivers
`evaluate_random` / `evaluate_fixed` split large runs into batches, show a
progress bar and return per-episode and per-trial returns.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from flax import struct

from mbalchemy.agents.base import Policy
from mbalchemy.env import alchemy
from mbalchemy.env import constants as C
from mbalchemy.env.levels import EnvParams


@struct.dataclass
class EpisodeResults:
  trial_returns: chex.Array  # float32[B, 10]: reward collected in each trial.
  actions: chex.Array        # int32[B, 200]

  @property
  def returns(self):
    """float32[B]: episode returns."""
    return self.trial_returns.sum(-1)


@functools.partial(jax.jit, static_argnames=("policy", "env_params"))
def rollout(policy: Policy, key: chex.PRNGKey, states: alchemy.EnvState,
            env_params: EnvParams, policy_params=None) -> EpisodeResults:
  """Plays a batch of episodes from their initial states to the end.

  Args:
    policy: the `Policy` (static: each policy compiles once).
    key: PRNG key for the policy.
    states: batched initial `EnvState` (leaves lead with [B]).
    env_params: static `EnvParams`.
    policy_params: the policy's parameters (shared by all episodes), or None.

  Returns:
    `EpisodeResults` of the B episodes.
  """
  batch = states.t.shape[0]
  k_init, k_run = jax.random.split(key)
  agent_states = jax.vmap(policy.init, in_axes=(None, 0, None))(
      policy_params, jax.random.split(k_init, batch), env_params)
  obs = jax.vmap(alchemy.observation, in_axes=(0, None))(states, env_params)
  act = jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
  env_step = jax.vmap(alchemy.step, in_axes=(None, 0, 0, None))

  def body(carry, t):
    states, agent_states, obs, reward, trial_returns = carry
    keys = jax.random.split(jax.random.fold_in(k_run, t), batch)
    action, agent_states = act(policy_params, keys, agent_states, obs, reward, t, states, env_params)
    trial = states.trial
    obs, new_states, reward, _, _ = env_step(None, states, action, env_params)
    trial_returns = trial_returns + jax.nn.one_hot(trial, C.NUM_TRIALS) * reward[:, None]
    return (new_states, agent_states, obs, reward, trial_returns), action

  init = (states, agent_states, obs, jnp.zeros(batch, jnp.float32),
          jnp.zeros((batch, C.NUM_TRIALS), jnp.float32))
  (_, _, _, _, trial_returns), actions = jax.lax.scan(body, init, jnp.arange(C.EPISODE_LENGTH))
  return EpisodeResults(trial_returns=trial_returns, actions=actions.T)


def _run_batches(policy, key, env_params, make_states, num_episodes, batch_size, progress,
                 policy_params):
  results = []
  starts = range(0, num_episodes, batch_size)
  for i, start in enumerate(tqdm.tqdm(starts, desc=policy.name, unit="batch", disable=not progress)):
    n = min(batch_size, num_episodes - start)
    results.append(jax.device_get(rollout(policy, jax.random.fold_in(key, i), make_states(start, n),
                                          env_params, policy_params)))
  return jax.tree.map(lambda *x: np.concatenate(x), *results)


def evaluate_random(policy: Policy, key: chex.PRNGKey, env_params: EnvParams, num_episodes: int,
                    batch_size: int = 1000, progress: bool = False,
                    policy_params=None) -> EpisodeResults:
  """Runs `policy` on `num_episodes` episodes drawn from the level's prior.

  Episode i's chemistry and items depend only on (key, i), not on the batch size.
  """
  if num_episodes < 1:
    raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
  k_env, k_policy = jax.random.split(key)
  reset = jax.jit(jax.vmap(alchemy.reset, in_axes=(0, None)), static_argnums=1)

  def make_states(start, n):
    keys = jax.vmap(lambda i: jax.random.fold_in(k_env, i))(jnp.arange(start, start + n))
    return reset(keys, env_params)[1]

  return _run_batches(policy, k_policy, env_params, make_states, num_episodes, batch_size, progress,
                      policy_params)


def evaluate_fixed(policy: Policy, key: chex.PRNGKey, env_params: EnvParams, chemistry, items,
                   batch_size: int = 1000, progress: bool = False,
                   policy_params=None) -> EpisodeResults:
  """Runs `policy` on fixed episodes (batched `Chemistry` and `Items`, e.g. the evaluation set)."""
  num_episodes = int(items.stones.shape[0])
  reset = jax.jit(jax.vmap(alchemy.reset_fixed, in_axes=(0, 0, None)), static_argnums=2)

  def make_states(start, n):
    take = lambda tree: jax.tree.map(lambda x: x[start:start + n], tree)
    return reset(take(chemistry), take(items), env_params)[1]

  return _run_batches(policy, key, env_params, make_states, num_episodes, batch_size, progress,
                      policy_params)
