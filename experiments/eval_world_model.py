"""Validation entropy (total and split) of a world-model checkpoint on held-out episodes.

  python experiments/eval_world_model.py --workdir=runs/cpu --episodes=1000 --output=runs/cpu/eval.json
  ... --plot=docs/by_trial.png --plot_with=artifacts/cpu_world_model_v2/eval_11000.json
  python experiments/eval_world_model.py --plot=docs/by_trial.png --plot_with=a.json,b.json  # redraw
  python experiments/eval_world_model.py --bayes --episodes=200 --output=docs/bayes_floor.json

`--bayes` evaluates the exact Bayesian predictor (`mbalchemy.model.bayes`: the posterior
predictive over every chemistry of the level) on the same episodes instead of a checkpoint:
the lowest validation entropy any model can reach on them.

Unit: nats per predicted step, summed over the 39 observation dimensions and the reward, averaged
over the 200 predicted steps (paper: 1.31 in total, 0.066 in the chemistry part). The second
table spreads them over the 10 trials: the chemistry and rest parts in nats per predicted step of
the trial, and the NLL of the trial's fresh items above their entropy if uniform (3 ln 8 + 12 ln 6
nats: what is left is the stones' reward indicators, which depend on the chemistry). A model that
infers the chemistry from the history has both falling from trial to trial.
"""

from __future__ import annotations

import json
import os
import time

import ml_collections
import numpy as np
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import data, train
from mbalchemy.model import bayes

_WORKDIR = flags.DEFINE_string("workdir", None, "Training run directory (or --bayes).")
_BAYES = flags.DEFINE_bool("bayes", False, "Evaluate the exact Bayesian predictor instead.")
_SEED = flags.DEFINE_integer("seed", 0, "With --bayes: the dataset seed (config data.seed; all "
                             "presets use 0, so the episodes are those the models are scored on).")
_LEVEL = flags.DEFINE_string("level", data.DatasetSpec.level, "With --bayes: the level.")
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: latest).")
_EPISODES = flags.DEFINE_integer("episodes", 1000, "Held-out validation episodes.", lower_bound=1)
_BATCH = flags.DEFINE_integer("batch", 50, "Episodes per evaluation batch.", lower_bound=1)
_OUTPUT = flags.DEFINE_string("output", None, "Optional JSON output path.")
_PLOT = flags.DEFINE_string("plot", None, "Optional PNG: chemistry part per trial.")
_PLOT_WITH = flags.DEFINE_list("plot_with", [], "Earlier --output JSON files drawn in the plot too.")

PAPER = train.losses.PAPER
FRESH_ITEMS_NATS = bayes.FRESH_ITEMS_NATS  # 3 ln 8 + 12 ln 6: a trial's fresh items if uniform.


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _BAYES.value and _WORKDIR.value:
    raise app.UsageError("give one of --workdir=DIR and --bayes, not both")
  if not (_BAYES.value or _WORKDIR.value):
    if not (_PLOT.value and _PLOT_WITH.value):
      raise app.UsageError("give --workdir=DIR or --bayes (or only --plot with --plot_with)")
    _plot([_load(p) for p in _PLOT_WITH.value], _PLOT.value)  # redraw from saved results
    return
  train.quiet_checkpoint_logs()
  start = time.perf_counter()
  if _BAYES.value:
    spec = data.DatasetSpec(seed=_SEED.value, level=_LEVEL.value)
    source, step = "bayes", 0
    result = train.evaluate_bayes(spec, _EPISODES.value, _BATCH.value)
  else:
    config_path = os.path.join(_WORKDIR.value, train.loop.CONFIG_FILE)
    if not os.path.isfile(config_path):
      raise app.UsageError(f"--workdir={_WORKDIR.value}: no {train.loop.CONFIG_FILE} there; "
                           "expected a training run directory (config.json, checkpoints/)")
    with open(config_path) as f:
      config = ml_collections.ConfigDict(train.upgrade_saved_config(json.load(f)))
    net, params, step = train.restore_params(_WORKDIR.value, config, _STEP.value)
    spec = train.build(config)[2]
    source = _WORKDIR.value
    result = train.evaluate(net, params, spec, _EPISODES.value, _BATCH.value)
  out = {"workdir": source, "step": step, "episodes": _EPISODES.value, "level": spec.level,
         "seed": spec.seed, **result, "wall_s": time.perf_counter() - start}
  print("| part | nats per predicted step | paper |\n|---|---:|---:|")
  for part in ("total", "trial_start", "chemistry", "rest"):
    print(f"| {part} | {result[part]:.4f} | {PAPER.get(part, '')} |")
  print(f"{source} (step {step}), {_EPISODES.value} validation episodes, {out['wall_s']:.1f} s")
  steps = np.bincount(train.trial_of_prediction(), minlength=10)  # predicted steps per trial
  n = len(train.trial_of_prediction())
  by = {k: np.asarray(v) * n for k, v in result["by_trial"].items()}  # nats per episode
  print(f"\n| trial | chemistry (nats/step) | rest (nats/step) | start: NLL - {FRESH_ITEMS_NATS:.2f} |"
        "\n|---:|---:|---:|---:|")
  for k in range(len(steps)):
    start_excess = f"{by['trial_start'][k] - FRESH_ITEMS_NATS:.3f}" if k else "-"
    print(f"| {k + 1} | {by['chemistry'][k] / steps[k]:.3f} | {by['rest'][k] / steps[k]:.3f} | "
          f"{start_excess} |")
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      json.dump(out, f, indent=1)
  if _PLOT.value:
    _plot([out] + [_load(p) for p in _PLOT_WITH.value], _PLOT.value)


def _load(path):
  with open(path) as f:
    out = json.load(f)
  if "by_trial" not in out:
    raise ValueError(f"{path} has no 'by_trial' entry: re-run this script with --output on it")
  return out


def _plot(results, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
  steps = np.bincount(train.trial_of_prediction(), minlength=10)  # predicted steps per trial
  trials = np.arange(1, len(steps) + 1)
  for r in results:
    name = "exact Bayesian predictor" if r["workdir"] == "bayes" else f"{r['workdir']} @ {r['step']}"
    label = f"{name} (total {r['total']:.3f})"
    chem = np.asarray(r["by_trial"]["chemistry"]) * len(train.trial_of_prediction()) / steps
    start = np.asarray(r["by_trial"]["trial_start"]) * len(train.trial_of_prediction())
    axes[0].plot(trials, chem, "o-", label=label)
    axes[1].plot(trials[1:], start[1:] - FRESH_ITEMS_NATS, "o-", label=label)
  axes[0].axhline(PAPER["chemistry"], color="k", ls=":", lw=1,
                  label=f"paper's model: {PAPER['chemistry']} (mean over the episode, quoted)")
  axes[0].set(xlabel="trial", ylabel="nats per predicted step",
              title="chemistry part (stones inside a trial)")
  axes[1].set(xlabel="trial", ylabel="nats above the fresh items' entropy",
              title=f"trial start: NLL - {FRESH_ITEMS_NATS:.2f} nats")
  for ax in axes:
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
  axes[0].legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  print(f"plot: {path}")


if __name__ == "__main__":
  cli.run(main)
