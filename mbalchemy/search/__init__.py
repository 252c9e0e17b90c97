"""Batched, array-based, jitted stochastic tree search (paper §2.4, Algorithm 1).

The core is generic: it imports no world model and no environment, and plans in any
`SearchModel` (the protocol). The Symbolic Alchemy models are adapters in `mbalchemy.search.models`;
a tabular MDP with its exact Q-values, for tests, is in `mbalchemy.search.testing`.

Public API:
  search(params, key, root, model, config, num_expansions[, tree]) -> SearchOutput
  sharded_search                                        (the batch split over a device mesh)
  init_trees, reuse.reroot, reuse.next_tree            (subtree reuse across real steps)
  SearchConfig, Root, NodeView, Expansion, SearchModel  (the model protocol)
  Tree, bytes_per_expansion                             (fixed-capacity tree)
  select_action, selection_scores, root_action_probs    (action selection)
"""

from mbalchemy.search.action_selection import merge_weights
from mbalchemy.search.action_selection import root_action_probs
from mbalchemy.search.action_selection import select_action
from mbalchemy.search.action_selection import selection_scores
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.protocol import Expansion
from mbalchemy.search.protocol import NodeView
from mbalchemy.search.protocol import Root
from mbalchemy.search.protocol import SearchModel
from mbalchemy.search.protocol import no_chance_payload
from mbalchemy.search.search import SearchOutput
from mbalchemy.search.search import init_trees
from mbalchemy.search.search import search
from mbalchemy.search.sharded import sharded_search
from mbalchemy.search.tree import Tree
from mbalchemy.search.tree import bytes_per_expansion

__all__ = (
    "Expansion",
    "NodeView",
    "Root",
    "SearchConfig",
    "SearchModel",
    "SearchOutput",
    "Tree",
    "bytes_per_expansion",
    "init_trees",
    "merge_weights",
    "no_chance_payload",
    "root_action_probs",
    "search",
    "select_action",
    "selection_scores",
    "sharded_search",
)
