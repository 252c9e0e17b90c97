"""The world model's architecture table: the paper's ablations and our additions, at equal steps.

  python experiments/architecture_table.py                       # every row, 6,000 steps each
  python experiments/architecture_table.py --rows=no_memory,gru_head --num_steps=3000
  python experiments/architecture_table.py --report_only         # redraw from what is finished

Each row of `configs/architecture.py` (the `cpu_icl` preset with a few fields changed) is trained
in <runs_dir>/steps_<num_steps>/<row> (resumed from its last checkpoint when the directory
exists: a session can end mid-run), then evaluated on the first --episodes held-out episodes
(the same for every row). Its config.json, metrics.jsonl and evaluation go to
<output_dir>/steps_<num_steps>/<row>/ (small: no checkpoint); a row found there, evaluated
for the same config, steps and episodes, is finished and read back (its run directory may be
gone). The `cpu_icl` row at the preset's
6,000 steps is the committed `artifacts/cpu_world_model_icl`, reused instead of retrained (its
saved config equals the row's).

Writes <output_dir>/steps_<num_steps>/table.md (total / trial_start / chemistry / rest in nats
per predicted step, the chemistry part in trials 1 and 10, with the quoted paper rows, the
committed `cpu` v3 model and the exact Bayesian floor), by_trial.png (the chemistry part per
trial of every row against the floor) and curves.png (the validation entropy during training).
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import ml_collections
import numpy as np
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # `configs` is a package at the repository root.
  sys.path.insert(0, _ROOT)

from configs import architecture  # noqa: E402  pylint: disable=wrong-import-position
from mbalchemy import train  # noqa: E402  pylint: disable=wrong-import-position

_ROWS = flags.DEFINE_list("rows", list(architecture.ROWS), "Rows to train and evaluate.")
_NUM_STEPS = flags.DEFINE_integer("num_steps", 6000, "Training steps of every row.", lower_bound=10)
_RUNS_DIR = flags.DEFINE_string("runs_dir", "runs/architecture", "Training run directories.")
_OUTPUT_DIR = flags.DEFINE_string("output_dir", "docs/architecture", "Table, plots, row files.")
_EPISODES = flags.DEFINE_integer("episodes", 200, "Held-out episodes of every evaluation.",
                                 lower_bound=1)
_REPORT_ONLY = flags.DEFINE_bool("report_only", False, "Only rebuild the table and plots.")

COMMITTED_CPU_ICL = "artifacts/cpu_world_model_icl"
REFERENCES = {"cpu v3 (the paper's architecture at this scale, committed)":
              "artifacts/cpu_world_model_v3/eval_6000.json",
              "exact Bayesian predictor (the floor)": "docs/bayes_floor.json"}
PARTS = ("total", "trial_start", "chemistry", "rest")


def per_trial_chemistry(result: dict) -> np.ndarray:
  """float[10]: the chemistry part in nats per predicted step of each trial (an evaluation's
  `by_trial` holds each trial's share of the per-step mean)."""
  trial = train.trial_of_prediction()
  steps = np.bincount(trial, minlength=10)
  return np.asarray(result["by_trial"]["chemistry"]) * len(trial) / steps


def row_dir(row: str) -> str:
  return os.path.join(_RUNS_DIR.value, f"steps_{_NUM_STEPS.value}", row)


def table_dir() -> str:
  """Where the table of --num_steps goes: one folder per step count, so that rows trained for
  another number of steps are neither mixed in nor overwritten."""
  return os.path.join(_OUTPUT_DIR.value, f"steps_{_NUM_STEPS.value}")


def committed_run(config: ml_collections.ConfigDict) -> str | None:
  """The committed run of `config`, if one was trained with exactly these settings."""
  path = os.path.join(COMMITTED_CPU_ICL, train.loop.CONFIG_FILE)
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    saved = ml_collections.ConfigDict(train.upgrade_saved_config(json.load(f)))
  same = lambda a, b: a.to_dict() == b.to_dict()
  return COMMITTED_CPU_ICL if same(saved.model, config.model) and same(saved.train, config.train) \
      and same(saved.data, config.data) else None


def finished_row(config: ml_collections.ConfigDict, out_dir: str, episodes: int) -> dict | None:
  """The evaluation in `out_dir` if it is of a run of `config` (its copied config.json) at the
  config's step count on `episodes` episodes; else None. The run's own directory is not needed:
  checkpoints are not committed, so a row finished on another machine or before a restart is
  read, not retrained."""
  paths = [os.path.join(out_dir, name) for name in ("eval.json", train.loop.CONFIG_FILE)]
  if not all(os.path.isfile(p) for p in paths):
    return None
  result, saved = (train.loop.read_json_file(p, what) for p, what in
                   zip(paths, ("the row's evaluation", "the row's config")))
  saved = ml_collections.ConfigDict(train.upgrade_saved_config(saved))
  same = all(saved[k].to_dict() == config[k].to_dict() for k in ("model", "train", "data"))
  if same and (result.get("step"), result.get("episodes")) == (config.train.num_steps, episodes):
    return result
  return None


def run_row(row: str) -> dict:
  """Trains (or resumes, or reuses) one row and evaluates it; returns its evaluation."""
  config = architecture.get_config(row, _NUM_STEPS.value)
  out_dir = os.path.join(table_dir(), row)
  os.makedirs(out_dir, exist_ok=True)
  result = finished_row(config, out_dir, _EPISODES.value)
  if result is not None:
    logging.info("row %s: finished earlier (%s)", row, out_dir)
    return result
  eval_path = os.path.join(out_dir, "eval.json")
  workdir = committed_run(config) or row_dir(row)
  if workdir == row_dir(row):
    logging.info("row %s: training %d steps in %s", row, _NUM_STEPS.value, workdir)
    train.train(config, workdir)
  net, params, step = train.restore_params(workdir)
  if step != _NUM_STEPS.value:
    raise app.UsageError(f"row {row}: {workdir} holds step {step}, expected {_NUM_STEPS.value}")
  spec = train.build(config)[2]
  result = {"row": row, "workdir": workdir, "step": step, "episodes": _EPISODES.value,
            **train.evaluate(net, params, spec, _EPISODES.value)}
  for name in (train.loop.CONFIG_FILE, "metrics.jsonl"):
    shutil.copyfile(os.path.join(workdir, name), os.path.join(out_dir, name))
  with open(eval_path, "w") as f:
    json.dump(result, f, indent=1)
  return result


def load_rows(output_dir: str) -> dict:
  """{row: evaluation} of every finished row under `output_dir`, in table order."""
  out = {}
  for row in architecture.ROWS:
    path = os.path.join(output_dir, row, "eval.json")
    if os.path.isfile(path):
      with open(path) as f:
        out[row] = json.load(f)
  return out


def profile_falls(result: dict) -> bool:
  """Whether the chemistry part in trial 10 is at most a third of trial 1's."""
  chem = per_trial_chemistry(result)
  return bool(chem[-1] <= chem[0] / 3)


def markdown(rows: dict, references: dict) -> str:
  """The table: our rows, then the references and the quoted paper rows; then the readings."""
  head = ("| row | steps | total | trial_start | chemistry | rest | chemistry, trial 1 | "
          "trial 10 | profile falls (10 ≤ 1/3 of 1) |\n|---|---:|---:|---:|---:|---:|---:|---:|---|")
  lines = [head]
  for name, r in list(rows.items()) + list(references.items()):
    label = architecture.ROWS[name].label if name in architecture.ROWS else name
    chem = per_trial_chemistry(r)
    lines.append(f"| {label} | {r.get('step', '–')} | " + " | ".join(
        f"{r[p]:.3f}" for p in PARTS) + f" | {chem[0]:.3f} | {chem[-1]:.3f} | "
        f"{'yes' if profile_falls(r) else 'no'} |")
  for name, (total, chem) in architecture.PAPER_ROWS.items():
    lines.append(f"| paper, quoted: {name} | ~750k | {total:.2f} | – | "
                 f"{'–' if chem is None else f'{chem:.3f}'} | – | – | – | – |")
  order = [r for r in architecture.PAPER_ORDER if r in rows]
  if len(order) == len(architecture.PAPER_ORDER):
    totals = [rows[r]["total"] for r in order]
    same = all(a < b for a, b in zip(totals, totals[1:]))
    lines.append("\nThe paper's ablations rank " + ("as in the paper" if same else
                 "differently from the paper") + " (GRU backbone < no GRU head < no final linear "
                 "layer in loss): " + " < ".join(f"{r} {t:.3f}" for r, t in
                                                  sorted(zip(order, totals), key=lambda x: x[1])) + ".")
  if "cpu_icl" in rows:
    needed = [r for r in ("no_memory", "no_copy_edit", "no_action_features")
              if r in rows and not profile_falls(rows[r])]
    lines.append("Additions the falling profile needs (the profile stops falling without them): "
                 + (", ".join(needed) if needed else "none of those measured") + ".")
  return "\n".join(lines) + "\n"


def plot(rows: dict, references: dict, output_dir: str) -> None:
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  fig, ax = plt.subplots(figsize=(7, 4))
  trials = np.arange(1, 11)
  for name, r in list(rows.items()) + list(references.items()):
    style = "k--" if "floor" in name else "o-"
    ax.plot(trials, per_trial_chemistry(r), style, label=f"{name} ({r['total']:.3f})")
  _save(fig, ax, os.path.join(output_dir, "by_trial.png"), xlabel="trial",
        ylabel="chemistry part, nats per predicted step",
        title="the chemistry part per trial (total in the legend)")
  fig, ax = plt.subplots(figsize=(7, 4))
  for name in rows:
    records = train.read_metrics(os.path.join(output_dir, name)) if os.path.isfile(
        os.path.join(output_dir, name, "metrics.jsonl")) else []
    val = [(m["step"], m["total"]) for m in records if m.get("split") == "validation"]
    if val:
      ax.plot(*zip(*val), "o-", label=name)
  _save(fig, ax, os.path.join(output_dir, "curves.png"), xlabel="training step",
        ylabel="validation entropy, nats per step", title="validation entropy during training")
  plt.close("all")


def _save(fig, ax, path: str, **labels) -> None:
  """One log-scale plot of the table's, labelled, with a grid and a legend, to `path`."""
  ax.set(yscale="log", **labels)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)


def report(output_dir: str) -> str:
  rows = load_rows(output_dir)
  references = {}
  for name, path in REFERENCES.items():
    if os.path.isfile(path):
      with open(path) as f:
        references[name] = json.load(f)
  text = markdown(rows, references)
  with open(os.path.join(output_dir, "table.md"), "w") as f:
    f.write(text)
  plot(rows, references, output_dir)
  return text


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  unknown = [r for r in _ROWS.value if r not in architecture.ROWS]
  if unknown:
    raise app.UsageError(f"--rows: unknown {unknown}; expected some of {list(architecture.ROWS)}")
  os.makedirs(table_dir(), exist_ok=True)
  train.quiet_checkpoint_logs()
  if not _REPORT_ONLY.value:
    for row in _ROWS.value:
      result = run_row(row)
      print(f"{row}: total {result['total']:.4f}, chemistry {result['chemistry']:.4f}", flush=True)
  print(report(table_dir()))


if __name__ == "__main__":
  cli.run(main)
