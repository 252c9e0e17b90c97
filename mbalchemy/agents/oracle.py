"""Exact trial-wise oracle: knows the chemistry, maximises each trial's reward.

Once the chemistry is known, trials are independent and each stone's fate
depends only on the potions it is given, so a trial's optimum is an
allocation problem (spec §10):

* a stone worth moving follows a *simple* path in the latent cube (any walk is
  dominated by the simple path it contains); a path is usable iff all its
  edges are in the graph and costs one potion of latent type (k, delta) per
  edge; paths are grouped by (end vertex, potion multiset), and only groups
  whose end is worth more than staying (max(R(z), 0)) are kept: at most 25
  groups per start vertex, plus "stay";
* no path uses a potion type more than twice, so for the last stone the
  remaining counts can be capped at 2: V2(c), c in {0,1,2}^6 (729 states);
* the first two stones are enumerated jointly (26 x 26 choices) against the
  actual counts, the third looked up in V2.

The optimal plan (dips along the chosen paths, then cashing every positive
stone) is computed once per trial (under a `lax.cond` on the shared step
counter) and replayed step by step: the simulator is deterministic given the
chemistry. Privileged: reads the true env state.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbalchemy.agents.base import Policy
from mbalchemy.agents.baselines import stone_action
from mbalchemy.env import constants as C

_MAX_PATH = 7  # Longest simple path in the 3-cube.
_CAP = 2       # No simple path uses one potion type more than twice.


def _simple_paths(start):
  paths = []

  def extend(path):
    paths.append(list(path))
    for k in range(C.NUM_AXES):
      nxt = path[-1] ^ (1 << k)
      if nxt not in path:
        extend(path + [nxt])

  extend([start])
  return paths


def _build_tables():
  """Per start vertex: paths (edges, potion types) and their useful groups."""
  paths_by_start = [_simple_paths(z) for z in range(C.NUM_VERTICES)]
  num_paths = max(len(p) for p in paths_by_start)
  edge_ids = np.full((C.NUM_VERTICES, num_paths, _MAX_PATH), 3 * C.NUM_VERTICES, np.int32)
  types = np.full((C.NUM_VERTICES, num_paths, _MAX_PATH), -1, np.int32)
  groups = []
  for z, paths in enumerate(paths_by_start):
    keyed = {}
    stay = max(C.VERTEX_REWARD[z], 0.0)
    for i, path in enumerate(paths):
      counts = np.zeros(C.NUM_POTION_TYPES, np.int32)
      for j, (u, v) in enumerate(zip(path, path[1:])):
        k = int(np.log2(u ^ v))
        latent = 2 * k + ((v >> k) & 1)
        edge_ids[z, i, j] = 3 * u + k
        types[z, i, j] = latent
        counts[latent] += 1
      if i == 0 or C.VERTEX_REWARD[path[-1]] > stay:
        keyed.setdefault((path[-1], tuple(counts)), []).append(i)
    groups.append(list(keyed.items()))  # Path 0 (stay) is group 0.
  num_groups = max(len(g) for g in groups)
  value = np.full((C.NUM_VERTICES, num_groups), -np.inf, np.float32)
  counts = np.zeros((C.NUM_VERTICES, num_groups, C.NUM_POTION_TYPES), np.int32)
  members = np.zeros((C.NUM_VERTICES, num_groups, num_paths), bool)
  for z, zgroups in enumerate(groups):
    for g, ((end, cnt), idx) in enumerate(zgroups):
      value[z, g] = max(C.VERTEX_REWARD[end], 0.0)
      counts[z, g] = cnt
      members[z, g, idx] = True
  assert counts.max() <= _CAP
  return edge_ids, types, value, counts, members


(_PATH_EDGES,    # int32[8, P, 7]: flat edge id 3 * vertex + axis; 24 = padding.
 _PATH_TYPES,    # int32[8, P, 7]: latent potion type of each dip; -1 = padding.
 _GROUP_VALUE,   # float32[8, G]: reward of the group's end (>= 0); -inf = no group.
 _GROUP_COUNTS,  # int32[8, G, 6]: potions of each latent type the group uses.
 _GROUP_MEMBERS  # bool[8, G, P]: paths of each group.
 ) = _build_tables()
_CAPPED_STATES = np.array(np.unravel_index(np.arange((_CAP + 1) ** 6), (_CAP + 1,) * 6)).T  # [729, 6]
_STATE_STRIDES = np.array([(_CAP + 1) ** (5 - i) for i in range(6)], np.int32)


@struct.dataclass
class OraclePlan:
  actions: chex.Array  # int32[20]: the current trial's actions, by step in trial.


def _group_options(chemistry, z):
  """Usable groups from vertex z: (value [G], counts [G, 6], first usable path [G])."""
  edges = jnp.concatenate([chemistry.edges.reshape(-1), jnp.ones(1, bool)])
  path_ok = jnp.all(edges[jnp.asarray(_PATH_EDGES)[z]], axis=-1)        # [P]
  usable = jnp.asarray(_GROUP_MEMBERS)[z] & path_ok                      # [G, P]
  value = jnp.where(usable.any(-1), jnp.asarray(_GROUP_VALUE)[z], -jnp.inf)
  return value, jnp.asarray(_GROUP_COUNTS)[z], jnp.argmax(usable, axis=-1)


def trial_plan(chemistry, stones, potions, env_params):
  """Optimal action sequence for a fresh trial.

  Args:
    chemistry: the episode's `Chemistry`.
    stones: int32[3] latent vertices; potions: int32[12] latent potion types.
    env_params: `EnvParams` (for the action layout).

  Returns:
    (actions int32[20] padded with no-ops, the trial's optimal reward float32[]).
  """
  have = jnp.sum(jax.nn.one_hot(potions, C.NUM_POTION_TYPES, dtype=jnp.int32), axis=0)  # [6]
  (v0, c0, p0), (v1, c1, p1), (v2, c2, p2) = [_group_options(chemistry, stones[s]) for s in range(3)]
  # Last stone: best group for every capped remaining count.
  fits2 = jnp.all(c2[None] <= jnp.asarray(_CAPPED_STATES)[:, None], axis=-1)   # [729, G]
  best2 = jnp.where(fits2, v2[None], -jnp.inf)
  value2, choice2 = best2.max(-1), best2.argmax(-1)
  # First two stones: every pair of groups against the actual counts.
  used = c0[:, None] + c1[None, :]                                               # [G, G, 6]
  left = have - used
  state = jnp.minimum(left, _CAP) @ jnp.asarray(_STATE_STRIDES)
  total = v0[:, None] + v1[None, :] + value2[jnp.clip(state, 0, _CAPPED_STATES.shape[0] - 1)]
  total = jnp.where(jnp.all(left >= 0, -1), total, -jnp.inf)
  g0, g1 = jnp.unravel_index(jnp.argmax(total), total.shape)
  g2 = choice2[state[g0, g1]]
  best = total[g0, g1]

  # Dips: the chosen paths' potion types, compacted in stone order.
  path_ids = jnp.stack([p0[g0], p1[g1], p2[g2]])                                # [3]
  dip_types = jnp.asarray(_PATH_TYPES)[stones, path_ids].reshape(-1)            # [21]
  dip_stone = jnp.repeat(jnp.arange(3), _MAX_PATH)
  is_dip = dip_types >= 0
  order = jnp.argsort(~is_dip, stable=True)
  dip_types, dip_stone, is_dip = dip_types[order], dip_stone[order], is_dip[order]
  # The r-th dip of type l uses the r-th slot holding l.
  same_before = jnp.tril(dip_types[:, None] == dip_types[None, :], -1).sum(-1)   # [21]
  slot_rank = jnp.cumsum(potions[None, :] == dip_types[:, None], axis=-1) - 1   # [21, 12]
  slot = jnp.argmax((potions[None, :] == dip_types[:, None]) & (slot_rank == same_before[:, None]), -1)
  dips = jnp.where(is_dip, stone_action(dip_stone, slot, env_params), -1)
  # Then cash every stone whose final vertex is worth more than 0.
  final_value = jnp.stack([v0[g0], v1[g1], v2[g2]])
  cash = jnp.where(final_value > 0, stone_action(jnp.arange(3), -1, env_params), -1)
  plan = jnp.concatenate([dips, cash])                                           # [24]
  plan = plan[jnp.argsort(plan < 0, stable=True)][:C.STEPS_PER_TRIAL]
  noop = int(env_params.end_trial_action)
  return jnp.where(plan < 0, noop, plan).astype(jnp.int32), best


def _init(params, key, env_params):
  del params, key, env_params
  return OraclePlan(actions=jnp.zeros(C.STEPS_PER_TRIAL, jnp.int32))


def _act(params, key, agent_state, obs, reward, t, env_state, env_params):
  del params, key, obs, reward
  step_in_trial = t % C.STEPS_PER_TRIAL

  def replan(_):
    actions, _ = trial_plan(env_state.chemistry, env_state.stones, env_state.potions, env_params)
    return OraclePlan(actions=actions)

  agent_state = jax.lax.cond(step_in_trial == 0, replan, lambda s: s, agent_state)
  return agent_state.actions[step_in_trial], agent_state


oracle = Policy(name="oracle", init=_init, act=_act, privileged=True)
