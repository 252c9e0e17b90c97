"""Summaries of episode returns (mean, standard error, per-trial means) and the one writer of a
sweep's results: results.json, results.md (a table in the paper's layout) and results.png."""

from __future__ import annotations

import json
import os

import numpy as np


def summarize(returns, trial_returns=None) -> dict:
  """Mean +- standard error (ddof=1) of episode returns, and per-trial means.

  Args:
    returns: float[N] episode returns.
    trial_returns: optional float[N, 10].

  Returns:
    {"n", "mean", "se", "std"} and, with trial_returns, "per_trial" (10 means).
  """
  returns = np.asarray(returns, np.float64)
  n = int(returns.size)
  std = float(returns.std(ddof=1)) if n > 1 else float("nan")
  out = {"n": n, "mean": float(returns.mean()), "se": std / np.sqrt(n) if n > 1 else float("nan"),
         "std": std}
  if trial_returns is not None:
    out["per_trial"] = [float(x) for x in np.asarray(trial_returns, np.float64).mean(0)]
  return out


# Published figures (quoted, never computed): Pinon et al. 2022 Table 1 and Wang et al. 2021.
PAPER_PLANNER = {100: (79.3, 1.6), 500: (161.8, 3.9), 1250: (207.1, 3.5), 2500: (220.5, 3.2),
                 5000: (229.5, 3.9), 10000: (251.5, 4.5)}
QUOTED_BASELINES = {"random heuristic": (145.7, 1.5), "V-MPO": (155.4, 1.6),
                    "ideal observer": (284.4, 1.6)}


def _fmt(mean_se):
  return "–" if mean_se is None else f"{mean_se[0]:.1f} ± {mean_se[1]:.1f}"


def table1_markdown(rows: list[dict], caption: str = "") -> str:
  """A Markdown table in the layout of the paper's Table 1, our rows beside the quoted ones.

  Args:
    rows: result dicts with "label", "mean", "se", "n", "wall_s" and optionally "expansions"
      (planner rows) and "quoted_key" (a QUOTED_BASELINES key).
  """
  lines = [caption, "", "| method | paper / quoted | ours | n | wall (s) |", "|---|---:|---:|---:|---:|"]
  for r in rows:
    quoted = (PAPER_PLANNER.get(r["expansions"]) if r.get("expansions") and r.get("paper_row")
              else QUOTED_BASELINES.get(r.get("quoted_key", "")))
    lines.append(f"| {r['label']} | {_fmt(quoted)} | {r['mean']:.1f} ± {r['se']:.1f} | {r['n']} "
                 f"| {r['wall_s']:.0f} |")
  for name, q in QUOTED_BASELINES.items():
    if not any(r.get("quoted_key") == name for r in rows):
      lines.append(f"| {name} (quoted only) | {_fmt(q)} | – | – | – |")
  lines.append("")
  lines.append("Paper / quoted column: Pinon et al. 2022 Table 1 and Wang et al. 2021, quoted "
               "as published (their episode counts are not stated). Ours: measured by this run.")
  return "\n".join(lines)


def plot_sweep(path: str, series: dict[str, list[dict]], baselines: list[dict], title: str) -> None:
  """PNG: score ± s.e. against expansions (log x), baselines and the ideal observer as lines,
  the paper's points overlaid and labelled.

  Args:
    series: {label: [{"expansions", "mean", "se"}, ...]} (our planner curves).
    baselines: [{"label", "mean", "se"}] drawn as horizontal lines (ours).
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  outside = len(series) > 3  # Many curves: the legend beside the axes, not over them.
  fig, ax = plt.subplots(figsize=(10, 4.5) if outside else (7, 4.5))
  for label, points in series.items():
    points = sorted(points, key=lambda p: p["expansions"])
    ax.errorbar([p["expansions"] for p in points], [p["mean"] for p in points],
                yerr=[p["se"] for p in points], marker="o", capsize=3, label=label)
  xs = sorted(PAPER_PLANNER)
  ax.errorbar(xs, [PAPER_PLANNER[x][0] for x in xs], yerr=[PAPER_PLANNER[x][1] for x in xs],
              marker="s", ls="--", color="gray", capsize=3, label="paper (quoted)")
  for x in xs:
    ax.annotate(f"{PAPER_PLANNER[x][0]:.0f}", (x, PAPER_PLANNER[x][0]), textcoords="offset points",
                xytext=(4, -12), fontsize=7, color="gray")
  colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  for i, b in enumerate(baselines):
    c = colours[(i + 3) % len(colours)]
    ax.axhline(b["mean"], color=c, lw=1, label=f"{b['label']} {b['mean']:.1f}")
    ax.axhspan(b["mean"] - b["se"], b["mean"] + b["se"], color=c, alpha=0.15)
  io = QUOTED_BASELINES["ideal observer"][0]
  ax.axhline(io, color="k", ls=":", lw=1, label=f"ideal observer {io} (quoted)")
  ax.set_xscale("log")
  ax.set_xlabel("expansions per step")
  ax.set_ylabel("mean episode return")
  ax.set_title(title, fontsize=9)
  if outside:
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
  else:
    ax.legend(fontsize=7, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


# A planner row's plot curve when it names none (results saved before rows named their series).
CURVES = {"planner": "ours, learned model", "bayes_planner": "Bayes-model planner",
          "oracle_planner": "oracle-model planner"}


def curve_of(row: dict) -> str:
  """The plot curve of a result row: its `series`, else its kind's."""
  return row.get("series") or CURVES.get(row.get("kind"), row.get("kind", ""))


