"""Subtree reuse: the next real step's search starts from the subtree it already grew.

After the agent plays action a at the root and sees the real observation o', the child of
(root, a) whose observation is o' is exactly the history the next search starts from. Its
subtree (nodes, statistics, payloads) is still valid: `reroot` moves it to the front of a tree
of the same capacity, with that child as the root, and `search(..., tree=...)` then runs its E
new expansions into the slots after it. A planner that reuses allocates its trees with capacity
`2 E` and keeps at most E reused chance nodes (the earliest created: a node's ancestors are
always created before it, so any prefix in creation order is a subtree), so the E new
expansions always fit.

Everything is O(capacity) gathers (the membership test is pointer jumping over the parent
links, log2 of the depth rounds), once per real step.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from mbalchemy.search.tree import Tree


def children_of(tree: Tree, action: chex.Array):
  """(slots int32 [K], kept bool [K]) of the root's chance node for `action` (one tree).

  `kept` is False for merged-away slots and if `action` was never expanded at the root.
  """
  chance = tree.decision_children[Tree.ROOT_INDEX, action]
  expanded = chance != Tree.UNVISITED
  slots = tree.child_slots(jnp.maximum(chance, 0))
  return slots, expanded & (tree.decision_parent[slots] != Tree.NO_PARENT)


def reroot(tree: Tree, new_root: chex.Array, max_kept: int) -> Tree:
  """The subtree of decision node `new_root` as a tree of the same capacity (one tree).

  Args:
    tree: a search tree (unbatched).
    new_root: int32 [] a valid decision node (typically a child of the root).
    max_kept: static; at most this many chance nodes are kept, the earliest created.

  Returns:
    A `Tree` whose root is `new_root`'s node (depths, steps and indices shifted), whose chance
    nodes 0..n-1 are the kept ones in their creation order and whose other slots are empty.
  """
  num_samples, capacity = tree.num_samples, tree.num_expansions
  num_decision = tree.decision_parent.shape[0]
  d_index = jnp.arange(num_decision, dtype=jnp.int32)
  valid_d = tree.decision_valid()
  parent_chance = jnp.maximum(tree.decision_parent, 0)
  up = jnp.where(valid_d & (d_index != Tree.ROOT_INDEX), tree.chance_parent[parent_chance],
                 d_index)
  up = jnp.where(up < 0, d_index, up)
  below = d_index == new_root  # Pointer jumping: new_root is an ancestor-or-self of d.
  jump = up
  for _ in range(math.ceil(math.log2(num_decision)) + 1):
    below = below | below[jump]
    jump = jump[jump]
  below &= valid_d

  valid_c = tree.chance_valid()
  in_chance = valid_c & below[jnp.maximum(tree.chance_parent, 0)]
  in_chance &= jnp.cumsum(in_chance) <= max_kept
  count = jnp.sum(in_chance)
  new_of_chance = jnp.where(in_chance, jnp.cumsum(in_chance) - 1, Tree.NO_PARENT)
  (old_chance,) = jnp.nonzero(in_chance, size=capacity, fill_value=0)
  live_c = jnp.arange(capacity) < count

  def map_decision(d):  # Old decision index -> new (NO_PARENT if not kept).
    c = jnp.maximum(d - 1, 0) // num_samples
    moved = 1 + new_of_chance[c] * num_samples + (jnp.maximum(d, 1) - 1) % num_samples
    kept = (d >= 1) & (new_of_chance[c] >= 0)
    return jnp.where(d == new_root, Tree.ROOT_INDEX, jnp.where(kept, moved, Tree.NO_PARENT))

  def map_chance(c):
    return jnp.where(c >= 0, new_of_chance[jnp.maximum(c, 0)], Tree.UNVISITED)

  old_decision = jnp.concatenate([
      new_root[None].astype(jnp.int32),
      (1 + old_chance[:, None] * num_samples + jnp.arange(num_samples)).reshape(-1)])
  live_d = jnp.concatenate([jnp.ones((1,), bool), jnp.repeat(live_c, num_samples)])
  live_d &= valid_d[old_decision]
  is_root = d_index == Tree.ROOT_INDEX
  take_d = lambda x: x[old_decision]
  take_c = lambda x: x[old_chance]
  children = map_chance(take_d(tree.decision_children))
  root_depth = tree.decision_depth[new_root]
  return Tree(
      decision_parent=jnp.where(live_d & ~is_root, map_chance(take_d(tree.decision_parent)),
                                Tree.NO_PARENT),
      decision_reward=jnp.where(live_d & ~is_root, take_d(tree.decision_reward), 0.0),
      decision_depth=jnp.where(live_d, take_d(tree.decision_depth) - root_depth, 0),
      decision_terminal=live_d & take_d(tree.decision_terminal),
      decision_value=jnp.where(live_d, take_d(tree.decision_value), 0.0),
      decision_children=jnp.where(live_d[:, None], children, Tree.UNVISITED),
      decision_legal=jnp.where(live_d[:, None], take_d(tree.decision_legal), True),
      decision_payload=jax.tree.map(take_d, tree.decision_payload),
      chance_parent=jnp.where(live_c, map_decision(take_c(tree.chance_parent)), Tree.NO_PARENT),
      chance_action=jnp.where(live_c, take_c(tree.chance_action), 0),
      chance_visits=jnp.where(live_c, take_c(tree.chance_visits), 0),
      chance_value=jnp.where(live_c, take_c(tree.chance_value), 0.0),
      chance_weights=jnp.where(live_c[:, None], take_c(tree.chance_weights), 0),
      chance_reward=jnp.where(live_c, take_c(tree.chance_reward), 0.0),
      chance_payload=jax.tree.map(take_c, tree.chance_payload),
      root_step=tree.root_step + root_depth,
      value_min=jnp.min(jnp.where(live_c & (take_c(tree.chance_visits) > 0),
                                  take_c(tree.chance_value), jnp.inf)),
      value_max=jnp.max(jnp.where(live_c & (take_c(tree.chance_visits) > 0),
                                  take_c(tree.chance_value), -jnp.inf)),
  )


def num_chance_nodes(tree: Tree) -> chex.Array:
  """int32 []: the chance slots in use; after `reroot` they are exactly slots 0..n-1."""
  return jnp.sum(tree.chance_valid()).astype(jnp.int32)


def next_tree(previous: Tree, action: chex.Array, obs: chex.Array, observation_fn,
              fresh: Tree, max_kept: int, allowed: chex.Array = True) -> tuple[Tree, chex.Array]:
  """The tree the next real step's search continues (one tree): the subtree of the child of
  (root, `action`) that shows the real observation `obs`, or `fresh` if there is none.

  Args:
    previous: the last search's tree; action: the action played from its root.
    obs: float [39] the real observation that followed.
    observation_fn: the model's `SearchModel.observation` (decision payload -> obs).
    fresh: a fresh tree from the real root, of the same capacity (`search.init_trees`).
    max_kept: static, at most this many reused chance nodes (capacity - E).
    allowed: bool [], False forces the fresh tree (e.g. the first step).

  Returns:
    (tree, reused bool []).
  """
  slots, kept = children_of(previous, action)
  shown = jax.vmap(observation_fn)(jax.tree.map(lambda x: x[slots], previous.decision_payload))
  match = kept & jnp.all(shown == obs[None], axis=-1)
  reused = allowed & jnp.any(match)
  moved = reroot(previous, slots[jnp.argmax(match)], max_kept)
  tree = jax.tree.map(lambda a, b: jnp.where(reused, a, b), moved, fresh)
  return tree, reused
