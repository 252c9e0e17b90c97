"""The main job: data -> world model -> planner evaluation -> Table 1 and plot.

  python experiments/run_pipeline.py              # the default: first 30 episodes, ~4 min on 2 cores (3 min 57 s from a fresh clone, 2026-12-24)
  python experiments/run_pipeline.py --config=configs/world_model.py:cpu_icl --workdir=runs/icl \
      --expansions=100,500 --model=                        # train cpu_icl (~1 h), plan with it
  python experiments/run_pipeline.py --config=configs/world_model.py:paper --expansions=100,500,1250 \
      --first=250 --batch=250 --workdir=runs/paper --model=   # on an accelerator

Stages: [1/4] training data generated on the device by episode index; [2/4] a world model
trained from scratch with --config (the `smoke` preset by default: 60 steps, a demonstration of
the chain, whose planner is far below the baselines); [3/4] the learned-model planner with that
model at --expansions, searching with --search (default `main_job`: the trial horizon and
cash-in leaf values, which need no belief head); [4/4] the learned-model planner with the
committed trained model --model (default `artifacts/cpu_world_model_icl_belief`, the `cpu_icl`
model under its belief head) at --model_expansions, the Bayes-model planner (the exact posterior
predictive, `mbalchemy.search.models.posterior`; --nobayes_planner to skip) and the oracle-model
planner at the same budgets, all searching with --model_search (default `best_learned_v3`:
revealed leaf values from 1,024 belief particles cut by the real history, which the exact models
do without, T = 0, the tuned C1, C2, and a root that holds one chemistry plays its optimal trial
plan), then the random heuristic and
the exact oracle, all on the first --first evaluation-set episodes. The table (`<workdir>/evaluation/results.md`) labels each
planner row with its model. Every stage resumes: rerunning with the same --workdir continues
training from its last checkpoint and each evaluation from its last finished chunk.
"""

from __future__ import annotations

import json
import os
import time

import jax
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)
import search_flags  # --search=configs/search.py:<preset>
from ml_collections import config_flags

from mbalchemy import data, train
from mbalchemy import env as aenv
from mbalchemy.agents import evaluation

