"""Batched, array-based, jitted stochastic tree search (paper §2.4, Algorithm 1).

Public API:
  search(params, key, root, model, config, num_expansions) -> SearchOutput
  SearchConfig, Root, NodeView, Expansion, SearchModel  (the model protocol)
  Tree                                                  (fixed-capacity tree)
  oracle_model, oracle_root                             (true-chemistry model)
  toy_model, TabularMDP, exact_q_values                 (tiny MDP for tests)
"""

from mbalchemy.search.action_selection import merge_weights
from mbalchemy.search.action_selection import root_action_probs
from mbalchemy.search.action_selection import select_action
from mbalchemy.search.action_selection import selection_scores
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.oracle import oracle_model
from mbalchemy.search.oracle import oracle_root
from mbalchemy.search.protocol import Expansion
from mbalchemy.search.protocol import NodeView
from mbalchemy.search.protocol import Root
from mbalchemy.search.protocol import SearchModel
from mbalchemy.search.protocol import no_chance_payload
from mbalchemy.search.search import SearchOutput
from mbalchemy.search.search import search
from mbalchemy.search.toy import TabularMDP
from mbalchemy.search.toy import exact_q_values
from mbalchemy.search.toy import toy_model
from mbalchemy.search.tree import Tree
from mbalchemy.search.tree import bytes_per_expansion

__all__ = (
    "Expansion",
    "NodeView",
    "Root",
    "SearchConfig",
    "SearchModel",
    "SearchOutput",
    "TabularMDP",
    "Tree",
    "bytes_per_expansion",
    "exact_q_values",
    "merge_weights",
    "no_chance_payload",
    "oracle_model",
    "oracle_root",
    "root_action_probs",
    "search",
    "select_action",
    "selection_scores",
    "toy_model",
)
