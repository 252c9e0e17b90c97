"""The backup of Algorithm 1 along one selected path, and the Bellman (max) backup.

A backup climbs the path from the new chance node (level L = `Path.depth`) to the root and
returns the new statistics of the chance nodes on it (and, for the max backup, of the decision
nodes) as one `Update`; `apply` writes them into the tree with O(D) scatters, so an
expansion's cost does not depend on the tree's size. `backup_of` picks the search's backup:
the mean (Algorithm 1), the max, or, per search, the max where the root's posterior is certain
(`SearchConfig.max_backup_support`).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mbalchemy.search import config as config_lib
from mbalchemy.search import protocol
from mbalchemy.search import tree as tree_lib

Tree = tree_lib.Tree


class Path(NamedTuple):
  """A selected path: the carry of the selection descent (`search._select`; small: O(D))."""
  node: chex.Array  # [] int32, current decision node
  depth: chex.Array  # [] int32, its depth
  action: chex.Array  # [] int32, a* chosen at `node`
  chance: chex.Array  # [D] int32, chance node taken at each depth
  decision: chex.Array  # [D] int32, decision node reached below it
  reward: chex.Array  # [D] float32, reward of the decision node reached below
  terminal: chex.Array  # [] bool, `node` is terminal
  done: chex.Array  # [] bool


class Update(NamedTuple):
  """A backup's new statistics along one path (O(D)); out-of-range targets are dropped."""
  chance: chex.Array  # [D] int32, chance nodes to write
  visits: chex.Array  # [D] int32, their new visit counts
  value: chex.Array  # [D] float32, their new Q
  valid: chex.Array  # [D] bool, entries that are real chance nodes
  decision: chex.Array | None = None  # [D] int32, decision nodes whose V changes (max backup)
  decision_value: chex.Array | None = None  # [D] float32, their new V


def mean_backup(tree: Tree, index: chex.Array, path: Path, first_return: chex.Array,
                config: config_lib.SearchConfig) -> Update:
  """Algorithm 1's backup along the path, as one O(D) scatter.

  Level j < L (L = path.depth) is the chance node path.chance[j] and gets
  G_j = reward(decision node at depth j+1) + gamma * G_{j+1}; level L is the new
  chance node with G_L = its first return (the mean reward r, plus gamma times the
  mean leaf value of its children with `SearchConfig.leaf_value`), or, at a terminal
  leaf, no update and G_L = 0.
  """
  path_len = config.path_length
  levels = jnp.arange(path_len)
  live = ~path.terminal
  chance = jnp.where(levels == path.depth, jnp.where(live, index, Tree.NO_PARENT),
                     path.chance)
  chance = jnp.where(levels <= path.depth, chance, Tree.NO_PARENT)
  # u_j: reward of level j's transition; G_j = u_j + gamma * G_{j+1}.
  u = jnp.where(levels < path.depth, path.reward, 0.0)
  u = jnp.where((levels == path.depth) & live, first_return, u)

  # Levels L, L-1, ..., 0 only (a while_loop over a small carry, not over D).
  def cond(carry):
    return carry[0] >= 0

  def body(carry):
    j, g, buf = carry
    g = u[j] + config.discount * g
    return j - 1, g, jnp.where(levels == j, g, buf)

  init = (jnp.minimum(path.depth, path_len - 1), jnp.float32(0.0),
          jnp.zeros((path_len,), jnp.float32))
  _, _, returns = jax.lax.while_loop(cond, body, init)
  valid = chance != Tree.NO_PARENT
  safe = jnp.where(valid, chance, 0)
  n = tree.chance_visits[safe]
  q = tree.chance_value[safe]
  new_q = (q * n + returns) / (n + 1)
  target = jnp.where(valid, chance, tree.num_expansions)  # Out of range: dropped.
  return Update(chance=target, visits=n + 1, value=new_q, valid=valid)


