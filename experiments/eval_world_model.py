"""Validation entropy (total and split) of a world-model checkpoint on held-out episodes.

  python experiments/eval_world_model.py --workdir=runs/cpu --episodes=1000 --output=runs/cpu/eval.json

Unit: nats per predicted step, summed over the 39 observation dimensions and the reward, averaged
over the 200 predicted steps (paper: 1.31 in total, 0.066 in the chemistry part).
"""

from __future__ import annotations

import json
import os
import time

import ml_collections
from absl import app, flags

from mbalchemy import train

_WORKDIR = flags.DEFINE_string("workdir", None, "Training run directory.", required=True)
_STEP = flags.DEFINE_integer("step", None, "Checkpoint step (default: latest).")
_EPISODES = flags.DEFINE_integer("episodes", 1000, "Held-out validation episodes.", lower_bound=1)
_BATCH = flags.DEFINE_integer("batch", 50, "Episodes per evaluation batch.", lower_bound=1)
_OUTPUT = flags.DEFINE_string("output", None, "Optional JSON output path.")

PAPER = {"total": 1.31, "chemistry": 0.066}


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.quiet_checkpoint_logs()
  with open(os.path.join(_WORKDIR.value, train.loop.CONFIG_FILE)) as f:
    config = ml_collections.ConfigDict(json.load(f))
  net, params, step = train.restore_params(_WORKDIR.value, config, _STEP.value)
  _, _, spec = train.build(config)
  start = time.perf_counter()
  result = train.evaluate(net, params, spec, _EPISODES.value, _BATCH.value)
  out = {"workdir": _WORKDIR.value, "step": step, "episodes": _EPISODES.value, **result,
         "wall_s": time.perf_counter() - start}
  print("| part | ours (nats/step) | paper |\n|---|---:|---:|")
  for part in ("total", "trial_start", "chemistry", "rest"):
    print(f"| {part} | {result[part]:.4f} | {PAPER.get(part, '')} |")
  print(f"checkpoint step {step}, {_EPISODES.value} validation episodes, {out['wall_s']:.1f} s")
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  app.run(main)
