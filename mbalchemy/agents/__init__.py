"""Agents sharing one pure policy signature, and the drivers that run them."""

from mbalchemy.agents.base import Policy
from mbalchemy.agents.baselines import random_heuristic, stone_action, uniform_random
from mbalchemy.agents.exact_oracle import exact_oracle, trial_plan
from mbalchemy.agents.adapters import (BayesBelief, LearnedBelief, bayes_planner,
                                       learned_planner, oracle_planner)
from mbalchemy.agents.belief_planning import belief_planner
from mbalchemy.agents.planner import ModelAdapter, PlannerState, model_planner
from mbalchemy.agents.report import summarize
from mbalchemy.agents.rollout import (EpisodeResults, evaluate_fixed, evaluate_random, rollout,
                                      rollout_on_mesh)

BASELINES = {p.name: p for p in (uniform_random, random_heuristic, exact_oracle)}

__all__ = [
    "BASELINES", "BayesBelief", "bayes_planner", "belief_planner", "EpisodeResults", "evaluate_fixed",
    "evaluate_random", "exact_oracle", "LearnedBelief", "learned_planner", "ModelAdapter",
    "model_planner", "oracle_planner", "PlannerState", "Policy",
    "random_heuristic", "rollout", "rollout_on_mesh", "stone_action", "summarize", "trial_plan",
    "uniform_random",
]
