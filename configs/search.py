"""Named search presets: one flag selects the planner's settings in every binary that searches.

    python experiments/evaluate_planner.py --search=configs/search.py:best_bayes --bayes_planner ...
    python experiments/evaluate_planner.py --search=configs/search.py:default --search.c1=1.0 ...

(`ml_collections.config_flags`: `--search.<field>=<value>` overrides one field of the preset;
an unknown preset or field is one line with exit status 2.) A preset holds the fields of
`mbalchemy.search.SearchConfig` that a binary may set, plus two planner switches that are not
part of the search's static config: `distinct_actions` (search only distinct actions),
`reuse_subtree` (Bayes and oracle models: start from the last search's subtree) and
`belief_particles` (learned model with revealed leaf values: N > 0 draws the chemistries from N
particles of the belief head drawn once per search, `mbalchemy.search.models.particles`; 0 runs
the head on every child). `SearchConfig.first_trial_budget=k` gives the searches of the
first trial k times the budget (`--search.first_trial_budget=8`: +1.8 ± 1.0 paired with
`best_bayes` at 500 on the first 100, 2026-12-22; +0.75 ± 0.79 over `best_bayes_v2`,
2026-12-23; in no preset), and `SearchConfig.max_backup_support=n` backs up by max in the
searches whose root belief holds at most n chemistries (n = 1: +0.30 ± 0.06 on the same 100;
n = 16: −1.1 ± 0.8 against n = 1, 2026-12-23; the Bayes root counts its posterior, the learned
root its distinct belief particles). `SearchConfig.history_cut=True` keeps at the learned root
only the belief particles that explain the real history (2026-12-24), and
`SearchConfig.certain_plan=True` plays the optimal trial plan of a root that holds one
chemistry (2026-12-24). Retired switches and their
figures: BUILD.md.

Presets (figures: mean episode return on DeepMind's evaluation episodes, seed 0, 2 CPU cores;
BUILD.md has the commands and the paired deltas):

* `paper`: Algorithm 1 as printed (raw Q in the score, all 40 actions, the episode horizon,
  zero leaf values, T = 0.55, C1 0.57, C2 16.15, K 3, gamma 0.99). Bayes model, first 100
  episodes: 77.5 at 500 and 84.3 at 1,250 expansions (2026-12-15).
* `default`: the project's default, Algorithm 1 + min-max Q + distinct actions (both only
  prune or rescale: no state's value changes). Bayes model 190.1 / 213.3 at 500 / 1,250;
  learned `cpu_icl` 180.1 / 209.2 (first 100, 2026-12-15).
* `main_job`: the default + the trial horizon + cash-in leaf values, what the main job plans
  with at 100 expansions (it fits the job's 10 minutes with every model). Bayes model 216.9 /
  236.0 at 500 / 1,250 (first 100, 2026-12-15).
* `best_bayes`: the trial horizon, revealed leaf values, T = 0 and the C1, C2 of the optuna
  study: 272.0 ± 5.2 at 500 (first 100, 2026-12-16; +4.5 ± 1.5 paired over the paper's C1, C2,
  whose setting gets 271.8 ± 1.6 on all 1,000).
* `best_bayes_v2`: `best_bayes` with K = 6 outcome samples per chance node and the Bellman
  backup with the best Q played where one chemistry is left (`max_backup_support=1`): 275.6 ±
  5.2 at 500 on the first 100 (2026-12-23; +3.55 ± 0.98 paired over `best_bayes`, of which
  `max_backup_support=1` alone +0.30 ± 0.06). `best_bayes` keeps K = 3, so its sweeps resume.
* `best_oracle`: the trial horizon, revealed leaf values, the Bellman backup and the action of
  highest Q played: 288.5 ± 1.5 at
  500 on all 1,000 (2026-12-15), the exact oracle's return on 99.6 % of the episodes.
* `best_learned`: the trial horizon, revealed leaf values drawn from 1,024 particles of the
  belief head per search, T = 0 and the C1, C2 of `best_bayes` (a checkpoint with
  `ModelConfig.belief_head`: `artifacts/cpu_world_model_icl_belief`). At 500 on the first 40
  (2026-12-22): 259.9 ± 10.1, +6.05 ± 2.43 paired over the paper's C1, C2 with particles, whose
  particles score as the head at every child (−0.25 ± 3.29) and search 1.2× faster. The setting
  before it (the head at every child, the paper's C1, C2: `--search.belief_particles=0
  --search.c1=0.57 --search.c2=16.15`, which resumes the sweeps committed with it) gets
  259.8 ± 5.3 at 500 and 263.9 ± 5.5 at 1,250 on the first 100 (2026-12-17, 2026-12-22).
* `best_learned_v2`: `best_learned` with its root's particles cut by the real history
  (`history_cut`): 267.8 ± 5.4 at 500 on the first 100 (2026-12-24; +4.21 ± 1.39 paired over
  `best_learned` at 500 with the same keys, trial 1 +2.73 ± 0.76; +2.10 ± 1.31 over
  `best_learned` at 1,250; at 1,250 on the first 100, 267.8 ± 5.1: +2.12 ± 1.31 over `best_learned`
  at 1,250 and +0.02 ± 1.49 against itself at 500). `best_learned` stays without the cut, so its sweeps resume. The
  Bayes- and oracle-model rows of a sweep searching with it run without the cut (their roots
  hold the exact posterior).
* `best_learned_v3`: `best_learned_v2` with a root that holds one chemistry playing that
  chemistry's optimal trial plan (`certain_plan`): 271.5 ± 5.4 at 500 on the first 100
  (2026-12-24; +3.65 ± 0.69 paired over `best_learned_v2`, all in trials 4–10), **275.7 ± 1.6 on
  all 1,000** (2026-12-24); the main job's `--model_search`. On the Bayes
  model the switch adds +0.01 ± 0.01 to `best_bayes_v2` (its certain roots already search the
  true dynamics with the Bellman backup), so no Bayes preset has it.
"""