def write_results(output_dir: str, settings: dict, rows: dict[str, dict], caption: str,
                  title: str) -> None:
  """results.json ({"settings", "rows"}), results.md and results.png in output_dir.

  Args:
    rows: {row key: result row} (`sweep.run_rows`' rows: RowInfo fields, summary, returns).
    caption: the table's caption; title: the plot's.
  """
  os.makedirs(output_dir, exist_ok=True)
  serialisable = {name: {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                         for k, v in r.items()} for name, r in rows.items()}
  with open(os.path.join(output_dir, "results.json"), "w") as f:
    json.dump({"settings": settings, "rows": serialisable}, f, indent=1)
  with open(os.path.join(output_dir, "results.md"), "w") as f:
    f.write(table1_markdown(list(rows.values()), caption) + "\n")
  series = {}
  for r in rows.values():
    if r.get("expansions"):
      series.setdefault(curve_of(r), []).append(r)
  baselines = [{"label": r["label"], "mean": r["mean"], "se": r["se"]} for r in rows.values()
               if r["kind"] == "baseline"]
  plot_sweep(os.path.join(output_dir, "results.png"), series, baselines, title)


def chunk_trial_returns(sweep_dir: str, row: str) -> np.ndarray:
  """float64[n, 10]: a sweep row's trial returns from its chunk files, episodes 0..n-1 in order
  (a sweep still running gives the episodes finished so far; a gap is an error)."""
  directory = os.path.join(sweep_dir, "chunks", row)
  if not os.path.isdir(directory):
    raise ValueError(f"{directory}: no such sweep row (expected <sweep>/chunks/<row>/)")
  chunks = []
  for name in sorted(os.listdir(directory)):
    if name.endswith(".json"):
      with open(os.path.join(directory, name)) as f:
        chunks.append(json.load(f))
  returns, expected = [], 0
  for chunk in sorted(chunks, key=lambda c: c["start"]):
    if chunk["start"] != expected:
      break  # The episodes after a missing chunk do not pair with the first n.
    returns.extend(chunk["trial_returns"])
    expected += len(chunk["trial_returns"])
  if not returns:
    raise ValueError(f"{directory}: no chunk starting at episode 0")
  return np.asarray(returns, np.float64)


def per_trial_rows(planners: dict[str, np.ndarray], ideal_observer: np.ndarray,
                   oracle: np.ndarray) -> list[dict]:
  """Per-trial means of each planner beside the references on the same episodes.

  Args:
    planners: {label: float[n, 10] trial returns of episodes 0..n-1}.
    ideal_observer, oracle: float[N, 10] the references' trial returns on episodes 0..N-1,
      N >= every n.

  Returns:
    One dict per planner and per reference (on all N): "label", "n", "per_trial" (10 means),
    "total" and, for the planners, "gap" (10 paired means planner - ideal observer on its n
    episodes), "gap_se" (their standard errors), "gap_total" and "gap_total_se".
  """
  def se(x):
    return float(x.std(ddof=1) / np.sqrt(x.shape[0])) if x.shape[0] > 1 else float("nan")

  rows = []
  for label, returns in planners.items():
    n = returns.shape[0]
    gap = returns - ideal_observer[:n]
    rows.append({"label": label, "n": n, "per_trial": returns.mean(0).tolist(),
                 "total": float(returns.sum(1).mean()), "gap": gap.mean(0).tolist(),
                 "gap_se": [se(gap[:, i]) for i in range(gap.shape[1])],
                 "gap_total": float(gap.sum(1).mean()), "gap_total_se": se(gap.sum(1))})
  for label, returns in (("ideal observer (released)", ideal_observer),
                         ("exact oracle (released search oracle)", oracle)):
    rows.append({"label": label, "n": returns.shape[0], "per_trial": returns.mean(0).tolist(),
                 "total": float(returns.sum(1).mean())})
  return rows


