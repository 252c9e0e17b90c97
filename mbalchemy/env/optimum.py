"""The best a trial can give once the chemistry is known (spec §10), as an allocation problem.

Once the chemistry is known, trials are independent and each stone's fate depends only on the
potions it is given:

* a stone worth moving follows a *simple* path in the latent cube (any walk is dominated by the
  simple path it contains); a path is usable iff all its edges are in the graph and costs one
  potion of latent type (k, delta) per edge; paths are grouped by (end vertex, potion
  multiset), and only groups whose end is worth more than staying (max(R(z), 0)) are kept: at
  most 25 groups per start vertex, plus "stay";
* no path uses a potion type more than twice, so for the last stone the remaining counts can
  be capped at 2: V2(c), c in {0,1,2}^6 (729 states);
* the first two stones are enumerated jointly (26 x 26 choices) against the actual counts, the
  third looked up in V2.

`allocate` solves it for any present items (a fresh trial, or the middle of one: used stones
and potions are left out); the exact oracle (`mbalchemy.agents.exact_oracle`) replays its plan, and
the search's "revealed" leaf values (`trial_value`) price a node by it.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import constants as C
from mbalchemy.env.chemistry import GRAPHS

MAX_PATH = 7  # Longest simple path in the 3-cube.
_TIE = 1e-3  # Per potion: below any difference of rewards (integers), above rounding.
SEARCH_OPTIONS = 6  # Groups per stone when `trial_value` prices the leaves of a search.
_CAP = 2      # No simple path uses one potion type more than twice.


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
  edge_ids = np.full((C.NUM_VERTICES, num_paths, MAX_PATH), 3 * C.NUM_VERTICES, np.int32)
  types = np.full((C.NUM_VERTICES, num_paths, MAX_PATH), -1, np.int32)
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
 PATH_TYPES,     # int32[8, P, 7]: latent potion type of each dip; -1 = padding.
 _GROUP_VALUE,   # float32[8, G]: reward of the group's end (>= 0); -inf = no group.
 _GROUP_COUNTS,  # int32[8, G, 6]: potions of each latent type the group uses.
 _GROUP_MEMBERS  # bool[8, G, P]: paths of each group.
 ) = _build_tables()
_CAPPED_STATES = np.array(np.unravel_index(np.arange((_CAP + 1) ** 6), (_CAP + 1,) * 6)).T  # [729, 6]
_STATE_STRIDES = np.array([(_CAP + 1) ** (5 - i) for i in range(6)], np.int32)


class Allocation(NamedTuple):
  """The best use of a trial's present items (one trial, unbatched).

  Attributes:
    best: float32 []: the most reward the items can still give (each stone cashed at the end
      of its path if worth more than 0), ignoring the steps left.
    paths: int32 [3]: each stone's path, an index into `PATH_TYPES[stones[s]]` (0: stay).
    final_value: float32 [3]: each stone's reward at its path's end, floored at 0 (0 for a
      used stone).
  """
  best: chex.Array
  paths: chex.Array
  final_value: chex.Array


def _usable_tables():
  """Per valid graph (`GRAPHS`, 109) and start vertex: each group's value if some path of it
  has all its edges in the graph (-inf if none), and its first such path."""
  edges = np.concatenate([GRAPHS.reshape(len(GRAPHS), -1), np.ones((len(GRAPHS), 1), bool)], 1)
  path_ok = edges[:, _PATH_EDGES].all(-1)                                  # [109, 8, P]
  usable = _GROUP_MEMBERS[None] & path_ok[:, :, None, :]                   # [109, 8, G, P]
  value = np.where(usable.any(-1), _GROUP_VALUE[None], -np.inf).astype(np.float32)
  codes = (GRAPHS.reshape(len(GRAPHS), -1) << np.arange(24)).sum(-1)
  order = np.argsort(codes)
  return (value[order], usable.argmax(-1).astype(np.int32)[order], codes[order].astype(np.int32))


(_USABLE_VALUE,  # float32[109, 8, G]: group value when usable in the graph, else -inf.
 _USABLE_PATH,   # int32[109, 8, G]: the group's first usable path.
 _GRAPH_CODES,   # int32[109]: the graphs' edge bits, sorted (rows of the two tables above).
 ) = _usable_tables()


def _graph_row(edges):
  """Row of `edges` (bool[8, 3], one of the 109 valid graphs) in the usable tables."""
  code = jnp.sum(edges.reshape(-1).astype(jnp.int32) << jnp.arange(24, dtype=jnp.int32))
  return jnp.searchsorted(jnp.asarray(_GRAPH_CODES), code)


def _group_options(row, z, exists):
  """Usable groups from vertex z in graph `row`: (value [G], counts [G, 6], first usable
  path [G]); a used stone (`exists` False) has only "stay", worth 0."""
  value = jnp.asarray(_USABLE_VALUE)[row, z]
  stay_only = jnp.where(jnp.arange(value.shape[0]) == 0, 0.0, -jnp.inf)
  return (jnp.where(exists, value, stay_only), jnp.asarray(_GROUP_COUNTS)[z],
          jnp.asarray(_USABLE_PATH)[row, z])


def _best_options(value, counts, paths, have, k):
  """The stone's k best groups that the potions allow on their own (higher value first, then
  fewer potions), "stay" always kept."""
  alone = jnp.isfinite(value) & jnp.all(counts <= have, -1)
  score = jnp.where(alone, value * 64.0 - counts.sum(-1), -jnp.inf)
  score = jnp.where(jnp.arange(value.shape[0]) == 0, jnp.inf, score)
  _, keep = jax.lax.top_k(score, k)
  return value[keep], counts[keep], paths[keep]


def allocate(chemistry, stones, potions, stone_exists=None, potion_exists=None,
             options: int | None = None) -> Allocation:
  """The optimal allocation of the present potions to the present stones.

  Args:
    chemistry: the episode's `Chemistry` (its edges one of the 109 valid `GRAPHS`).
    stones: int32[3] latent vertices; potions: int32[12] latent potion types.
    stone_exists, potion_exists: bool[3], bool[12] (None: all present, a fresh trial).
    options: None: exact (every group). k: each stone keeps only its k best groups by value,
      then fewest potions ("stay" among them), and the k^3 triples are enumerated: ~20x
      cheaper at k = 6, and the optimum whenever it uses such groups (inside a search, where
      it prices every leaf).
  """
  stone_exists = jnp.ones(C.NUM_STONES, bool) if stone_exists is None else stone_exists
  present = potions if potion_exists is None else jnp.where(potion_exists, potions, -1)
  have = jnp.sum(jax.nn.one_hot(present, C.NUM_POTION_TYPES, dtype=jnp.int32), axis=0)  # [6]
  row = _graph_row(chemistry.edges)
  opts = [_group_options(row, stones[s], stone_exists[s]) for s in range(3)]
  if options is not None:
    opts = [_best_options(*o, have, options) for o in opts]
  # Ties (equal reward) go to the allocation with the fewest dips: a shorter plan.
  worth = [o[0] for o in opts]
  (v0, c0, p0), (v1, c1, p1), (v2, c2, p2) = [(v - _TIE * c.sum(-1), c, p) for v, c, p in opts]
  if options is not None:
    used = c0[:, None, None] + c1[None, :, None] + c2[None, None, :]           # [k, k, k, 6]
    total = v0[:, None, None] + v1[None, :, None] + v2[None, None, :]
    total = jnp.where(jnp.all(used <= have, -1), total, -jnp.inf)
    g = jnp.unravel_index(jnp.argmax(total), total.shape)
    return _allocation(worth, (p0, p1, p2), g)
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
  return _allocation(worth, (p0, p1, p2), (g0, g1, choice2[state[g0, g1]]))


def _allocation(worth, paths, groups) -> Allocation:
  final = jnp.stack([w[g] for w, g in zip(worth, groups)])
  return Allocation(best=final.sum(), paths=jnp.stack([p[g] for p, g in zip(paths, groups)]),
                    final_value=final)


def trial_value(state, discount: float, options: int | None = SEARCH_OPTIONS,
                alloc: Allocation | None = None) -> chex.Array:
  """float32 []: the discounted return of the rest of the trial from `state` if the chemistry
  is known: the optimal allocation's dips (one per step), then its positive stones cashed
  best first, discounted from the state's step.

  Cashing the present positive stones now (best first, while steps remain) is the other
  candidate: the value is the better of the two that fits in the steps left, so it is the
  return of a plan that can be carried out (the optimum when the discount is 1 and the
  optimal plan fits).

  Args:
    state: an `mbalchemy.env.EnvState` (its chemistry, present items and step).
    discount: gamma.
    options: `allocate`'s options (None: exact).
    alloc: the state's `allocate(..., options)`, when the caller has it already.
  """
  if alloc is None:
    alloc = allocate(state.chemistry, state.stones, state.potions, state.stone_exists,
                     state.potion_exists, options)
  planned, now = plan_or_cash_now(state, alloc, discount)
  return jnp.maximum(planned, now).astype(jnp.float32)


def plan_or_cash_now(state, alloc: Allocation, discount: float):
  """The two candidates of `trial_value` from `state` with its allocation `alloc`: (the
  discounted return of the allocation's dips, one per step, then its positive stones cashed
  best first, if they all fit in the steps left, else -inf; that of cashing the present positive
  stones now, best first)."""
  left = steps_left(state.t)
  dips = jnp.sum(jnp.asarray(PATH_TYPES)[state.stones, alloc.paths] >= 0)
  fits = dips + jnp.sum(alloc.final_value > 0) <= left  # A used stone's final value is 0.
  planned = jnp.where(fits, cash_in_return(alloc.final_value, dips, left, discount), -jnp.inf)
  return planned, cash_in_return(present_stone_rewards(state), 0, left, discount)


def steps_left(t) -> chex.Array:
  """int32 []: the steps of the trial that remain at step t (20 at a trial's first step)."""
  return (t // C.STEPS_PER_TRIAL + 1) * C.STEPS_PER_TRIAL - t


def present_stone_rewards(state) -> chex.Array:
  """float32 [3]: the reward each present stone would give in the cauldron now (0 if used)."""
  return jnp.where(state.stone_exists, jnp.asarray(C.VERTEX_REWARD, jnp.float32)[state.stones],
                   0.0)


def cash_in_return(rewards, first_step, steps_left_, discount: float) -> chex.Array:
  """float32 []: the discounted return of cashing the positive `rewards` [3], best first, one
  a step from `first_step` on (steps counted from now), those that fit in `steps_left_`."""
  rewards = -jnp.sort(-jnp.maximum(rewards, 0.0))
  at = first_step + jnp.arange(C.NUM_STONES)
  return jnp.sum(jnp.where((at < steps_left_) & (rewards > 0),
                           discount ** at.astype(jnp.float32) * rewards, 0.0))
