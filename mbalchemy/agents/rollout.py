"""Running policies on the simulator: random chemistries or fixed episodes.

`rollout` is one jitted `lax.scan` over the 200 steps of a batch of episodes
in lockstep (`act` vmapped with the step counter unbatched). `rollout_on_mesh`
splits a batch of any size over the local devices. The drivers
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
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mbalchemy import sharding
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


@functools.partial(jax.jit, static_argnames=("policy", "env_params", "mesh"))
def rollout(policy: Policy, key: chex.PRNGKey, states: alchemy.EnvState,
            env_params: EnvParams, policy_params=None, mesh: Mesh | None = None) -> EpisodeResults:
  """Plays a batch of episodes from their initial states to the end.

  All per-episode keys are drawn up front (`jax.random.split`, whose i-th key
  does not depend on the count under JAX's default partitionable threefry), so
  episode b's randomness depends only on (key, b): the episodes can be split
  over devices or padded without changing any result.

  Args:
    policy: the `Policy` (static: each policy compiles once).
    key: PRNG key for the policy.
    states: batched initial `EnvState` (leaves lead with [B]).
    env_params: static `EnvParams`.
    policy_params: the policy's parameters (shared by all episodes), or None.
    mesh: optional device `Mesh` (static). With more than one device the
      episodes are split over all its axes with `jax.shard_map` (B divisible by
      its size): each device plays its own episodes with no communication, and
      the results equal those of one device.

  Returns:
    `EpisodeResults` of the B episodes.
  """
  batch = states.t.shape[0]
  k_init, k_run = jax.random.split(key)
  init_keys = jax.random.split(k_init, batch)
  step_keys = jax.vmap(lambda t: jax.random.split(jax.random.fold_in(k_run, t), batch))(
      jnp.arange(C.EPISODE_LENGTH))  # [200, B]
  play = functools.partial(_play, policy, env_params)
  if mesh is not None and mesh.size > 1:
    if batch % mesh.size:
      raise ValueError(f"rollout: batch {batch} is not divisible by the {mesh.size} devices "
                       "of the mesh.")
    episodes = P(mesh.axis_names)
    # check_vma=False: the policies' loops start from device-invariant carries (e.g. a
    # fresh tree) that become per-device; no collective is ever needed.
    play = jax.shard_map(play, mesh=mesh,
                         in_specs=(P(), episodes, P(None, mesh.axis_names), episodes),
                         out_specs=episodes, check_vma=False)
  return play(policy_params, init_keys, step_keys, states)


def _play(policy, env_params, policy_params, init_keys, step_keys, states) -> EpisodeResults:
  """`rollout`'s body on (a shard of) the batch; keys `[B]` and `[200, B]`."""
  batch = states.t.shape[0]
  agent_states = jax.vmap(policy.init, in_axes=(None, 0, None))(policy_params, init_keys,
                                                                 env_params)
  obs = jax.vmap(alchemy.observation, in_axes=(0, None))(states, env_params)
  act = policy.act_batch or jax.vmap(policy.act, in_axes=(None, 0, 0, 0, 0, None, 0, None))
  env_step = jax.vmap(alchemy.step, in_axes=(None, 0, 0, None))

  def body(carry, xs):
    t, keys = xs
    states, agent_states, obs, reward, trial_returns = carry
    action, agent_states = act(policy_params, keys, agent_states, obs, reward, t, states, env_params)
    trial = states.trial
    obs, new_states, reward, _, _ = env_step(None, states, action, env_params)
    trial_returns = trial_returns + jax.nn.one_hot(trial, C.NUM_TRIALS) * reward[:, None]
    return (new_states, agent_states, obs, reward, trial_returns), action

  init = (states, agent_states, obs, jnp.zeros(batch, jnp.float32),
          jnp.zeros((batch, C.NUM_TRIALS), jnp.float32))
  xs = (jnp.arange(C.EPISODE_LENGTH), step_keys)
  (_, _, _, _, trial_returns), actions = jax.lax.scan(body, init, xs)
  return EpisodeResults(trial_returns=trial_returns, actions=actions.T)


def rollout_on_mesh(policy: Policy, key: chex.PRNGKey, states: alchemy.EnvState,
                    env_params: EnvParams, policy_params=None,
                    mesh: Mesh | None = None) -> EpisodeResults:
  """`rollout` of a batch of any size split over `mesh` (default: all local devices).

  The batch is padded to a multiple of the device count with copies of its first episode and
  the padding is dropped; episode b's keys do not depend on the batch size (`rollout`), so
  the results equal those of one device. Returns host (numpy) arrays.
  """
  mesh = mesh or sharding.data_mesh()
  batch = int(states.t.shape[0])
  padded = -(-batch // mesh.size) * mesh.size
  if padded != batch:
    states = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], padded - batch, 0)]),
                          states)
  replicated = sharding.replicated(mesh)
  states = jax.device_put(states, NamedSharding(mesh, P(mesh.axis_names)))
  res = rollout(policy, jax.device_put(key, replicated), states, env_params,
                jax.device_put(policy_params, replicated), mesh=mesh)
  return jax.tree.map(lambda x: np.asarray(x)[:batch], jax.device_get(res))


