"""Oracle-model planner on the evaluation set: score vs number of expansions.

  python experiments/sweep_oracle_planner.py --expansions=100,500,1250 --first=100 \
      --output=/work/notes/oracle_sweep.json

The tree search (paper Algorithm 1, paper hyperparameters unless overridden)
plans with the true chemistry (`mbalchemy.search.oracle_model`: the simulator,
with the items of later trials redrawn at every sample). Prints mean +- s.e.
(ddof=1) and wall time per row as a Markdown table, next to the random
heuristic and the exact oracle on the same episodes; --output writes JSON
(rewritten after every row, so a long sweep keeps its finished rows).
`sweep` is importable (e.g. by an evaluation driver).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy.agents import planner
from mbalchemy.env import evaluation_set
from mbalchemy.search import SearchConfig

_EXPANSIONS = flags.DEFINE_list("expansions", ["100", "500", "1250"], "Expansions per step.")
_FIRST = flags.DEFINE_integer("first", 100, "First N evaluation-set episodes.", lower_bound=1,
                              upper_bound=1000)
_SEED = flags.DEFINE_integer("seed", 0, "PRNG seed of the planner.")
_BATCH = flags.DEFINE_integer("batch", 50, "Episodes per jitted rollout.", lower_bound=1)
_TEMPERATURE = flags.DEFINE_float("temperature", None, "Override T (default: paper's 0.55).")
_Q_TRANSFORM = flags.DEFINE_enum("q_transform", "minmax", list(SearchConfig.Q_TRANSFORMS),
                                 "Q in the selection score: minmax (MuZero) or none (raw).")
_DISTINCT = flags.DEFINE_bool("distinct_actions", True, "Search only distinct actions; "
                              "--nodistinct_actions searches all 40 (Algorithm 1 as printed).")
_OUTPUT = flags.DEFINE_string("output", None, "JSON output path (refuses to overwrite unless "
                              "--overwrite).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Allow replacing an existing --output file.")


def sweep(expansions, first: int = 100, seed: int = 0, batch: int = 50,
          config: SearchConfig = SearchConfig(), progress: bool = False, on_row=None,
          distinct_only: bool = True) -> list[dict]:
  """Runs the oracle planner at each budget on the first `first` evaluation episodes.

  Args:
    expansions: iterable of ints, expansions per real step.
    first: number of evaluation-set episodes (from the start).
    seed: PRNG seed of the planner (the same for every row).
    batch: episodes per jitted rollout.
    config: `SearchConfig` (paper hyperparameters by default).
    progress: show a progress bar per batch.
    on_row: optional callback(row) after each row (e.g. to save partial results).
    distinct_only: search only `mbalchemy.env.actions.distinct_actions`.

  Returns:
    One dict per budget: {"agent", "expansions", "episodes", "seed", "n", "mean", "se",
    "std", "per_trial", "returns", "wall_s"} ("returns": per-episode returns).
  """
  es = evaluation_set.load(first)
  env_params = aenv.make_params(evaluation_set.LEVEL)
  rows = []
  for num in expansions:
    policy = planner.oracle_planner(env_params, config, int(num), distinct_only)
    start = time.perf_counter()
    res = agents.evaluate_fixed(policy, jax.random.key(seed), env_params, es.chemistry, es.items,
                                batch_size=batch, progress=progress)
    row = {"agent": policy.name, "expansions": int(num), "episodes": f"evaluation_set[:{es.size}]",
           "seed": seed, "search_config": vars(config).copy(),
           "distinct_actions": bool(distinct_only)}
    row.update(agents.summarize(res.returns, res.trial_returns))
    row["returns"] = [float(x) for x in res.returns]
    row["wall_s"] = time.perf_counter() - start
    rows.append(row)
    if on_row is not None:
      on_row(row)
  return rows


def references(first: int, seed: int = 0) -> dict:
  """Random heuristic (run) and exact oracle (released returns) on the same episodes."""
  es = evaluation_set.load(first)
  env_params = aenv.make_params(evaluation_set.LEVEL)
  heur = agents.evaluate_fixed(agents.random_heuristic, jax.random.key(seed), env_params,
                               es.chemistry, es.items)
  return {"random_heuristic": agents.summarize(heur.returns),
          "exact_oracle": agents.summarize(es.search_oracle.sum(-1))}


def markdown_table(rows, refs) -> str:
  lines = ["| agent | expansions | episodes | mean ± s.e. | wall (s) |",
           "|---|---:|---|---:|---:|"]
  for r in rows:
    lines.append(f"| oracle-model planner | {r['expansions']} | {r['episodes']} | "
                 f"{r['mean']:.2f} ± {r['se']:.2f} | {r['wall_s']:.0f} |")
  for name, s in refs.items():
    lines.append(f"| {name} | – | same | {s['mean']:.2f} ± {s['se']:.2f} | – |")
  return "\n".join(lines)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _OUTPUT.value and os.path.exists(_OUTPUT.value) and not _OVERWRITE.value:
    raise app.UsageError(f"--output {_OUTPUT.value} exists; pass --overwrite to replace it")
  config = SearchConfig(q_transform=_Q_TRANSFORM.value)
  if _TEMPERATURE.value is not None:
    config = dataclasses.replace(config, temperature=_TEMPERATURE.value)
  refs = references(_FIRST.value, _SEED.value)
  out = {"references": refs, "rows": []}

  def save(row):
    out["rows"].append(row)
    print(f"expansions={row['expansions']}: {row['mean']:.2f} ± {row['se']:.2f} "
          f"({row['wall_s']:.0f} s)", flush=True)
    if _OUTPUT.value:
      with open(_OUTPUT.value, "w") as f:
        json.dump(out, f, indent=1)

  rows = sweep([int(x) for x in _EXPANSIONS.value], _FIRST.value, _SEED.value, _BATCH.value,
               config, progress=True, on_row=save, distinct_only=_DISTINCT.value)
  print(markdown_table(rows, refs))


if __name__ == "__main__":
  cli.run(main)
