"""Evaluates the planner (learned, Bayes and oracle models) and the baselines on the same episodes.

  python experiments/evaluate_planner.py --checkpoint=runs/cpu --expansions=100,500,1250 \
      --evaluation_set --first=100 --batch=50 --output_dir=results/cpu \
      [--search=configs/search.py:best_learned] [--search.c1=1.0]

The search settings are a named preset of configs/search.py (`--search`, default `default`),
whose fields `--search.<field>=` override.

Writes <output_dir>/results.json, results.md (the paper's Table 1 layout, quoted rows labelled)
and results.png. Rerunning with the same --output_dir resumes; other settings are refused, except other
--expansions, which add rows to the sweep (the earlier rows stay in its table).

Over machines (a job array on a shared file system): `--task_index=$SLURM_ARRAY_TASK_ID
--num_tasks=N` makes each task compute its share of the chunks into the same --output_dir; the
task that finds every chunk present writes the table (or rerun once with the defaults).
`--queue` instead lets any number of processes (local, or tasks on a shared file system) take
the missing chunks one at a time as they free up, e.g. one a core:
`for k in 0 1; do MBALCHEMY_CPU_DEVICES=1 taskset -c $k python ... --queue & done`.
"""

from __future__ import annotations

import cpu_devices  # noqa: F401  (first: one XLA CPU device per core)

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)
import search_flags  # --search=configs/search.py:<preset>

from mbalchemy import env as aenv
from mbalchemy import train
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
_ORACLE = flags.DEFINE_bool("oracle_planner", False, "Also run the oracle-model planner (the true "
                            "chemistry: an upper bound; as slow as the Bayes model).")
_BAYES = flags.DEFINE_bool("bayes_planner", False, "Also run the planner with the exact Bayesian "
                           "model (posterior predictive; mbalchemy.search.models.posterior).")
_CAPACITY = flags.DEFINE_integer("bayes_capacity", 2048, "Particles per search of the Bayes "
                                 "model (a multiple of 32).", lower_bound=32)
_LEARNED = flags.DEFINE_bool("learned_planner", True, "With --checkpoint, run the learned-model "
                             "planner.")
_BELIEF = flags.DEFINE_bool("belief_planner", False, "With --checkpoint, also run the planner "
                            "with that model's root belief (its belief particles, cut by the "
                            "history) and the exact model's tree (mbalchemy.agents.belief_planning).")
_BASELINES = flags.DEFINE_bool("baselines", True, "Also run the random heuristic and exact oracle.")
_SEARCH = search_flags.define()
_TASK_INDEX = flags.DEFINE_integer("task_index", 0, "This task's index in a job array "
                                   "(e.g. $SLURM_ARRAY_TASK_ID).", lower_bound=0)
_NUM_TASKS = flags.DEFINE_integer("num_tasks", 1, "Tasks sharing the sweep's chunks.", lower_bound=1)
_QUEUE = flags.DEFINE_bool("queue", False, "Share the sweep with any number of processes started "
                           "the same way: each claims the next missing chunk nobody holds "
                           "(<chunk>.json.claim), so they stay balanced. Not with --num_tasks.")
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
  if _TASK_INDEX.value >= _NUM_TASKS.value:
    raise app.UsageError(f"--task_index={_TASK_INDEX.value} must be < --num_tasks={_NUM_TASKS.value}")
  if _QUEUE.value and _NUM_TASKS.value > 1:
    raise app.UsageError(f"--queue with --num_tasks={_NUM_TASKS.value}: a queue hands out the "
                         "chunks by claims; give one or the other")
  train.quiet_checkpoint_logs()
  # A sweep continued with other budgets keeps its earlier rows in the table.
  expansions = sorted(set(parse_expansions(_EXPANSIONS.value))
                      | set(sweep.saved_expansions(_OUTPUT_DIR.value)))
  setup = search_flags.read(_SEARCH)
  config = setup.config
  settings = evaluation.settings_for(
      evaluation_set=_EVAL_SET.value, first=_FIRST.value, episodes=_EPISODES.value, level=_LEVEL.value,
      seed=_SEED.value, batch=_BATCH.value, expansions=expansions, checkpoint=_CHECKPOINT.value,
      checkpoint_step=_CHECKPOINT_STEP.value, search_config=config,
      distinct_only=setup.distinct_actions,
      bayes_capacity=_CAPACITY.value if _BAYES.value else None, reuse_subtree=setup.reuse_subtree,
      search_preset=setup.label,
      belief_particles=setup.belief_particles if _CHECKPOINT.value else 0)
  if _CAPACITY.value % 32:
    raise app.UsageError(f"--bayes_capacity={_CAPACITY.value} must be a multiple of 32")
  env_params = aenv.make_params(_LEVEL.value)
  rows = evaluation.planner_rows(expansions, config, checkpoint=_CHECKPOINT.value,
                                 checkpoint_step=_CHECKPOINT_STEP.value,
                                 oracle_planner=_ORACLE.value, env_params=env_params,
                                 distinct_only=setup.distinct_actions, bayes_planner=_BAYES.value,
                                 bayes_capacity=_CAPACITY.value, reuse_subtree=setup.reuse_subtree,
                                 belief_particles=setup.belief_particles,
                                 learned_planner=_LEARNED.value, belief_planner=_BELIEF.value)
  if _BASELINES.value:
    rows += evaluation.baseline_rows()
  if rows:
    print(f"rows: {', '.join(r.name for r in rows)}; search: {setup.label}", flush=True)
  if not rows:
    raise app.UsageError("nothing to evaluate: give --checkpoint, --bayes_planner, --oracle_planner or "
                         "--baselines")
  done = evaluation.run(_OUTPUT_DIR.value, settings, rows, task_index=_TASK_INDEX.value,
                        num_tasks=_NUM_TASKS.value, queue=_QUEUE.value)
  if len(done) < len(rows):
    who = "this process" if _QUEUE.value else f"task {_TASK_INDEX.value} of {_NUM_TASKS.value}"
    print(f"{who}: its chunks are done; the table is written by the task that finds every "
          "chunk (or rerun without --task_index or --queue).")
    return
  with open(f"{_OUTPUT_DIR.value}/results.md") as f:
    print(f.read())
  print(f"wrote {_OUTPUT_DIR.value}/results.json, results.md, results.png")


if __name__ == "__main__":
  cli.run(main)
