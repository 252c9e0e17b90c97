"""The training run's metrics file: one JSON record a line, appended as the run goes.

Resuming from a checkpoint drops the records past the restored step (they are recomputed
identically); a corrupt line is an error naming the file and the line, except the partial
last line of a run killed while writing it.
"""

from __future__ import annotations

import json
import os

import jax
from absl import logging

METRICS_FILE = "metrics.jsonl"

# The training metrics averaged over each logging window (those the model computes).
LOGGED = ("total", "trial_start", "chemistry", "rest", "value_mse", "belief_ce", "grad_norm")


def append(workdir: str, record: dict) -> None:
  """Adds one record (a dict with its "step") to the run's metrics file."""
  if jax.process_index():  # Multi-host: one writer (every process computes the same record).
    return
  with open(os.path.join(workdir, METRICS_FILE), "a") as f:
    f.write(json.dumps(record) + "\n")


def parse(path: str, partial_last_ok: bool = False) -> list[dict]:
  """The records of a metrics file. A line that does not parse is an error naming the file and
  the line, except (with `partial_last_ok`) a last line without its newline: the partial write
  of a run killed while logging, dropped with a warning."""
  with open(path) as f:
    lines = f.read().split("\n")
  records = []
  for number, line in enumerate(lines, 1):
    if not line.strip():
      continue
    try:
      records.append(json.loads(line))
    except json.JSONDecodeError as e:
      if partial_last_ok and number == len(lines):  # no newline after it: cut short
        logging.warning("%s: dropping its last line, cut short (%s): %r", path, e, line[:80])
        continue
      raise ValueError(f"{path}, line {number}: not a JSON record ({e}); delete that line (or "
                       "restore the file) and rerun: the other records are kept") from e
  return records


def truncate(workdir: str, last_step: int) -> None:
  """Drops records past the restored step (they will be recomputed identically)."""
  path = os.path.join(workdir, METRICS_FILE)
  if jax.process_index() or not os.path.exists(path):
    return
  records = parse(path, partial_last_ok=True)
  with open(path, "w") as f:
    for r in records:
      if r["step"] <= last_step:
        f.write(json.dumps(r) + "\n")


def read_metrics(workdir: str) -> list[dict]:
  """The run's metric records (a corrupt line is a ValueError naming the file and the line)."""
  return parse(os.path.join(workdir, METRICS_FILE))
