"""Fixed-capacity array storage of a stochastic search tree (decision/chance).

Layout (for E expansions and K samples per chance node):

* chance node `i` is the one created by expansion `i` (0 <= i < E); slot i
  stays unused (`chance_parent[i] == NO_PARENT`) when expansion i reached a
  terminal node and created nothing;
* decision node 0 is the root; the K decision children of chance node `i`
  are the contiguous slots `1 + i*K + k`, k < K. A sample merged into an
  earlier identical one keeps its slot with weight 0 and
  `decision_parent == NO_PARENT`: it is never selected.

Empty slots (merged-away samples, expansions that created nothing) hold
parent NO_PARENT, depth 0, reward 0; their payload entries may hold the
discarded model output and must be ignored (use `decision_valid()` /
`chance_valid()`).

So every index is known from the expansion counter alone: no free lists, no
counters, and every write of an expansion is an O(1) (or O(K)) slice update.
Statistics live on chance nodes: `chance_visits[c]` is N^d(a) and
`chance_value[c]` is Q^d(a) of Algorithm 1 for the pair (d, a) that chance node
c stands for (with `SearchConfig.backup="max"`, the Bellman Q instead, and
`decision_value[d]` the V it is built from). Fields are documented for one search; `search` returns a tree
with an extra leading batch axis B on every field.
"""

from __future__ import annotations

from typing import Any, ClassVar

import chex
import jax
import jax.numpy as jnp


@chex.dataclass(frozen=True)
class Tree:
  """One search tree. Nd = 1 + E*K decision nodes, E chance nodes, A actions.

  Attributes:
    decision_parent: chance node each decision node hangs from.
    decision_reward: reward received on entering each decision node.
    decision_depth: number of chance nodes from the root (root: 0).
    decision_terminal: the model marked the node as ending the episode.
    decision_value: the node's leaf value when it was created (`SearchConfig.
      leaf_value`); with `backup="max"`, max(that, Q of its expanded actions).
    decision_children: chance node of each (decision node, action).
    decision_legal: which actions the search may select at each decision node
      (`SearchModel.legal_actions`; all True without one).
    decision_payload: the model's decision payload of each decision node.
    chance_parent: decision node each chance node hangs from.
    chance_action: action of each chance node.
    chance_visits: N of Algorithm 1 for (parent, action).
    chance_value: Q of Algorithm 1 for (parent, action).
    chance_weights: merged sample counts of the K child slots.
    chance_reward: weighted mean reward of the branches (Algorithm 1's r).
    chance_payload: the model's chance payload of each chance node.
    root_step: episode step index of the root history.
    value_min, value_max: range of all Q values written by backups so far
      (MuZero's min-max statistics, used by `SearchConfig.q_transform`).

  The model's root context is not stored here: the search passes it to the
  model directly, so a large context (a KV cache) is never copied into the
  tree or its output.
  """
  decision_parent: chex.Array  # [Nd] int32, NO_PARENT for root / unused
  decision_reward: chex.Array  # [Nd] float32
  decision_depth: chex.Array  # [Nd] int32
  decision_terminal: chex.Array  # [Nd] bool
  decision_value: chex.Array  # [Nd] float32
  decision_children: chex.Array  # [Nd, A] int32, UNVISITED if not expanded
  decision_legal: chex.Array  # [Nd, A] bool
  decision_payload: Any  # [Nd, ...] pytree
  chance_parent: chex.Array  # [E] int32, NO_PARENT if the slot is unused
  chance_action: chex.Array  # [E] int32
  chance_visits: chex.Array  # [E] int32
  chance_value: chex.Array  # [E] float32
  chance_weights: chex.Array  # [E, K] int32
  chance_reward: chex.Array  # [E] float32
  chance_payload: Any  # [E, ...] pytree
  root_step: chex.Array  # [] int32
  value_min: chex.Array  # [] float32, smallest Q backed up so far (+inf: none)
  value_max: chex.Array  # [] float32, largest Q backed up so far (-inf: none)

  ROOT_INDEX: ClassVar[int] = 0
  NO_PARENT: ClassVar[int] = -1
  UNVISITED: ClassVar[int] = -1

  @property
  def num_actions(self) -> int:
    return self.decision_children.shape[-1]

  @property
  def num_samples(self) -> int:
    return self.chance_weights.shape[-1]

  @property
  def num_expansions(self) -> int:
    return self.chance_parent.shape[-1]

  def child_slots(self, chance_index: chex.Array) -> chex.Array:
    """Decision-node indices `[..., K]` of the K child slots of chance nodes."""
    k = jnp.arange(self.num_samples, dtype=jnp.int32)
    return 1 + jnp.asarray(chance_index)[..., None] * self.num_samples + k

  def decision_valid(self) -> chex.Array:
    """bool `[..., Nd]`: which decision slots hold a node (root included)."""
    is_root = jnp.arange(self.decision_parent.shape[-1]) == Tree.ROOT_INDEX
    return is_root | (self.decision_parent != Tree.NO_PARENT)

  def chance_valid(self) -> chex.Array:
    """bool `[..., E]`: which chance slots hold a node."""
    return self.chance_parent != Tree.NO_PARENT

  def action_stats(self, node: chex.Array) -> tuple[chex.Array, chex.Array]:
    """(N `[A]` int32, Q `[A]` float32) of decision node `node`.

    For an unbatched tree; on the batched tree of `SearchOutput` use
    `jax.vmap(Tree.action_stats)(tree, nodes)`.

    Actions never expanded at `node` have N = 0 and Q = 0 (the paper's zero
    value prior).
    """
    children = self.decision_children[node]
    expanded = children != Tree.UNVISITED
    safe = jnp.where(expanded, children, 0)
    visits = jnp.where(expanded, self.chance_visits[safe], 0)
    values = jnp.where(expanded, self.chance_value[safe], 0.0)
    return visits, values


