"""The learned world model as mctx recurrent functions: the reference that `bench_search.py`
times our tree search against (`mctx.stochastic_muzero_policy`, an optional extra).

mctx's recurrent functions see only a node's own embedding, so each embedding carries the keys
and values of its whole path (up to `config.path_length` tokens), and every node stores them
twice (its state and afterstate embeddings); our tree stores each token's once. One simulation
runs the Transformer once on its new token, over the root context and the path, and draws the K
outcomes of its chance node (`config.num_samples`) as our expansion does. Values and priors are
zero, as in the search as printed.
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mbalchemy import model as wm
from mbalchemy.env import constants
from mbalchemy.search import action_selection
from mbalchemy.search.models import learned

MISSING = ("mctx is not installed (benchmark-only extra: pip install -e '.[bench]'); its "
           "columns are skipped (--nomctx leaves them out without this line)")


class State(NamedTuple):
  """A decision node's embedding."""
  obs: jax.Array  # [B, 39] int8
  reward: jax.Array  # [B] int8
  path_kv: jax.Array  # [B, D, layers, 2, H, Dh]
  depth: jax.Array  # [B] int32


class Afterstate(NamedTuple):
  """A chance node's embedding: the path with its new token, and the K outcomes drawn."""
  path_kv: jax.Array  # [B, D, layers, 2, H, Dh], the new token included
  depth: jax.Array  # [B] int32
  obs: jax.Array  # [B, K, 39] int8, the K samples
  reward: jax.Array  # [B, K] int8


def available() -> bool:
  """Whether mctx can be imported."""
  try:
    importlib.import_module("mctx")
  except ImportError:
    return False
  return True


def root_state(net, config, obs, rew) -> State:
  """The embedding of B roots whose last observation and reward are floats `obs` [B, 39] and
  `rew` [B] (the root context travels in the policy's params)."""
  batch = obs.shape[0]
  return State(obs=jnp.asarray(wm.encode_obs_checked(obs), jnp.int8),
               reward=jnp.asarray(wm.encode_reward_checked(rew), jnp.int8),
               path_kv=jnp.zeros((batch, config.path_length) + net.config.token_kv_shape,
                                 jnp.dtype(net.config.dtype)),
               depth=jnp.zeros((batch,), jnp.int32))


def node_bytes(net, config) -> int:
  """Embedding bytes per mctx node (state + afterstate; the path KVs dominate)."""
  kv = config.path_length * net.config.token_kv_bytes()
  return 2 * kv + 39 * (1 + config.num_samples) + 64


def policy_fn(net, config):
  """`policy((world-model params, root contexts), key, root_state, num_simulations)`: mctx's
  stochastic MuZero search of B roots with the learned model, K outcomes per chance node."""
  import mctx  # pylint: disable=import-outside-toplevel  (benchmark-only extra)

  path_len, num_samples = config.path_length, config.num_samples

  def decision_fn(params, key, action, state: State):
    wm_params, context = params
    batch = action.shape[0]

    def one(k, ctx, obs, reward, a, path, depth):
      mask = jnp.arange(path_len) < depth
      e, token_kv = learned.tree_step(net, wm_params, obs, reward, a, ctx, path, mask, depth)
      o, r = wm.sample_next(net, wm_params, k, e, num_samples)
      w = action_selection.merge_weights(learned.merge_codes(o, r), wm.decode_reward(r))
      path = jax.lax.dynamic_update_index_in_dim(path, token_kv.astype(path.dtype),
                                                 jnp.minimum(depth, path_len - 1), 0)
      return path, depth + 1, o.astype(jnp.int8), r.astype(jnp.int8), w

    path, depth, o, r, w = jax.vmap(one)(jax.random.split(key, batch), context, state.obs,
                                         state.reward, action, state.path_kv, state.depth)
    logits = jnp.where(w > 0, jnp.log(jnp.maximum(w, 1).astype(jnp.float32)), -jnp.inf)
    out = mctx.DecisionRecurrentFnOutput(chance_logits=logits,
                                         afterstate_value=jnp.zeros((batch,), jnp.float32))
    return out, Afterstate(path, depth, o, r)

  def chance_fn(params, key, outcome, after: Afterstate):
    del params, key
    batch = outcome.shape[0]
    idx = jnp.arange(batch)
    reward = after.reward[idx, outcome]
    out = mctx.ChanceRecurrentFnOutput(
        action_logits=jnp.zeros((batch, constants.NUM_ACTIONS), jnp.float32),
        value=jnp.zeros((batch,), jnp.float32), reward=wm.decode_reward(reward),
        discount=jnp.full((batch,), config.discount, jnp.float32))
    return out, State(after.obs[idx, outcome], reward, after.path_kv, after.depth)

  def policy(params, key, root: State, num_simulations):
    batch = root.depth.shape[0]
    out = mctx.RootFnOutput(prior_logits=jnp.zeros((batch, constants.NUM_ACTIONS)),
                            value=jnp.zeros((batch,)), embedding=root)
    return mctx.stochastic_muzero_policy(
        params, key, out, decision_fn, chance_fn, num_simulations=num_simulations,
        max_depth=2 * path_len, dirichlet_fraction=0.0, temperature=config.temperature)

  return policy


def sharded_policy_fn(policy, mesh):
  """`policy` with its B searches split over the `data` axis of `mesh` (the world-model params
  replicated, the root contexts, keys and roots split)."""
  spec = jax.sharding.PartitionSpec("data")

  def sharded(params, key, root: State, num_simulations):
    wm_params, context = params
    keys = jax.random.split(key, mesh.size)
    one = lambda p, c, k, r: policy((p, c), k[0], r, num_simulations)
    return jax.shard_map(one, mesh=mesh, in_specs=(jax.sharding.PartitionSpec(), spec, spec, spec),
                         out_specs=spec, check_vma=False)(wm_params, context, keys, root)

  return sharded