def max_backup(tree: Tree, index: chex.Array, path: Path, first_return: chex.Array,
               config: config_lib.SearchConfig) -> Update:
  """Bellman backup along the path (`SearchConfig.backup="max"`), as one O(D) pass.

  Every decision node holds V = max(its leaf value, Q of its expanded actions) and every
  chance node Q = r + gamma * sum_k w_k V_k / sum_k w_k over its children. An expansion only
  adds a chance node, so V and Q only grow, and going up the path: the new chance node (level
  L) gets its first return; the decision node above it V <- max(V, Q_L); the chance node above
  that Q_j += gamma * w (V_new - V_old) / sum(w), w the changed child's weight; and so on to
  the root. Visits count as in Algorithm 1 (they drive the selection).
  """
  path_len = config.path_length
  levels = jnp.arange(path_len)
  live = ~path.terminal
  depth = path.depth
  chance = jnp.where(levels == depth, jnp.where(live, index, Tree.NO_PARENT), path.chance)
  chance = jnp.where(levels <= depth, chance, Tree.NO_PARENT)

  def node_at(j):  # The decision node at depth j of the path.
    return jnp.where(j == 0, Tree.ROOT_INDEX, path.decision[jnp.maximum(j - 1, 0)])

  def cond(carry):
    return carry[0] >= 0

  def body(carry):
    j, dv, child, qs, vs = carry
    c = jnp.maximum(chance[j], 0)
    w = tree.chance_weights[c].astype(jnp.float32)
    slot = jnp.clip(child - (1 + c * tree.num_samples), 0, tree.num_samples - 1)
    q = jnp.where(j == depth, first_return,
                  tree.chance_value[c] + config.discount * w[slot] * dv / jnp.maximum(w.sum(), 1))
    node = node_at(j)
    v_old = tree.decision_value[node]
    v = jnp.maximum(v_old, q)
    return j - 1, v - v_old, node, jnp.where(levels == j, q, qs), jnp.where(levels == j, v, vs)

  # A terminal leaf adds nothing: the climb starts above it with no change.
  start = jnp.where(live, depth, depth - 1)
  init = (start, jnp.float32(0.0), node_at(depth), jnp.zeros((path_len,), jnp.float32),
          jnp.zeros((path_len,), jnp.float32))
  _, _, _, qs, vs = jax.lax.while_loop(cond, body, init)
  valid = chance != Tree.NO_PARENT
  target = jnp.where(valid, chance, tree.num_expansions)  # Out of range: dropped.
  nodes = jax.vmap(node_at)(levels)
  node_target = jnp.where(levels <= start, nodes, tree.decision_parent.shape[0])
  visits = tree.chance_visits[jnp.where(valid, chance, 0)]
  return Update(chance=target, visits=visits + 1, value=qs, valid=valid,
                 decision=node_target.astype(jnp.int32), decision_value=vs)


def apply(tree: Tree, update: Update) -> Tree:
  """Writes a backup's new statistics into the tree (O(D) scatters; V only if it changed)."""
  decision_value = tree.decision_value
  if update.decision is not None:
    decision_value = decision_value.at[update.decision].set(update.decision_value, mode="drop")
  return tree.replace(
      chance_visits=tree.chance_visits.at[update.chance].set(update.visits, mode="drop"),
      chance_value=tree.chance_value.at[update.chance].set(update.value, mode="drop"),
      decision_value=decision_value,
      value_min=jnp.minimum(tree.value_min,
                            jnp.min(jnp.where(update.valid, update.value, jnp.inf))),
      value_max=jnp.maximum(tree.value_max,
                            jnp.max(jnp.where(update.valid, update.value, -jnp.inf))))


def certain_of(root: protocol.Root, config: config_lib.SearchConfig):
  """bool []: the search backs up by max and plays the best Q (`max_backup_support`)."""
  if config.max_backup_support == 0 or root.support is None:
    return None
  return jnp.asarray(root.support) <= config.max_backup_support


def backup_of(config: config_lib.SearchConfig, certain):
  """The backup of the search: mean, max, or (per search) max where `certain`, else mean."""
  if config.backup == "max":
    return lambda tree, *args: apply(tree, max_backup(tree, *args))
  if certain is None:
    return lambda tree, *args: apply(tree, mean_backup(tree, *args))

  def either(tree, *args):  # Both O(D) climbs, one scatter: no tree-sized select.
    mean, best = mean_backup(tree, *args), max_backup(tree, *args)
    no_nodes = jnp.full_like(best.decision, tree.decision_parent.shape[0])  # Dropped.
    mean = mean._replace(decision=no_nodes, decision_value=best.decision_value)
    return apply(tree, jax.tree.map(lambda a, b: jnp.where(certain, b, a), mean, best))
  return either
