"""Evaluates the planner (learned, Bayes and oracle models) and the baselines on the same episodes.

  python experiments/evaluate_planner.py --checkpoint=runs/cpu --expansions=100,500,1250 \
      --evaluation_set --first=100 --batch=50 --output_dir=results/cpu

Writes <output_dir>/results.json, results.md (the paper's Table 1 layout, quoted rows labelled)
and results.png. Rerunning with the same --output_dir resumes; other settings are refused, except other
--expansions, which add rows to the sweep (the earlier rows stay in its table).

Over machines (a job array on a shared file system): `--task_index=$SLURM_ARRAY_TASK_ID
--num_tasks=N` makes each task compute its share of the chunks into the same --output_dir; the
task that finds every chunk present writes the table (or rerun once with the defaults).
"""

from __future__ import annotations

import cpu_devices  # noqa: F401  (first: one XLA CPU device per core)

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import env as aenv
from mbalchemy import search, train
from mbalchemy.agents import evaluation, sweep

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Training workdir of the world model "
                                  "(omit to run only the oracle-model planner and baselines).")
_CHECKPOINT_STEP = flags.DEFINE_integer("checkpoint_step", None, "Checkpoint step (default latest).")
_EXPANSIONS = flags.DEFINE_list("expansions", ["100", "500", "1250"], "Expansions per real step.")
_EVAL_SET = flags.DEFINE_bool("evaluation_set", True, "Use DeepMind's evaluation episodes.")
_FIRST = flags.DEFINE_integer("first", 100, "With --evaluation_set: the first N episodes.",
                              lower_bound=1, upper_bound=1000)
_EPISODES = flags.DEFINE_integer("episodes", 100, "Random episodes (--noevaluation_set).", lower_bound=1)
_LEVEL = flags.DEFINE_enum("level", aenv.DEFAULT_LEVEL, sorted(aenv.LEVELS), "Level (random episodes).")
_BATCH = flags.DEFINE_integer("batch", 50, "Episodes per lockstep batch (sharded over devices).",
                              lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "PRNG seed.")
_OUTPUT_DIR = flags.DEFINE_string("output_dir", None, "Sweep directory (resumed if it exists).",
                                  required=True)
_ORACLE = flags.DEFINE_bool("oracle_planner", True, "Also run the oracle-model planner.")
_BAYES = flags.DEFINE_bool("bayes_planner", False, "Also run the planner with the exact Bayesian "
                           "model (posterior predictive; mbalchemy.search.bayes).")
_CAPACITY = flags.DEFINE_integer("bayes_capacity", 2048, "Particles per search of the Bayes "
                                 "model (a multiple of 32).", lower_bound=32)
_BASELINES = flags.DEFINE_bool("baselines", True, "Also run the random heuristic and exact oracle.")
_TEMPERATURE = flags.DEFINE_float("temperature", 0.55, "Root temperature T.")
_C1 = flags.DEFINE_float("c1", 0.57, "Exploration C1.")
_C2 = flags.DEFINE_float("c2", 16.15, "Exploration C2.")
_K = flags.DEFINE_integer("num_samples", 3, "Samples per chance node K.", lower_bound=1)
_GAMMA = flags.DEFINE_float("discount", 0.99, "Discount.")
_Q_TRANSFORM = flags.DEFINE_enum("q_transform", "minmax", list(search.SearchConfig.Q_TRANSFORMS),
                                 "Q in the selection score: minmax (MuZero) or none (raw).")
_HORIZON = flags.DEFINE_enum("horizon", "episode", list(search.SearchConfig.HORIZONS),
                             "Where the lookahead ends: the episode's end (Algorithm 1) or the "
                             "root's trial's end.")
_LEAF = flags.DEFINE_enum("leaf_value", "zero", list(search.SearchConfig.LEAF_VALUES),
                          "Value of a new leaf: zero (Algorithm 1), cash_in (the return of "
                          "putting its positive stones into the cauldron now) or revealed (the "
                          "rest of the trial's optimum under the chemistry that produced it; "
                          "Bayes and oracle models) or learned (the learned model's value "
                          "head's estimate of it; a checkpoint with a value head).")
_BACKUP = flags.DEFINE_enum("backup", "mean", list(search.SearchConfig.BACKUPS),
                            "Backup: mean (Algorithm 1: Q averages the returns) or max (Bellman: "
                            "Q = r + gamma E[V], V = max(leaf value, Q of the expanded actions)).")
