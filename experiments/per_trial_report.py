"""Per-trial returns of planners beside the ideal observer and the exact oracle.

  python experiments/per_trial_report.py \
      --row="Bayes model, best_learned settings, 500=docs/sweeps/best_bayes_all:bayes_planner_500" \
      --row="learned model (belief head), 500=docs/sweeps/learned_perceived_belief_500:planner_500" \
      --output=docs/per_trial

Reads each row's finished chunks (episodes 0..n-1 of the evaluation set, so a running sweep
gives what it has), pairs them with DeepMind's released ideal-observer and search-oracle trial
returns on the same episodes, and writes <output>.md (per-trial means, then each planner's
paired gap to the ideal observer by trial; with --paired_to, each planner's paired difference
to that row), <output>.json and <output>.png.
"""

from __future__ import annotations

import json

import numpy as np
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)
from mbalchemy.agents import report
from mbalchemy.env import evaluation_set

_ROWS = flags.DEFINE_multi_string("row", [], "LABEL=SWEEP_DIR:ROW (repeatable), e.g. "
                                  "'Bayes model=docs/sweeps/best_bayes_all:bayes_planner_500'.")
_OUTPUT = flags.DEFINE_string("output", "docs/per_trial", "Output path without extension.")
_PAIRED_TO = flags.DEFINE_string("paired_to", None, "LABEL of one --row: also tabulate every "
                                 "other row's paired difference to it, on the episodes both hold.")


def _parse(spec: str):
  label, sep, rest = spec.partition("=")
  sweep_dir, sep2, row = rest.rpartition(":")
  if not (sep and sep2 and label and sweep_dir and row):
    raise app.UsageError(f"--row={spec!r}: expected LABEL=SWEEP_DIR:ROW")
  try:
    return label, report.chunk_trial_returns(sweep_dir, row)
  except ValueError as e:
    raise app.UsageError(f"--row={spec!r}: {e}") from e


def main(argv):
  del argv
  if not _ROWS.value:
    raise app.UsageError("no --row given; expected at least one LABEL=SWEEP_DIR:ROW")
  planners = dict(_parse(spec) for spec in _ROWS.value)
  es = evaluation_set.load()
  rows = report.per_trial_rows(planners, np.asarray(es.ideal_observer, np.float64),
                               np.asarray(es.search_oracle, np.float64))
  md = report.per_trial_markdown(rows)
  paired = []
  if _PAIRED_TO.value is not None:
    if _PAIRED_TO.value not in planners:
      raise app.UsageError(f"--paired_to={_PAIRED_TO.value!r}: expected the LABEL of a --row "
                           f"({', '.join(planners)})")
    paired = report.paired_to(planners, _PAIRED_TO.value)
    md += "\n\n" + report.paired_markdown(paired, _PAIRED_TO.value)
  print(md)
  with open(_OUTPUT.value + ".md", "w") as f:
    f.write(f"Evaluation set, seed 0; rows from `{'`, `'.join(_ROWS.value)}`.\n\n{md}\n")
  with open(_OUTPUT.value + ".json", "w") as f:
    json.dump({"rows": rows, "paired_to": _PAIRED_TO.value, "paired": paired,
               "sources": _ROWS.value}, f, indent=1)
  report.plot_per_trial(_OUTPUT.value + ".png", rows,
                        "per-trial return against the ideal observer (evaluation set, seed 0)")
  print(f"wrote {_OUTPUT.value}.md, .json, .png")


if __name__ == "__main__":
  cli.run(main)
