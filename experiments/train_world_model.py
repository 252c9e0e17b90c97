"""Trains the world model (resumes automatically from --workdir).

  python experiments/train_world_model.py --config=configs/world_model.py:cpu --workdir=runs/cpu
  python experiments/train_world_model.py --config=configs/world_model.py:paper --workdir=runs/paper \
      --config.train.batch_size=500

Writes <workdir>/config.json, metrics.jsonl (train and validation entropy, split) and orbax
checkpoints; a rerun with the same workdir continues exactly where it stopped.
"""

from __future__ import annotations

import sys

import jax
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)
from ml_collections import config_flags

from mbalchemy import train

_CONFIG = config_flags.DEFINE_config_file("config", "configs/world_model.py:smoke",
                                          "Training config file[:preset].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (created; resumed if it exists).",
                               required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.quiet_checkpoint_logs()
  logging.info("devices: %s", jax.devices())
  try:
    state = train.train(_CONFIG.value, _WORKDIR.value)
  except train.NonFiniteLossError as e:
    logging.error("%s", e)
    sys.exit(1)
  logging.info("finished at step %d", int(state.step))


if __name__ == "__main__":
  cli.run(main)