from __future__ import annotations

import dataclasses

import ml_collections

from mbalchemy.search.config import SearchConfig

PRESETS = ("paper", "default", "main_job", "best_bayes", "best_bayes_v2", "best_oracle",
           "best_learned", "best_learned_v2", "best_learned_v3")

# The SearchConfig fields a preset sets (the episode and trial lengths are the level's, and
# max_depth is each model's: 16 for the learned model, the horizon for the others).
SEARCH_FIELDS = tuple(f.name for f in dataclasses.fields(SearchConfig)
                      if f.name not in ("episode_length", "trial_length", "max_depth"))
PLANNER_FIELDS = ("distinct_actions", "reuse_subtree", "belief_particles")


def get_config(preset: str = "default") -> ml_collections.ConfigDict:
  if preset not in PRESETS:
    raise ValueError(f"unknown search preset {preset!r}; expected one of {PRESETS}")
  base = SearchConfig()
  c = ml_collections.ConfigDict({name: getattr(base, name) for name in SEARCH_FIELDS})
  c.preset = preset
  c.distinct_actions = True
  c.reuse_subtree = False
  c.belief_particles = 0
  if preset == "paper":
    c.q_transform = "none"
    c.distinct_actions = False
  elif preset == "main_job":
    c.horizon, c.leaf_value = "trial", "cash_in"
  elif preset == "best_bayes":
    c.horizon, c.leaf_value, c.temperature = "trial", "revealed", 0.0
    c.c1, c.c2 = 7.78, 7.07
  elif preset == "best_bayes_v2":
    c = get_config("best_bayes")
    c.preset, c.num_samples, c.max_backup_support = preset, 6, 1
  elif preset == "best_oracle":
    c.horizon, c.leaf_value, c.backup, c.played_action = "trial", "revealed", "max", "value"
  elif preset == "best_learned":
    c.horizon, c.leaf_value, c.temperature = "trial", "revealed", 0.0
    c.c1, c.c2 = 7.78, 7.07
    c.belief_particles = 1024
  elif preset == "best_learned_v2":
    c = get_config("best_learned")
    c.preset, c.history_cut = preset, True
  elif preset == "best_learned_v3":
    c = get_config("best_learned_v2")
    c.preset, c.certain_plan = preset, True
  return c


def search_config(c) -> SearchConfig:
  """The `SearchConfig` of a preset (possibly overridden); a ValueError names a bad field."""
  unknown = sorted(set(c.keys()) - set(SEARCH_FIELDS) - set(PLANNER_FIELDS) - {"preset"})
  if unknown:
    raise ValueError(f"--search holds unknown fields {unknown}; expected {SEARCH_FIELDS + PLANNER_FIELDS}")
  return SearchConfig.from_mapping({name: c[name] for name in SEARCH_FIELDS})


def describe(c) -> str:
  """A short label of the settings, e.g. "best_bayes (c1=7.78, c2=7.07, horizon=trial, ...)":
  the preset's name and the fields that differ from the `default` preset."""
  default = get_config("default")
  changed = [f"{k}={c[k]}" for k in SEARCH_FIELDS + PLANNER_FIELDS if c[k] != default[k]]
  return f"{c.get('preset', 'custom')} ({', '.join(changed)})" if changed else c.get("preset", "default")
