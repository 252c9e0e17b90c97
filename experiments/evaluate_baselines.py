"""Evaluates a baseline agent on symbolic Alchemy.

  python experiments/evaluate_baselines.py --agent=oracle --evaluation_set
  python experiments/evaluate_baselines.py --agent=uniform_random --episodes=1000 \
      --level=perceptual_mapping_randomized_with_rotation_and_random_bottleneck

Prints mean +- s.e. (ddof=1), per-trial means and wall time; --output writes JSON
{"agent", "level", "n", "mean", "se", "std", "per_trial", "wall_s", "seed", "episodes"}.
"""

from __future__ import annotations

import json
import os
import time

import jax
from absl import app, flags, logging

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import agents
from mbalchemy import env as aenv
from mbalchemy.env import evaluation_set

_AGENT = flags.DEFINE_enum("agent", "random_heuristic", sorted(agents.BASELINES) + ["all"],
                           "Baseline agent, or 'all' for a Markdown table of every baseline.")
_LEVEL = flags.DEFINE_enum("level", aenv.DEFAULT_LEVEL, sorted(aenv.LEVELS), "Level (random episodes).")
_EPISODES = flags.DEFINE_integer("episodes", 1000, "Random episodes (ignored with --evaluation_set).",
                                 lower_bound=1)
_EVAL_SET = flags.DEFINE_bool("evaluation_set", False, "Use DeepMind's 1000 evaluation episodes.")
_FIRST = flags.DEFINE_integer("first", None, "With --evaluation_set: only the first N episodes.",
                              lower_bound=1, upper_bound=1000)
_SEED = flags.DEFINE_integer("seed", 0, "PRNG seed (policy randomness; episodes when random).")
_BATCH = flags.DEFINE_integer("batch", 1000, "Episodes per jitted rollout.", lower_bound=1)
_OUTPUT = flags.DEFINE_string("output", None, "Optional JSON output path (refuses to overwrite "
                              "unless --overwrite).")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Allow replacing an existing --output file.")


def run(agent_name: str, level: str, seed: int, episodes: int, use_eval_set: bool,
        first: int | None, batch: int) -> dict:
  """Runs one evaluation and returns the result dictionary (no printing)."""
  policy = agents.BASELINES[agent_name]
  key = jax.random.key(seed)
  start = time.perf_counter()
  if use_eval_set:
    if level != evaluation_set.LEVEL:
      raise ValueError(f"--evaluation_set episodes are of level {evaluation_set.LEVEL!r}, "
                       f"got --level={level!r}")
    es = evaluation_set.load(first)
    results = agents.evaluate_fixed(policy, key, aenv.make_params(level), es.chemistry, es.items,
                                    batch_size=batch, progress=True)
    source = f"evaluation_set[:{es.size}]"
  else:
    results = agents.evaluate_random(policy, key, aenv.make_params(level), episodes,
                                     batch_size=batch, progress=True)
    source = f"random[{episodes}]"
  wall = time.perf_counter() - start
  out = {"agent": agent_name, "level": level, "episodes": source, "seed": seed}
  out.update(agents.summarize(results.returns, results.trial_returns))
  out["wall_s"] = wall
  return out


def markdown_table(rows) -> str:
  lines = ["| agent | episodes | seed | mean ± s.e. | wall (s) |", "|---|---|---:|---:|---:|"]
  for r in rows:
    lines.append(f"| {r['agent']} | {r['episodes']} | {r['seed']} | {r['mean']:.2f} ± {r['se']:.2f} "
                 f"| {r['wall_s']:.1f} |")
  return "\n".join(lines)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _FIRST.value is not None and not _EVAL_SET.value:
    raise app.UsageError("--first requires --evaluation_set")
  if _OUTPUT.value and os.path.exists(_OUTPUT.value) and not _OVERWRITE.value:
    raise app.UsageError(f"--output {_OUTPUT.value} exists; pass --overwrite to replace it")
  names = sorted(agents.BASELINES) if _AGENT.value == "all" else [_AGENT.value]
  rows = []
  for name in names:
    out = run(name, _LEVEL.value, _SEED.value, _EPISODES.value, _EVAL_SET.value, _FIRST.value,
              _BATCH.value)
    print(f"{out['agent']} on {out['level']} {out['episodes']} (seed {out['seed']}): "
          f"{out['mean']:.2f} ± {out['se']:.2f} (n={out['n']}), wall {out['wall_s']:.1f} s")
    print("per-trial means: " + ", ".join(f"{x:.1f}" for x in out["per_trial"]), flush=True)
    rows.append(out)
  if len(rows) > 1:
    print("\n" + markdown_table(rows))
    out = {"results": rows}
  if _OUTPUT.value:
    os.makedirs(os.path.dirname(os.path.abspath(_OUTPUT.value)), exist_ok=True)
    with open(_OUTPUT.value, "w") as f:
      json.dump(out, f, indent=1)
    logging.info("wrote %s", _OUTPUT.value)


if __name__ == "__main__":
  cli.run(main)