def init_tree(root_payload: Any, root_step: chex.Array, chance_template: Any,
              num_actions: int, num_samples: int, num_expansions: int,
              root_legal: chex.Array | None = None) -> Tree:
  """Allocates an empty tree holding only the root (unbatched).

  Args:
    root_payload: decision payload of the root, `[...]`.
    root_step: int32 `[]`, episode step of the root.
    chance_template: one chance payload (its shapes/dtypes are replicated).
    num_actions: A.
    num_samples: K.
    num_expansions: E.
    root_legal: optional bool `[A]`, the root's legal actions (None: all).

  Returns:
    A `Tree` with Nd = 1 + E*K decision slots and E chance slots.
  """
  num_decision = 1 + num_expansions * num_samples

  def stack(template, n):
    return jax.tree.map(
        lambda x: jnp.zeros((n,) + jnp.shape(x), jnp.asarray(x).dtype), template)

  decision_payload = jax.tree.map(
      lambda z, x: z.at[Tree.ROOT_INDEX].set(x),
      stack(root_payload, num_decision), root_payload)
  return Tree(
      decision_parent=jnp.full((num_decision,), Tree.NO_PARENT, jnp.int32),
      decision_reward=jnp.zeros((num_decision,), jnp.float32),
      decision_depth=jnp.zeros((num_decision,), jnp.int32),
      decision_terminal=jnp.zeros((num_decision,), bool),
      decision_value=jnp.zeros((num_decision,), jnp.float32),
      decision_children=jnp.full((num_decision, num_actions), Tree.UNVISITED,
                                 jnp.int32),
      decision_legal=jnp.ones((num_decision, num_actions), bool).at[Tree.ROOT_INDEX].set(
          True if root_legal is None else root_legal),
      decision_payload=decision_payload,
      chance_parent=jnp.full((num_expansions,), Tree.NO_PARENT, jnp.int32),
      chance_action=jnp.zeros((num_expansions,), jnp.int32),
      chance_visits=jnp.zeros((num_expansions,), jnp.int32),
      chance_value=jnp.zeros((num_expansions,), jnp.float32),
      chance_weights=jnp.zeros((num_expansions, num_samples), jnp.int32),
      chance_reward=jnp.zeros((num_expansions,), jnp.float32),
      chance_payload=stack(chance_template, num_expansions),
      root_step=jnp.asarray(root_step, jnp.int32),
      value_min=jnp.float32(jnp.inf),
      value_max=jnp.float32(-jnp.inf),
  )


def bytes_per_expansion(tree: Tree) -> dict[str, int]:
  """Storage per chance node and per decision node slot, in bytes.

  Args:
    tree: a tree (batched or not; only per-slot sizes are reported).

  Returns:
    {'decision_node': bytes per decision slot (payload + bookkeeping),
     'decision_payload': payload part of it,
     'chance_node': bytes per chance slot, 'chance_payload': payload part,
     'per_expansion': chance_node + K * decision_node}.
  """
  def per_slot(leaves, axis_size):
    return sum(x.size * x.dtype.itemsize for x in leaves) // axis_size

  num_decision = tree.decision_parent.shape[-1]
  num_chance = tree.chance_parent.shape[-1]
  batch = tree.decision_parent.size // num_decision
  d_payload = per_slot(jax.tree.leaves(tree.decision_payload), num_decision * batch)
  d_book = per_slot([tree.decision_parent, tree.decision_reward,
                     tree.decision_depth, tree.decision_terminal, tree.decision_value,
                     tree.decision_children, tree.decision_legal],
                    num_decision * batch)
  c_payload = per_slot(jax.tree.leaves(tree.chance_payload), num_chance * batch)
  c_book = per_slot([tree.chance_parent, tree.chance_action, tree.chance_visits,
                     tree.chance_value, tree.chance_weights, tree.chance_reward],
                    num_chance * batch)
  return {
      "decision_node": d_payload + d_book,
      "decision_payload": d_payload,
      "chance_node": c_payload + c_book,
      "chance_payload": c_payload,
      "per_expansion": c_payload + c_book + tree.num_samples * (d_payload + d_book),
  }
