"""Ablation table: rows of several sweeps on the same episodes, paired against a baseline sweep.

  python experiments/compare_sweeps.py --baseline="Algorithm 1 + min-max, distinct=results/a" \
      --variant="+ trial horizon=results/b" --variant="+ cash-in leaf value=results/c" \
      --output=docs/search_ablation.md

For every planner row of the baseline sweep (e.g. `bayes_planner_1250`) and every variant sweep
that has the same row on the same episodes, prints mean ± s.e. and the paired difference to the
baseline (mean and s.e. of the per-episode differences: the episodes are shared, so this is
far tighter than the two standard errors), as a Markdown table.
"""

from __future__ import annotations

import json
import os

import numpy as np
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

_BASELINE = flags.DEFINE_string("baseline", None, "NAME=SWEEP_DIR of the reference.",
                                required=True)
_VARIANTS = flags.DEFINE_multi_string("variant", [], "NAME=SWEEP_DIR (repeatable).")
_OUTPUT = flags.DEFINE_string("output", None, "Also write the table to this Markdown file.")


def _load(spec: str):
  name, sep, path = spec.partition("=")
  if not sep or not name or not path:
    raise app.UsageError(f"{spec!r}: expected NAME=SWEEP_DIR")
  file = os.path.join(path, "results.json")
  if not os.path.exists(file):
    raise app.UsageError(f"{spec!r}: {file} not found (is the sweep finished?)")
  with open(file) as f:
    return name, json.load(f)


def paired(base_returns, other_returns) -> tuple[float, float]:
  """Mean and standard error of the per-episode differences other - base."""
  d = np.asarray(other_returns, np.float64) - np.asarray(base_returns, np.float64)
  return float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))


def table(baseline, variants) -> str:
  base_name, base = baseline
  lines = ["| row | settings | mean ± s.e. | Δ vs baseline (paired) | wall (s) |",
           "|---|---|---:|---:|---:|"]
  for key, row in base["rows"].items():
    if not row.get("expansions"):
      continue
    returns = np.asarray(row["trial_returns"]).sum(-1)
    lines.append(f"| {row['label']} | {base_name} | {row['mean']:.1f} ± {row['se']:.1f} | – | "
                 f"{row['wall_s']:.0f} |")
    for name, sweep in variants:
      other = sweep["rows"].get(key)
      if other is None or len(other["trial_returns"]) != len(returns):
        continue
      diff, se = paired(returns, np.asarray(other["trial_returns"]).sum(-1))
      lines.append(f"| {row['label']} | {name} | {other['mean']:.1f} ± {other['se']:.1f} | "
                   f"{diff:+.1f} ± {se:.1f} | {other['wall_s']:.0f} |")
  return "\n".join(lines)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  baseline = _load(_BASELINE.value)
  variants = [_load(v) for v in _VARIANTS.value]
  for name, sweep in variants:
    if sweep["settings"].get("first") != baseline[1]["settings"].get("first") or \
       sweep["settings"].get("seed") != baseline[1]["settings"].get("seed"):
      raise app.UsageError(f"variant {name!r} is not on the baseline's episodes and seed")
  out = table(baseline, variants)
  print(out)
  if _OUTPUT.value:
    with open(_OUTPUT.value, "w") as f:
      f.write(out + "\n")


if __name__ == "__main__":
  cli.run(main)
