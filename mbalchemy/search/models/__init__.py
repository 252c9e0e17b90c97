"""Symbolic Alchemy as the search sees it: three world models behind the `SearchModel` protocol.

* `learned`: the Transformer world model with a tree-structured KV cache (the paper's system);
* `posterior`: the exact Bayesian posterior predictive over the level's chemistries (a perfect
  learned model: what the paper's Transformer approximates);
* `true_chemistry`: the simulator with the episode's true chemistry (privileged: an upper bound);
* `alchemy`: what the three share (legal actions, observation, the cash-in leaf value);
* `learned_mctx`: the learned model as mctx recurrent functions, the reference that
  `experiments/bench_search.py` times the search against (mctx is an optional extra).

Public API:
  learned_model, learned_root, RootContext, Token, init_root_context, append_token,
    root_context, truncate_root, tree_step, merge_codes, DEFAULT_MAX_DEPTH
  bayes_model, bayes_root, bayes_params, BayesParams, BayesNode, Particles
  true_chemistry_model, true_chemistry_root
  cash_in_value, stone_rewards
"""

from mbalchemy.search.models import alchemy
from mbalchemy.search.models import learned
from mbalchemy.search.models import posterior
from mbalchemy.search.models import true_chemistry
from mbalchemy.search.models.alchemy import cash_in_value
from mbalchemy.search.models.alchemy import stone_rewards
from mbalchemy.search.models.learned import DEFAULT_MAX_DEPTH
from mbalchemy.search.models.learned import RootContext
from mbalchemy.search.models.learned import Token
from mbalchemy.search.models.learned import append_token
from mbalchemy.search.models.learned import init_root_context
from mbalchemy.search.models.learned import learned_model
from mbalchemy.search.models.learned import learned_root
from mbalchemy.search.models.learned import merge_codes
from mbalchemy.search.models.learned import root_context
from mbalchemy.search.models.learned import tree_step
from mbalchemy.search.models.learned import truncate_root
from mbalchemy.search.models.posterior import BayesNode
from mbalchemy.search.models.posterior import BayesParams
from mbalchemy.search.models.posterior import Particles
from mbalchemy.search.models.posterior import bayes_model
from mbalchemy.search.models.posterior import bayes_params
from mbalchemy.search.models.posterior import bayes_root
from mbalchemy.search.models.true_chemistry import true_chemistry_model
from mbalchemy.search.models.true_chemistry import true_chemistry_root

__all__ = (
    "BayesNode",
    "BayesParams",
    "DEFAULT_MAX_DEPTH",
    "Particles",
    "RootContext",
    "Token",
    "alchemy",
    "append_token",
    "bayes_model",
    "bayes_params",
    "bayes_root",
    "cash_in_value",
    "init_root_context",
    "learned",
    "learned_model",
    "learned_root",
    "merge_codes",
    "posterior",
    "root_context",
    "stone_rewards",
    "tree_step",
    "true_chemistry",
    "true_chemistry_model",
    "true_chemistry_root",
    "truncate_root",
)
