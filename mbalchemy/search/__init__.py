"""Batched, array-based, jitted stochastic tree search (paper §2.4, Algorithm 1).

Public API:
  search(params, key, root, model, config, num_expansions[, tree]) -> SearchOutput
  init_trees, reuse.reroot, reuse.next_tree            (subtree reuse across real steps)
  SearchConfig, Root, NodeView, Expansion, SearchModel  (the model protocol)
  Tree                                                  (fixed-capacity tree)
  oracle_model, oracle_root                             (true-chemistry model)
  bayes_model, bayes_root, bayes_params, BayesParams,   (exact Bayesian model:
    BayesNode, Particles                                 posterior predictive)
  learned_model, learned_root, RootContext, Token       (learned world model,
    init_root_context, append_token, root_context,       tree KV cache)
    tree_step, merge_codes, DEFAULT_MAX_DEPTH
  toy_model, TabularMDP, exact_q_values                 (tiny MDP for tests)
"""

from mbalchemy.search.action_selection import merge_weights
from mbalchemy.search.action_selection import root_action_probs
from mbalchemy.search.action_selection import select_action
from mbalchemy.search.action_selection import selection_scores
from mbalchemy.search.bayes import BayesNode
from mbalchemy.search.bayes import BayesParams
from mbalchemy.search.bayes import Particles
from mbalchemy.search.bayes import bayes_model
from mbalchemy.search.bayes import bayes_params
from mbalchemy.search.bayes import bayes_root
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.learned import DEFAULT_MAX_DEPTH
from mbalchemy.search.learned import RootContext
from mbalchemy.search.learned import Token
from mbalchemy.search.learned import append_token
from mbalchemy.search.learned import init_root_context
from mbalchemy.search.learned import learned_model
from mbalchemy.search.learned import learned_root
from mbalchemy.search.learned import merge_codes
from mbalchemy.search.learned import root_context
from mbalchemy.search.learned import tree_step
from mbalchemy.search.learned import truncate_root
from mbalchemy.search.oracle import oracle_model
from mbalchemy.search.oracle import oracle_root
from mbalchemy.search.protocol import Expansion
from mbalchemy.search.protocol import NodeView
from mbalchemy.search.protocol import Root
from mbalchemy.search.protocol import SearchModel
from mbalchemy.search.protocol import no_chance_payload
from mbalchemy.search.search import SearchOutput
from mbalchemy.search.search import init_trees
from mbalchemy.search.search import search
from mbalchemy.search.sharded import sharded_search
from mbalchemy.search.toy import TabularMDP
from mbalchemy.search.toy import exact_q_values
from mbalchemy.search.toy import toy_model
from mbalchemy.search.tree import Tree
from mbalchemy.search.tree import bytes_per_expansion

__all__ = (
    "BayesNode",
    "BayesParams",
    "Particles",
    "bayes_model",
    "bayes_params",
    "bayes_root",
    "DEFAULT_MAX_DEPTH",
    "Expansion",
    "NodeView",
    "Root",
    "RootContext",
    "SearchConfig",
    "SearchModel",
    "SearchOutput",
    "TabularMDP",
    "Token",
    "Tree",
    "append_token",
    "bytes_per_expansion",
    "exact_q_values",
    "init_root_context",
    "init_trees",
    "learned_model",
    "learned_root",
    "merge_codes",
    "merge_weights",
    "no_chance_payload",
    "oracle_model",
    "oracle_root",
    "root_action_probs",
    "root_context",
    "search",
    "select_action",
    "selection_scores",
    "sharded_search",
    "toy_model",
    "tree_step",
    "truncate_root",
)