def _run_batches(policy, key, env_params, make_states, num_episodes, batch_size, progress,
                 policy_params, mesh):
  results = []
  starts = range(0, num_episodes, batch_size)
  for i, start in enumerate(tqdm.tqdm(starts, desc=policy.name, unit="batch", disable=not progress)):
    n = min(batch_size, num_episodes - start)
    results.append(rollout_on_mesh(policy, jax.random.fold_in(key, i), make_states(start, n),
                                   env_params, policy_params, mesh))
  return jax.tree.map(lambda *x: np.concatenate(x), *results)


# Batched resets, jitted once per process: a `jax.jit` made inside a call compiles again at each
# call (one per evaluation row of a sweep).
reset_batch = jax.jit(jax.vmap(alchemy.reset, in_axes=(0, None)), static_argnums=1)
reset_fixed_batch = jax.jit(jax.vmap(alchemy.reset_fixed, in_axes=(0, 0, None)), static_argnums=2)


def evaluate_random(policy: Policy, key: chex.PRNGKey, env_params: EnvParams, num_episodes: int,
                    batch_size: int = 1000, progress: bool = False,
                    policy_params=None, mesh: Mesh | None = None) -> EpisodeResults:
  """Runs `policy` on `num_episodes` episodes drawn from the level's prior, each batch split
  over `mesh` (default: all local devices; `rollout_on_mesh`).

  Episode i's chemistry and items depend only on (key, i), not on the batch size.
  """
  if num_episodes < 1:
    raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
  k_env, k_policy = jax.random.split(key)
  reset = reset_batch

  def make_states(start, n):
    keys = jax.vmap(lambda i: jax.random.fold_in(k_env, i))(jnp.arange(start, start + n))
    return reset(keys, env_params)[1]

  return _run_batches(policy, k_policy, env_params, make_states, num_episodes, batch_size, progress,
                      policy_params, mesh)


def evaluate_fixed(policy: Policy, key: chex.PRNGKey, env_params: EnvParams, chemistry, items,
                   batch_size: int = 1000, progress: bool = False,
                   policy_params=None, mesh: Mesh | None = None) -> EpisodeResults:
  """Runs `policy` on fixed episodes (batched `Chemistry` and `Items`, e.g. the evaluation set),
  each batch split over `mesh` (default: all local devices; `rollout_on_mesh`)."""
  num_episodes = int(items.stones.shape[0])
  reset = reset_fixed_batch

  def make_states(start, n):
    take = lambda tree: jax.tree.map(lambda x: x[start:start + n], tree)
    return reset(take(chemistry), take(items), env_params)[1]

  return _run_batches(policy, key, env_params, make_states, num_episodes, batch_size, progress,
                      policy_params, mesh)
