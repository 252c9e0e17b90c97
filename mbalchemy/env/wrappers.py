"""Auto-reset for data generation and long rollouts.

Two forms of the same rule (when an episode ends, the returned observation is
the first one of a fresh episode; the terminal observation is kept in
`info["terminal_obs"]`):

* `auto_reset_step`: unbatched; composes with `vmap`, but then the reset is
  computed for every env at every step (a select).
* `batched_auto_reset_step`: takes a batch and resets under one `lax.cond`
  on "any episode ended", so reset work happens only on the steps where some
  episode ends (every 200th step for lockstep batches). Prefer it for speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mbalchemy.env import alchemy


def _select(done, if_true, if_false):
  def pick(a, b):
    mask = jnp.reshape(done, done.shape + (1,) * (a.ndim - done.ndim))
    return jnp.where(mask, a, b)
  return jax.tree.map(pick, if_true, if_false)


def auto_reset_step(key, state, action, params):
  """`alchemy.step`, then a fresh `alchemy.reset(key')` if the episode ended."""
  k_step, k_reset = jax.random.split(key)
  terminal_obs, state, reward, done, info = alchemy.step(k_step, state, action, params)
  state = _select(done, alchemy.reset(k_reset, params)[1], state)
  info = dict(info, terminal_obs=terminal_obs)
  return alchemy.observation(state, params), state, reward, done, info


def batched_auto_reset_step(key, states, actions, params):
  """Batched auto-reset step.

  Args:
    key: ONE PRNG key for the whole batch (split per env only when resetting).
    states: batched `EnvState` [B, ...]; actions: int32[B]; params: `EnvParams`.

  Returns:
    (obs [B, 39], states, reward [B], done [B], info) as `auto_reset_step`.
  """
  terminal_obs, states, reward, done, info = jax.vmap(alchemy.step, in_axes=(None, 0, 0, None))(
      None, states, actions, params)

  def reset_done(states):
    reset_keys = jax.random.split(key, done.shape[0])
    return _select(done, jax.vmap(alchemy.reset, in_axes=(0, None))(reset_keys, params)[1], states)

  # Only the state goes through the cond: the observation is recomputed after
  # it (an observation inside the cond's operand defeats XLA fusion, ~4x slower).
  states = jax.lax.cond(jnp.any(done), reset_done, lambda s: s, states)
  obs = jax.vmap(alchemy.observation, in_axes=(0, None))(states, params)
  return obs, states, reward, done, dict(info, terminal_obs=terminal_obs)
