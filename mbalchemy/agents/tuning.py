"""Scoring search hyperparameters on tuning episodes that the evaluation set never sees.

The paper tuned T, C1 and C2 by Bayesian optimisation at 1,250 expansions. Tuning on the
evaluation episodes would overfit the reported score, so `tuning_episodes` draws episodes from
the level's prior and drops every one whose chemistry occurs in DeepMind's evaluation set; the
tuned settings are then reported once on the evaluation set. `score` is the objective: the mean
return of a planner (Bayes or oracle model) with a `SearchConfig` on those episodes.
"""

from __future__ import annotations

import jax
import numpy as np

from mbalchemy import env as aenv
from mbalchemy.agents import adapters
from mbalchemy.agents.report import summarize
from mbalchemy.agents.rollout import evaluate_fixed, reset_batch
from mbalchemy.env import evaluation_set
from mbalchemy.search.config import SearchConfig

MODELS = ("bayes", "oracle")
_CHEMISTRY_FIELDS = ("potion_perm", "potion_signs", "stone_signs", "rotation", "edges")


def chemistry_keys(chemistry) -> list[bytes]:
  """One hashable key per chemistry of a batch (equal keys iff equal chemistries)."""
  parts = [np.asarray(getattr(chemistry, f)).reshape(np.shape(chemistry.rotation)[0], -1)
           for f in _CHEMISTRY_FIELDS]
  flat = np.concatenate([p.astype(np.int8) for p in parts], axis=1)
  return [row.tobytes() for row in flat]


def tuning_episodes(seed: int, num: int):
  """`num` episodes of the evaluation level, drawn with `seed`, none of whose chemistries is
  in the evaluation set. Returns (env_params, batched Chemistry, batched Items)."""
  if num < 1:
    raise ValueError(f"num={num}; expected an int >= 1.")
  params = aenv.make_params(evaluation_set.LEVEL)
  held_out = set(chemistry_keys(evaluation_set.load().chemistry))
  reset = reset_batch
  chems, items, drawn = [], [], 0
  while sum(len(c.rotation) for c in chems) < num:
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), drawn), 2 * num)
    drawn += 1
    _, states = reset(keys, params)
    keep = np.array([k not in held_out for k in chemistry_keys(states.chemistry)])
    chems.append(jax.tree.map(lambda x: np.asarray(x)[keep], states.chemistry))
    items.append(jax.tree.map(lambda x: np.asarray(x)[keep], states.items))
  cat = lambda trees: jax.tree.map(lambda *xs: np.concatenate(xs)[:num], *trees)
  return params, cat(chems), cat(items)


def score(model: str, config: SearchConfig, num_expansions: int, episodes, seed: int = 0,
          batch_size: int = 50) -> dict:
  """Mean return (and per-episode returns) of the `model` planner with `config`.

  Args:
    model: "bayes" or "oracle".
    config: the search settings to score.
    num_expansions: expansions per real step.
    episodes: (env_params, chemistry, items), e.g. from `tuning_episodes`.
    seed: the planner's PRNG seed.
    batch_size: episodes per lockstep batch.
  """
  if model not in MODELS:
    raise ValueError(f"model={model!r}; expected one of {MODELS}.")
  env_params, chemistry, items = episodes
  if model == "bayes":
    from mbalchemy.search.models import posterior  # pylint: disable=import-outside-toplevel
    policy = adapters.bayes_planner(env_params, config, num_expansions)
    policy_params = posterior.bayes_params(env_params)
  else:
    policy, policy_params = adapters.oracle_planner(env_params, config, num_expansions), None
  res = evaluate_fixed(policy, jax.random.key(seed), env_params, chemistry, items,
                               batch_size=batch_size, policy_params=policy_params)
  summary = summarize(res.returns)
  return {"mean": summary["mean"], "se": summary["se"],
          "returns": np.asarray(res.returns, np.float64).tolist()}
