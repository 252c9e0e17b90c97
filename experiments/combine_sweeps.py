"""Merges finished sweep directories into one table and plot (e.g. Table 1 from several sweeps).

  python experiments/combine_sweeps.py --output_dir=docs/table1_bayes \
      --part="as printed=results/table1_bayes_printed" \
      --part="as printed=results/table1_bayes_printed_large" \
      --part="ours=results/table1_bayes_ours" --caption="..."

Each --part is NAME=DIR: the labels and curves of DIR's planner rows start with NAME (parts
with the same NAME join one curve, e.g. budgets run on different episode counts); each baseline
is taken from the first part that has it. Writes <output_dir>/results.{md,json,png}.
"""

from __future__ import annotations

import os

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy.agents import evaluation

_PARTS = flags.DEFINE_multi_string("part", [], "NAME=SWEEP_DIR (repeatable).")
_OUTPUT_DIR = flags.DEFINE_string("output_dir", None, "Where to write the table.", required=True)
_CAPTION = flags.DEFINE_string("caption", "", "The table's caption.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not _PARTS.value:
    raise app.UsageError("give at least one --part=NAME=SWEEP_DIR")
  parts, names = {}, {}
  for i, spec in enumerate(_PARTS.value):
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
      raise app.UsageError(f"--part={spec!r}: expected NAME=SWEEP_DIR")
    if not os.path.exists(os.path.join(path, "results.json")):
      raise app.UsageError(f"--part={spec!r}: {path}/results.json not found (is the sweep "
                           "finished?)")
    prefix = f"{i}:"
    parts[prefix], names[prefix] = path, name
  evaluation.write_combined(_OUTPUT_DIR.value, parts, _CAPTION.value, names)
  with open(os.path.join(_OUTPUT_DIR.value, "results.md")) as f:
    print(f.read())


if __name__ == "__main__":
  cli.run(main)
