"""The main job: data -> world model -> planner evaluation -> Table 1 and plot.

  python experiments/run_pipeline.py                      # smoke preset, minutes on a CPU
  python experiments/run_pipeline.py --config=configs/world_model.py:cpu --workdir=runs/cpu_pipeline
  python experiments/run_pipeline.py --config=configs/world_model.py:paper --expansions=100,500,1250 \
      --first=250 --batch=250 --workdir=runs/paper                     # on an accelerator

Every stage resumes: rerunning with the same --workdir continues training from its last
checkpoint and the evaluation from its last finished chunk.
"""

from __future__ import annotations

import os
import time

import jax
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)
from ml_collections import config_flags

from mbalchemy import data, search, train
from mbalchemy import env as aenv
from mbalchemy.agents import evaluation

_CONFIG = config_flags.DEFINE_config_file("config", "configs/world_model.py:smoke",
                                          "World-model training config[:preset].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "runs/pipeline", "Pipeline directory.")
_EXPANSIONS = flags.DEFINE_list("expansions", ["25", "100"], "Planner budgets (expansions per step).")
_FIRST = flags.DEFINE_integer("first", 10, "Evaluation-set episodes to play.", lower_bound=1,
                              upper_bound=1000)
_BATCH = flags.DEFINE_integer("batch", 10, "Episodes per lockstep batch.", lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "Evaluation seed.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.quiet_checkpoint_logs()
  config, workdir = _CONFIG.value, _WORKDIR.value
  t0 = time.perf_counter()
  print(f"[1/3] data: {config.data.num_episodes or 'infinite'} uniform-random episodes of "
        f"{config.data.level}, generated on the device by index (seed {config.data.seed})")
  spec = data.DatasetSpec(seed=config.data.seed, level=config.data.level,
                          num_episodes=config.data.num_episodes)
  gen = jax.jit(data.train_batch, static_argnums=(0, 2))
  jax.block_until_ready(gen(spec, 0, config.train.batch_size))
  start = time.perf_counter()
  jax.block_until_ready(gen(spec, 1, config.train.batch_size))
  print(f"      one batch of {config.train.batch_size} episodes: {time.perf_counter() - start:.3f} s")

  model_dir = os.path.join(workdir, "model")
  print(f"[2/3] training the world model ({config.preset} preset, {config.train.num_steps} steps) "
        f"in {model_dir}")
  train.train(config, model_dir)
  net, params, step = train.restore_params(model_dir)
  val = train.evaluate(net, params, spec, config.train.eval_episodes, config.train.eval_batch_size)
  print("      validation entropy (nats/step): " + ", ".join(f"{k} {val[k]:.3f}" for k in train.losses.PARTS)
        + "  (paper: total 1.31, chemistry 0.066)")

  expansions = [int(e) for e in _EXPANSIONS.value]
  search_config = search.SearchConfig()
  eval_dir = os.path.join(workdir, "evaluation")
  print(f"[3/3] planner evaluation on the first {_FIRST.value} evaluation-set episodes at "
        f"{expansions} expansions, in {eval_dir}")
  settings = evaluation.settings_for(
      evaluation_set=True, first=_FIRST.value, episodes=None, level=aenv.DEFAULT_LEVEL,
      seed=_SEED.value, batch=_BATCH.value, expansions=expansions, checkpoint=model_dir,
      checkpoint_step=step, search_config=search_config)
  rows = evaluation.planner_rows(expansions, search_config, checkpoint=model_dir,
                                 checkpoint_step=step, env_params=aenv.make_params())
  evaluation.run(eval_dir, settings, rows + evaluation.baseline_rows())
  with open(os.path.join(eval_dir, "results.md")) as f:
    print(f.read())
  print(f"done in {time.perf_counter() - t0:.0f} s. Results: {eval_dir}/results.md, results.json, "
        f"results.png; model: {model_dir} (step {step}).")
  logging.info("pipeline finished")


if __name__ == "__main__":
  cli.run(main)