_ROOT = flags.DEFINE_enum("root_selection", "uct", list(search.SearchConfig.ROOT_SELECTIONS),
                          "Root: uct (Algorithm 1, action drawn from N^(1/T)) or gumbel "
                          "(Gumbel-top-k and sequential halving).")
_GUMBEL_M = flags.DEFINE_integer("gumbel_actions", 16, "Root actions considered by the Gumbel "
                                 "root.", lower_bound=1)
_REUSE = flags.DEFINE_bool("reuse_subtree", False, "The Bayes- and oracle-model planners start "
                           "each search from the last one's subtree under the action played and "
                           "the observation seen.")
_TASK_INDEX = flags.DEFINE_integer("task_index", 0, "This task's index in a job array "
                                   "(e.g. $SLURM_ARRAY_TASK_ID).", lower_bound=0)
_NUM_TASKS = flags.DEFINE_integer("num_tasks", 1, "Tasks sharing the sweep's chunks.", lower_bound=1)
_DISTINCT = flags.DEFINE_bool("distinct_actions", True, "Search only distinct actions (no certain "
                              "no-ops, one potion per colour); --nodistinct_actions: all 40.")


def parse_expansions(values) -> list[int]:
  try:
    out = [int(v) for v in values]
  except ValueError as e:
    raise app.UsageError(f"--expansions must be integers, got {values}") from e
  if any(e < 1 for e in out):
    raise app.UsageError(f"--expansions must be >= 1, got {out}")
  return out


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.quiet_checkpoint_logs()
  # A sweep continued with other budgets keeps its earlier rows in the table.
  expansions = sorted(set(parse_expansions(_EXPANSIONS.value))
                      | set(sweep.saved_expansions(_OUTPUT_DIR.value)))
  config = search.SearchConfig(num_samples=_K.value, discount=_GAMMA.value, c1=_C1.value, c2=_C2.value,
                               temperature=_TEMPERATURE.value, q_transform=_Q_TRANSFORM.value,
                               horizon=_HORIZON.value, leaf_value=_LEAF.value,
                               root_selection=_ROOT.value, gumbel_actions=_GUMBEL_M.value,
                               backup=_BACKUP.value)
  settings = evaluation.settings_for(
      evaluation_set=_EVAL_SET.value, first=_FIRST.value, episodes=_EPISODES.value, level=_LEVEL.value,
      seed=_SEED.value, batch=_BATCH.value, expansions=expansions, checkpoint=_CHECKPOINT.value,
      checkpoint_step=_CHECKPOINT_STEP.value, search_config=config,
      distinct_only=_DISTINCT.value, bayes_capacity=_CAPACITY.value if _BAYES.value else None,
      reuse_subtree=_REUSE.value)
  if _CAPACITY.value % 32:
    raise app.UsageError(f"--bayes_capacity={_CAPACITY.value} must be a multiple of 32")
  env_params = aenv.make_params(_LEVEL.value)
  rows = evaluation.planner_rows(expansions, config, checkpoint=_CHECKPOINT.value,
                                 checkpoint_step=_CHECKPOINT_STEP.value,
                                 oracle_planner=_ORACLE.value, env_params=env_params,
                                 distinct_only=_DISTINCT.value, bayes_planner=_BAYES.value,
                                 bayes_capacity=_CAPACITY.value, reuse_subtree=_REUSE.value)
  if _BASELINES.value:
    rows += evaluation.baseline_rows()
  if not rows:
    raise app.UsageError("nothing to evaluate: give --checkpoint, --bayes_planner, --oracle_planner or "
                         "--baselines")
  if _TASK_INDEX.value >= _NUM_TASKS.value:
    raise app.UsageError(f"--task_index={_TASK_INDEX.value} must be < --num_tasks={_NUM_TASKS.value}")
  done = evaluation.run(_OUTPUT_DIR.value, settings, rows, task_index=_TASK_INDEX.value,
                        num_tasks=_NUM_TASKS.value)
  if len(done) < len(rows):
    print(f"task {_TASK_INDEX.value} of {_NUM_TASKS.value}: its chunks are done; the table is "
          "written by the task that finds every chunk (or rerun without --task_index).")
    return
  with open(f"{_OUTPUT_DIR.value}/results.md") as f:
    print(f.read())
  print(f"wrote {_OUTPUT_DIR.value}/results.json, results.md, results.png")


if __name__ == "__main__":
  cli.run(main)
