"""Plots a training run's entropy (total and split) against steps, next to the paper's values,
and the chemistry part per trial at each validation (the in-context inference: a falling
profile), against the exact Bayesian predictor's profile.

  python experiments/plot_training.py --workdir=runs/cpu --output=docs/cpu_training.png
  ... --compare=artifacts/cpu_world_model   # another run's validation points, dashed
  ... --floor=docs/bayes_floor.json          # the exact Bayesian predictor's parts, dotted
"""

from __future__ import annotations

import json
import os

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import model as wm
from mbalchemy import train

_WORKDIR = flags.DEFINE_string("workdir", None, "Training run directory.", required=True)
_OUTPUT = flags.DEFINE_string("output", None, "PNG path (default <workdir>/training.png).")
_COMPARE = flags.DEFINE_string("compare", None, "Another run directory whose validation points are "
                               "drawn dashed for comparison (e.g. an earlier preset).")

_FLOOR = flags.DEFINE_string("floor", None, "JSON of `eval_world_model.py --bayes --output`: its "
                             "total and chemistry parts are drawn as the floor.")

PAPER = train.losses.PAPER
# Irreducible: the fresh items of the 9 in-episode trial starts, per predicted step.
FLOOR_TRIAL_START = 9 * wm.bayes.FRESH_ITEMS_NATS / 200


def _plot_profiles(ax, records, floor):
  """Chemistry part per trial (nats per predicted step of the trial) of each validation."""
  per_step = 200 / 20  # by_trial entries are in the episode unit (per 200 steps)
  evals = [r for r in records if r["split"] == "validation" and "by_trial" in r]
  cmap = plt.get_cmap("viridis")
  trials = range(1, 11)
  for i, r in enumerate(evals):
    ax.plot(trials, [x * per_step for x in r["by_trial"]["chemistry"]], "o-", ms=3,
            color=cmap(i / max(len(evals) - 1, 1)), label=f"step {r['step']}")
  if "by_trial" in floor:
    ax.plot(trials, [x * per_step for x in floor["by_trial"]["chemistry"]], "s:", ms=3,
            color="tab:green", label="exact Bayesian predictor")
  ax.set_yscale("log")
  ax.set_xticks(list(trials))
  ax.set_xlabel("trial")
  ax.set_ylabel("chemistry part, nats per predicted step")
  ax.set_title("in-context inference: chemistry part per trial", fontsize=9)
  ax.legend(fontsize=6, ncol=2)


def main(argv):
  del argv
  records = train.read_metrics(_WORKDIR.value)
  compare = train.read_metrics(_COMPARE.value) if _COMPARE.value else []
  floor = {}
  if _FLOOR.value:
    with open(_FLOOR.value) as f:
      floor = json.load(f)
  name = os.path.basename(os.path.normpath(_COMPARE.value or ""))
  fig, axes = plt.subplots(1, 3, figsize=(16, 4))
  _plot_profiles(axes[2], records, floor)
  for ax, parts in zip(axes, (("total", "trial_start"), ("chemistry", "rest"))):
    for part in parts:
      for split, style in (("train", "-"), ("validation", "o-")):
        pts = [(r["step"], r[part]) for r in records if r["split"] == split]
        if pts:
          ax.plot(*zip(*pts), style, ms=4, label=f"{part} ({split})", alpha=0.6 if split == "train" else 1)
      if _COMPARE.value:
        pts = [(r["step"], r[part]) for r in compare if r["split"] == "validation"]
        if pts:
          ax.plot(*zip(*pts), "x--", ms=4, color="gray", lw=1, label=f"{part} (validation, {name})")
      if part in PAPER:
        ax.axhline(PAPER[part], color="k", ls="--", lw=1, label=f"paper {part} {PAPER[part]}")
      if part in PAPER and part in floor:
        ax.axhline(floor[part], color="tab:green", ls=":", lw=1.5,
                   label=f"exact Bayesian predictor {part} {floor[part]:.3f}")
    if "trial_start" in parts:
      ax.axhline(FLOOR_TRIAL_START, color="gray", ls=":", lw=1,
                 label=f"trial-start floor {FLOOR_TRIAL_START:.3f}")
    ax.set_yscale("log")
    ax.set_xlabel("optimisation step")
    ax.set_ylabel("nats per predicted step")
    ax.legend(fontsize=7)
  title = f"World-model entropy, {_WORKDIR.value}"
  fig.suptitle(title + (f" (dashed: {_COMPARE.value})" if _COMPARE.value else ""), fontsize=9)
  fig.tight_layout()
  out = _OUTPUT.value or f"{_WORKDIR.value}/training.png"
  fig.savefig(out, dpi=120)
  print(f"wrote {out}")


if __name__ == "__main__":
  cli.run(main)
