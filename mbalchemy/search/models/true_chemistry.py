"""The true-chemistry `SearchModel`: the real simulator with the episode's chemistry.

The decision payload is the full `mbalchemy.env.EnvState` of the history. The
model knows the chemistry and the items of the current trial (both visible or
fixed for the episode) but must not know the items of later trials: before
every sample it redraws them with `resample_future_items`, so at a trial
boundary the K samples show K independent draws of the next trial's items,
while inside a trial (deterministic dynamics) they coincide and are merged
into one child of weight K. Samples are merged on the next observation (and
reward), i.e. on the history, which is the state of the planning MDP.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mbalchemy import env as aenv
from mbalchemy.env import optimum
from mbalchemy.search import protocol
from mbalchemy.search.models import alchemy


@functools.lru_cache(maxsize=None)
def true_chemistry_model(env_params: aenv.EnvParams, distinct_only: bool = True,
                 value_discount: float | None = None) -> protocol.SearchModel:
  """A `SearchModel` that simulates with `mbalchemy.env.step`.

  Cached: equal `env_params` give the same object, so jitted searches are reused.

  Args:
    env_params: the level's static `EnvParams` (closed over; pass `params=()`
      to `search`).
    distinct_only: restrict the search to `mbalchemy.env.actions.distinct_actions`
      (no certain no-ops, one potion per colour; the default, as in every planner); False:
      every action.
    value_discount: if given, each expansion also gives each child's value, the optimum
      of the rest of its trial at this discount (`mbalchemy.env.optimum.trial_value`), for
      `SearchConfig.leaf_value="revealed"` (`search.values.model_value_discount`).

  Returns:
    A `SearchModel` with |A| = `env_params.num_actions`, decision payload
    `EnvState`, no chance payload and no root context. Children are marked
    terminal when the simulator reports `done`.
  """

  def expand(params, key, root_context, node: protocol.NodeView, action,
             num_samples: int) -> protocol.Expansion:
    del params, root_context

    def sample(k):
      state = aenv.resample_future_items(k, node.payload, env_params)
      # `step` is deterministic and ignores its key; reusing k costs nothing.
      obs, state, reward, done, _ = aenv.step(k, state, action, env_params)
      return state, reward, obs, done

    states, rewards, obs, done = jax.vmap(sample)(jax.random.split(key, num_samples))
    values = (None if value_discount is None else
              jax.vmap(lambda s: optimum.trial_value(s, value_discount))(states))
    return protocol.Expansion(child_payloads=states,
                              rewards=rewards.astype(jnp.float32),
                              chance_payload=(), merge_keys=obs, terminal=done, values=values)

  return alchemy.search_model(expand, protocol.no_chance_payload,
                              lambda state: aenv.observation(state, env_params), distinct_only,
                              env_params.num_actions)

def true_chemistry_root(states: aenv.EnvState) -> protocol.Root:
  """`Root` of a batch of real episode states (leading axis B); the model knows the chemistry,
  so every root's support is 1."""
  step = jnp.asarray(states.t, jnp.int32)
  return protocol.Root(payload=states, step=step, context=(), support=jnp.ones_like(step))
