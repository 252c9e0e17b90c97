"""The policy signature shared by every agent (baselines, oracle, planner).

A `Policy` is a pair of pure, unbatched functions:

    init(params, key, env_params) -> agent_state
    act(params, key, agent_state, obs, reward, t, env_state, env_params) -> (action, agent_state)

`params` is the policy's (unbatched, shared) parameter pytree, e.g. a world
model's weights for a planner; `None` for the baselines. Rollouts pass it
unbatched, so B episodes share one copy.

`obs` float32[39] is the current observation, `reward` float32[] the reward
received for the previous action (0 at the first step), `t` int32[] the number
of steps taken so far in the episode. Rollouts vmap `act` over episodes with
`params` and `t` *unbatched* (all episodes advance in lockstep), so agents may branch on it
with `lax.cond` at no select cost (e.g. plan once per trial). `env_state` is
the true simulator state: only privileged agents (oracles) may read it; an
agent that reads it must say so in its docstring (`Policy.privileged`).

A policy may also give `act_batch(params, keys, agent_states, obs, reward, t, env_states,
env_params)`, the same step for a batch of B episodes (leading [B] on every argument but
`params`, `t` and `env_params`), which rollouts then call instead of the vmapped `act`. It must
play what the vmapped `act` plays; it may share work across the batch (e.g. run a planner's
searches only for the episodes that need one, `agents.planner`).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple


class Policy(NamedTuple):
  """A named pair of pure functions; see the module docstring."""
  name: str
  init: Callable[..., Any]
  act: Callable[..., Any]
  privileged: bool = False  # True if `act` reads the true env state.
  act_batch: Callable[..., Any] | None = None  # The batched `act`, if the policy has one.