def paired_to(planners: dict[str, np.ndarray], reference: str) -> list[dict]:
  """Each planner's paired difference to planner `reference`, by trial and per episode, on the
  episodes both hold (0..n-1, n the smaller count): "label", "n", "diff" (10 means), "diff_se",
  "total" and "total_se"."""
  if reference not in planners:
    raise ValueError(f"paired_to: {reference!r} is not one of the rows {sorted(planners)}")
  ref = planners[reference]
  rows = []
  for label, returns in planners.items():
    if label == reference:
      continue
    n = min(returns.shape[0], ref.shape[0])
    d = returns[:n] - ref[:n]
    se = lambda x: float(x.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    rows.append({"label": label, "n": n, "diff": d.mean(0).tolist(),
                 "diff_se": [se(d[:, i]) for i in range(d.shape[1])],
                 "total": float(d.sum(1).mean()), "total_se": se(d.sum(1))})
  return rows


def paired_markdown(rows: list[dict], reference: str) -> str:
  """The `paired_to` rows as a Markdown table."""
  trials = len(rows[0]["diff"]) if rows else 10
  head = "| " + " | ".join(str(i + 1) for i in range(trials)) + " |"
  lines = [f"Paired difference to {reference} on the episodes both hold (mean ± s.e.):", "",
           "| row | n " + head + " episode |", "|---|---:|" + "---:|" * trials + "---:|"]
  for r in rows:
    lines.append(f"| {r['label']} | {r['n']} | "
                 + " | ".join(f"{g:+.2f} ± {s:.2f}" for g, s in zip(r["diff"], r["diff_se"]))
                 + f" | {r['total']:+.2f} ± {r['total_se']:.2f} |")
  return "\n".join(lines)


def per_trial_markdown(rows: list[dict]) -> str:
  """The per-trial means, then each planner's paired gap to the ideal observer, by trial."""
  trials = len(rows[0]["per_trial"])
  head = "| " + " | ".join(str(i + 1) for i in range(trials)) + " |"
  rule = "|---|---:|" + "---:|" * trials + "---:|"
  lines = ["Mean return per trial (trials 1 → 10) and per episode:", "",
           "| row | n " + head + " episode |", rule]
  for r in rows:
    lines.append(f"| {r['label']} | {r['n']} | " + " | ".join(f"{x:.2f}" for x in r["per_trial"])
                 + f" | {r['total']:.1f} |")
  lines += ["", "Paired gap to the ideal observer on each planner's episodes (mean ± s.e.):", "",
            "| row | n " + head + " episode |", rule]
  for r in rows:
    if "gap" in r:
      lines.append(f"| {r['label']} | {r['n']} | "
                   + " | ".join(f"{g:+.2f} ± {s:.2f}" for g, s in zip(r["gap"], r["gap_se"]))
                   + f" | {r['gap_total']:+.1f} ± {r['gap_total_se']:.1f} |")
  return "\n".join(lines)


def plot_per_trial(path: str, rows: list[dict], title: str) -> None:
  """PNG: mean return per trial of every row (left) and each planner's paired gap to the ideal
  observer (right, ± s.e.)."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
  trials = np.arange(1, len(rows[0]["per_trial"]) + 1)
  for r in rows:
    style = {"ls": ":", "color": "k"} if "gap" not in r else {"marker": "o"}
    if "oracle" in r["label"] and "gap" not in r:
      style = {"ls": "--", "color": "gray"}
    left.plot(trials, r["per_trial"], label=f"{r['label']} (n {r['n']})", **style)
    if "gap" in r:
      right.errorbar(trials, r["gap"], yerr=r["gap_se"], marker="o", capsize=3,
                     label=f"{r['label']} (n {r['n']})")
  right.axhline(0.0, color="k", ls=":", lw=1)
  left.set(xlabel="trial", ylabel="mean trial return", title="return per trial")
  right.set(xlabel="trial", ylabel="planner − ideal observer (paired)",
            title="gap to the ideal observer")
  for ax in (left, right):
    ax.set_xticks(trials)
    ax.legend(fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)
