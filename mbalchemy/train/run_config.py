"""A run's saved config: which settings a resumed run may change, and the checks on them.

`train` writes the config of every run to `<workdir>/config.json`. A resumed
run must be the same experiment: only how long it runs, how often it logs and
checkpoints, the cool-down (as long as the learning rates of the steps already
taken stay the same) and the micro-batching may change. config.json carries a
format version; an older one is upgraded step by step (fields added since are
filled in with the value that reproduces the run), so older workdirs stay
resumable and evaluable.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mbalchemy import formats
from mbalchemy.train import state as state_lib

CONFIG_FILE = "config.json"


# Fields a resumed run may change: how long it runs, how often it logs, the schedule's
# cool-down (checked separately: the learning rates of the steps already taken must not change)
# and the micro-batching (only float rounding changes, and dropout masks where dropout is on).
_RESUMABLE_CHANGES = {"num_steps", "log_every", "eval_every", "checkpoint_every", "decay_steps",
                      "microbatch_size"}


# Format versions of config.json. A change to what a saved config means (a field added, renamed
# or retired) bumps `FORMAT_VERSION` and adds one upgrade step from the version before it, so a
# run saved by any version loads as the experiment it was.
#   1: every config.json written before versions (no "format_version" field; the fields below
#      were added or retired along the way);
#   2: the same fields as the presets of 2026-12-17, with "format_version": 2.
FORMAT_VERSION = 2
FORMAT_KEY = formats.FORMAT_KEY

# Version 1 -> 2. Fields added while configs were version 1, with the value that reproduces the
# runs saved before each existed.
_V1_ADDED_FIELDS = {
    "model": {"action_features": False, "outcome_memory": False, "copy_edit_head": False,
              "value_head": False, "belief_head": False, "value_hidden": 256, "value_discount": 0.99,
              "belief_frame": "latent", "belief_inputs": "all"},
    "train": {"init_from": "", "trainable": "all", "value_weight": 1.0},
}
# ... and the experimental switches retired once their probes of 2026-12-14 were recorded
# (BUILD.md), with their neutral values and the last commit that has them. A saved config
# holding one at its neutral value loads as before; a run that used one needs that commit.
_V1_RETIRED_FIELDS = {
    "model": {"chemistry_probe": False, "positions": "sinusoidal", "scale_embeddings": False,
              "token_shift": False, "transition_features": False, "trial_clock": False},
    "train": {"probe_weight": 0.0},
}
RETIRED_AT = "ac78755"


def _upgrade_from_v1(saved: dict) -> dict:
  for section, fields in _V1_RETIRED_FIELDS.items():
    for name, neutral in fields.items():
      value = saved.get(section, {}).pop(name, neutral)
      if value != neutral:
        raise ValueError(f"this run used {section}.{name}={value!r}, a switch retired after its "
                         f"probe (BUILD.md); evaluate or resume it with commit {RETIRED_AT}")
  for section, fields in _V1_ADDED_FIELDS.items():
    for name, value in fields.items():
      saved.setdefault(section, {}).setdefault(name, value)
  return saved


_UPGRADES = {1: _upgrade_from_v1}  # version v -> the step that makes it v + 1.


def upgrade_saved_config(saved: dict) -> dict:
  """A saved config.json dict as the current version's config (without its version field):
  each upgrade step from its version on, in order.

  Raises:
    ValueError: the run used a retired switch (naming it and the commit that has it), or was
      written by a newer version of the code.
  """
  return formats.upgrade(saved, FORMAT_VERSION, _UPGRADES, CONFIG_FILE)


def check_resumable(workdir: str, config) -> dict | None:
  """The saved config of `workdir` (None for a new run); raises if `config` cannot resume it."""
  path = os.path.join(workdir, CONFIG_FILE)
  if not os.path.exists(path):
    return None
  try:
    with open(path) as f:
      saved = upgrade_saved_config(json.load(f))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ValueError(f"{path}: the run's config is corrupt or truncated ({e}); restore it (e.g. "
                     "from git or a copy of the run): it pins what the checkpoints were made "
                     "with") from e
  current = json.loads(config.to_json_best_effort())
  strip = lambda c: {k: ({kk: vv for kk, vv in v.items() if kk not in _RESUMABLE_CHANGES}
                         if isinstance(v, dict) else v) for k, v in c.items()}
  if strip(saved) != strip(current):
    raise ValueError(f"{workdir} holds a run with an incompatible config ({path}); use a new "
                     f"--workdir or the same config.\nsaved:   {saved}\nrequested: {current}")
  return saved


def check_schedule_history(saved: dict, config, done: int) -> None:
  """Raises if resuming at step `done` with `config` changes the learning rate of a past step."""
  if done == 0:
    return
  steps = jnp.arange(done)
  old = state_lib.learning_rate_schedule(ml_collections.ConfigDict(saved["train"]))(steps)
  new = state_lib.learning_rate_schedule(config.train)(steps)
  changed = np.flatnonzero(~np.isclose(np.asarray(old), np.asarray(new), rtol=1e-6, atol=0.0))
  if changed.size:
    s = int(changed[0])
    raise ValueError(
        f"resuming at step {done} with train.num_steps={config.train.num_steps}, "
        f"train.decay_steps={config.train.get('decay_steps', 0)} changes the learning rate of "
        f"step {s} (already taken) from {float(old[s]):.3g} to {float(new[s]):.3g}; a cool-down "
        f"may only start at or after the restored step (num_steps - decay_steps >= {done})")


def write_config(workdir: str, config) -> None:
  """Writes `config` as `<workdir>/config.json` (what `check_resumable` reads back); on
  multi-host runs process 0 writes it."""
  if jax.process_index():
    return
  with open(os.path.join(workdir, CONFIG_FILE), "w") as f:
    json.dump({**json.loads(config.to_json_best_effort()), FORMAT_KEY: FORMAT_VERSION}, f,
              indent=1)