_CONFIG = cli.config_flag(config_flags.DEFINE_config_file, "config",
                          "configs/world_model.py:smoke", "World-model training config[:preset].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "runs/pipeline", "Pipeline directory.")
_EXPANSIONS = flags.DEFINE_list("expansions", ["25"], "Planner budgets with the model trained "
                                "here (expansions per step).")
_MODEL = flags.DEFINE_string("model", "artifacts/cpu_world_model_icl_belief", "A committed trained model "
                             "(training run directory) to plan with too; empty: none.")
_MODEL_EXPANSIONS = flags.DEFINE_list("model_expansions", ["100"], "Planner budgets with --model "
                                      "(and the oracle-model planner).")
_BAYES = flags.DEFINE_bool("bayes_planner", True, "Also plan with the exact Bayesian model at "
                           "--model_expansions.")
_SEARCH = search_flags.define("main_job")  # the model trained here (no belief head)
_MODEL_SEARCH = search_flags.define("best_learned_v3", name="model_search")
_FIRST = flags.DEFINE_integer("first", 30, "Evaluation-set episodes to play.", lower_bound=1,
                              upper_bound=1000)
_BATCH = flags.DEFINE_integer("batch", 30, "Episodes per lockstep batch.", lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "Evaluation seed.")


def _budgets(flag, values) -> list[int]:
  try:
    out = [int(v) for v in values]
  except ValueError:
    raise app.UsageError(f"--{flag} must be integers, got {values}") from None
  if any(e < 1 for e in out):
    raise app.UsageError(f"--{flag} must be >= 1, got {out}")
  return out


def _search():
  """The settings of the model trained here (stage 3)."""
  return search_flags.read(_SEARCH, switches=False)


def _model_search():
  """The settings of the committed model and of the reference planners (stage 4)."""
  return search_flags.read(_MODEL_SEARCH, switches=False, belief_particles=True, flag="model_search")


def _has_belief_head(model_dir) -> bool:
  return bool(train.saved_config(model_dir)["model"].get("belief_head"))


def _validation(net, params, spec, step, config, model_dir) -> dict:
  """The model's validation entropy by part, computed once per checkpoint step and episode
  settings (kept in <model_dir>/validation.json, so a rerun does not recompute it)."""
  path = os.path.join(model_dir, "validation.json")
  key = {"step": int(step), "episodes": config.train.eval_episodes,
         "batch": config.train.eval_batch_size, "seed": spec.seed, "level": spec.level}
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    if saved.get("key") == key:
      return saved["entropy"]
  val = train.evaluate(net, params, spec, config.train.eval_episodes, config.train.eval_batch_size)
  entropy = {k: float(val[k]) for k in train.losses.PARTS}
  with open(path + ".tmp", "w") as f:
    json.dump({"key": key, "entropy": entropy}, f, indent=1)
  os.replace(path + ".tmp", path)
  return entropy


def _evaluate(out_dir, checkpoint, step, expansions, rows, search):
  bayes = [r.info.capacity for r in rows if r.info.kind == "bayes_planner"]
  settings = evaluation.settings_for(
      evaluation_set=True, first=_FIRST.value, episodes=None, level=aenv.DEFAULT_LEVEL,
      seed=_SEED.value, batch=_BATCH.value, expansions=expansions, checkpoint=checkpoint,
      checkpoint_step=step, search_config=search.config,
      bayes_capacity=bayes[0] if bayes else None,
      belief_particles=search.belief_particles if checkpoint else 0)
  evaluation.run(out_dir, settings, rows)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  expansions = _budgets("expansions", _EXPANSIONS.value)
  model_expansions = _budgets("model_expansions", _MODEL_EXPANSIONS.value)
  search, model_search = _search(), _model_search()
  if _MODEL.value and not os.path.isdir(os.path.join(_MODEL.value, "checkpoints")):
    raise app.UsageError(f"--model={_MODEL.value}: no checkpoints/ there; expected a training run "
                         "directory (e.g. artifacts/cpu_world_model_icl_belief), or --model= for none")
  if _MODEL.value and model_search.config.leaf_value == "revealed" and not _has_belief_head(_MODEL.value):
    raise app.UsageError(
        f"--model={_MODEL.value} has no belief head, which the revealed leaf values of "
        f"--model_search ({model_search.label}) need: a model with one "
        "(artifacts/cpu_world_model_icl_belief), or --model_search=configs/search.py:main_job")
  train.quiet_checkpoint_logs()
  config, workdir = _CONFIG.value, _WORKDIR.value
  t0 = time.perf_counter()

  def stage(k, text):  # Stages 2-4 say when they start.
    print(f"[{k}/4] at {time.perf_counter() - t0:.0f} s: {text}")

  print(f"[1/4] data: {config.data.num_episodes or 'infinite'} uniform-random episodes of "
        f"{config.data.level}, generated on the device by index (seed {config.data.seed})")
  spec = data.DatasetSpec(seed=config.data.seed, level=config.data.level,
                          num_episodes=config.data.num_episodes)
  gen = jax.jit(data.train_batch, static_argnums=(0, 2))
  jax.block_until_ready(gen(spec, 0, config.train.batch_size))
  start = time.perf_counter()
  jax.block_until_ready(gen(spec, 1, config.train.batch_size))
  print(f"      one batch of {config.train.batch_size} episodes: {time.perf_counter() - start:.3f} s")

  model_dir = os.path.join(workdir, "model")
  stage(2, f"training a world model from scratch ({config.preset} preset, "
        f"{config.train.num_steps} steps) in {model_dir}")
  train.train(config, model_dir)
  net, params, step = train.restore_params(model_dir)
  val = _validation(net, params, spec, step, config, model_dir)
  print("      validation entropy (nats/step): " + ", ".join(f"{k} {val[k]:.3f}" for k in train.losses.PARTS)
        + "  (paper: total 1.31, chemistry 0.066)")

  eval_dir = os.path.join(workdir, "evaluation")
  trained_name = f"Model trained here ({config.preset}, {step} steps)"
  stage(3, f"the planner with that model at {expansions} expansions on the first "
        f"{_FIRST.value} evaluation-set episodes")
  _evaluate(os.path.join(eval_dir, "trained_here"), model_dir, step, expansions,
            evaluation.planner_rows(expansions, search.config, checkpoint=model_dir,
                                    checkpoint_step=step, oracle_planner=False,
                                    model_name=trained_name), search)
  parts = {"trained_here/": os.path.join(eval_dir, "trained_here")}
  model_name = "–"
  if _MODEL.value:
    _, _, model_step = train.restore_params(_MODEL.value)
    model_name = f"Committed model {os.path.basename(os.path.normpath(_MODEL.value))} (step {model_step})"
    stage(4, f"the planner with {_MODEL.value}"
          + (", the Bayes-model planner" if _BAYES.value else "")
          + f" and the oracle-model planner at {model_expansions} expansions, the random "
          "heuristic and the exact oracle, same episodes")
    rows = evaluation.planner_rows(model_expansions, model_search.config, checkpoint=_MODEL.value,
                                   checkpoint_step=model_step, env_params=aenv.make_params(),
                                   model_name=model_name, bayes_planner=_BAYES.value,
                                   belief_particles=model_search.belief_particles)
    _evaluate(os.path.join(eval_dir, "committed"), _MODEL.value, model_step, model_expansions,
              rows + evaluation.baseline_rows(), model_search)
  else:
    stage(4, ("the Bayes-model planner and " if _BAYES.value else "")
          + "baselines on the same episodes (no --model)")
    rows = evaluation.planner_rows(model_expansions, model_search.config, checkpoint=None,
                                   oracle_planner=False, env_params=aenv.make_params(),
                                   bayes_planner=_BAYES.value)
    _evaluate(os.path.join(eval_dir, "committed"), None, None,
              model_expansions if _BAYES.value else [], rows + evaluation.baseline_rows(),
              model_search)
  parts[""] = os.path.join(eval_dir, "committed")
  caption = (f"Mean episode return ± s.e. on the first {_FIRST.value} evaluation-set episodes, seed "
             f"{_SEED.value}; search: {search.label} for the model trained here, "
             f"{model_search.label} for the others. Planner rows "
             f"are labelled with their model: '{trained_name}' is this run's demonstration model, "
             f"'{model_name}' the committed trained one, the Bayes model the exact posterior "
             "predictive (no learning), the oracle model the true chemistry (privileged).")
  evaluation.write_combined(eval_dir, parts, caption)
  with open(os.path.join(eval_dir, "results.md")) as f:
    print(f.read())
  print(f"done in {time.perf_counter() - t0:.0f} s. Results: {eval_dir}/results.md, results.json, "
        f"results.png; model trained here: {model_dir} (step {step}).")
  logging.info("pipeline finished")


if __name__ == "__main__":
  cli.run(main)
