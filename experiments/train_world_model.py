"""Trains the world model (resumes automatically from --workdir).

  python experiments/train_world_model.py --config=configs/world_model.py:cpu --workdir=runs/cpu
  python experiments/train_world_model.py --config=configs/world_model.py:paper --workdir=runs/paper \
      --config.train.batch_size=500

Writes <workdir>/config.json, metrics.jsonl (train and validation entropy, split) and orbax
checkpoints; a rerun with the same workdir continues exactly where it stopped.

Across hosts (e.g. a SLURM job of N nodes, one process per node, the workdir on a shared file
system): `srun python experiments/train_world_model.py --distributed ...` calls
`jax.distributed.initialize()` first (it reads the coordinator, process count and index from
the cluster's environment), so the data mesh spans every host's devices; the batch is
generated on the devices by episode index, so no host feeds data. Not tested on a multi-host
cluster here (this repository's machines are single-host).
"""

from __future__ import annotations

import sys

import jax
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)
from ml_collections import config_flags

from mbalchemy import train

_CONFIG = cli.config_flag(config_flags.DEFINE_config_file, "config",
                          "configs/world_model.py:smoke", "Training config file[:preset].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (created; resumed if it exists).",
                               required=True)
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() first "
                                 "(multi-host training; the cluster's environment gives the rest "
                                 "unless the three flags below are given).")
_COORDINATOR = flags.DEFINE_string("coordinator_address", None, "With --distributed: host:port of "
                                   "process 0 (else from the cluster's environment).")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "With --distributed: the processes.",
                                      lower_bound=1)
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "With --distributed: this process's index.",
                                   lower_bound=0)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  explicit = [f.value for f in (_COORDINATOR, _NUM_PROCESSES, _PROCESS_ID)]
  if any(v is not None for v in explicit) and not (_DISTRIBUTED.value and all(
      v is not None for v in explicit)):
    raise app.UsageError("--coordinator_address, --num_processes and --process_id go together, "
                         "with --distributed")
  if _DISTRIBUTED.value:
    # Collectives between CPU processes (the CPU backend only; accelerators use their own).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    logging.info("process %d of %d", jax.process_index(), jax.process_count())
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
