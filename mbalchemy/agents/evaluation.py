"""Planner evaluation sweeps: rows, results.json, the Table 1 Markdown and the plot."""

from __future__ import annotations

import dataclasses
import json
import os

from mbalchemy import env as aenv
from mbalchemy import prng
from mbalchemy.agents.baselines import random_heuristic
from mbalchemy.agents.exact_oracle import exact_oracle
from mbalchemy.agents import report
from mbalchemy.agents import sweep


_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def portable_path(path: str) -> str:
  """`path` relative to the repository root when it lies inside it (so a committed sweep
  resumes from any clone), else absolute."""
  full = os.path.abspath(path)
  rel = os.path.relpath(full, _REPO)
  return full if rel.startswith("..") else rel


def planner_rows(expansions, search_config, *, checkpoint: str | None, checkpoint_step=None,
                 oracle_planner: bool = True, env_params=None, distinct_only: bool = True,
                 model_name: str = "Ours, learned model", bayes_planner: bool = False,
                 bayes_capacity: int | None = None, reuse_subtree: bool = False,
                 belief_particles: int = 0, learned_planner: bool = True,
                 belief_planner: bool = False):
  """Rows of the learned-model planner (if a checkpoint is given), the Bayes-model planner and
  the oracle-model planner.

  `distinct_only`: the planners search only `mbalchemy.env.actions.distinct_actions`.
  `model_name`: how the learned-model rows are labelled (e.g. which model it is).
  `bayes_capacity`: particles per search of the Bayes model (None: its default).
  `reuse_subtree`: the Bayes- and oracle-model planners reuse the last search's subtree.
  `belief_particles`: the learned model's revealed leaf values draw from N particles of its
  belief head per search (`mbalchemy.search.models.particles`; 0: the head at every child).
  `learned_planner`: with a checkpoint, the learned-model planner's rows; `belief_planner`: the
  rows of the planner with that model's root belief and the exact model's tree
  (`mbalchemy.agents.belief_planning`; it needs `belief_particles` and `history_cut`).
  With `leaf_value="learned"` (the learned model's value head) the Bayes- and oracle-model
  rows use "revealed", the value that head estimates the posterior mean of; and with
  `history_cut` (the learned root's particles cut by the real history) they search without it:
  their root beliefs are the exact posterior after that history already.
  """
  reference_config = dataclasses.replace(
      search_config, history_cut=False,
      leaf_value="revealed" if search_config.leaf_value == "learned" else search_config.leaf_value)
  from mbalchemy.agents import adapters  # Imported lazily: pulls in the model and the search.
  rows = []
  if checkpoint:
    from mbalchemy import train
    from mbalchemy.search.models import learned
    net, params, step = train.restore_params(checkpoint, step=checkpoint_step)
    learned_config = (search_config if search_config.max_depth is not None
                      else dataclasses.replace(search_config, max_depth=learned.DEFAULT_MAX_DEPTH))
    if belief_planner:
      from mbalchemy.agents import belief_planning as belief_lib
      hybrid = f"Learned belief, exact model's tree ({portable_path(checkpoint)}@{step})"
      for e in expansions:
        rows.append(sweep.Row(
            f"belief_planner_{e}",
            belief_lib.belief_planner(net, env_params, search_config, e, distinct_only,
                                      belief_particles),
            belief_lib.planner_params(params, env_params),
            sweep.RowInfo(label=f"{hybrid} (# expansions {e:,})", kind="belief_planner",
                          expansions=e, series="learned belief, exact model's tree",
                          checkpoint=f"{portable_path(checkpoint)}@{step}")))
    for e in expansions if learned_planner else ():
      rows.append(sweep.Row(f"planner_{e}", adapters.learned_planner(net, learned_config, e, distinct_only,
                                                                    belief_particles=belief_particles),
                            params,
                            sweep.RowInfo(label=f"{model_name} (# expansions {e:,})",
                                          kind="planner", expansions=e, series=model_name,
                                          paper_row=True,
                                          checkpoint=f"{portable_path(checkpoint)}@{step}",
                                          max_depth=learned_config.max_depth)))
  if bayes_planner:
    from mbalchemy.search.models import posterior as bayes_lib
    capacity = bayes_capacity or bayes_lib.DEFAULT_CAPACITY
    tables = bayes_lib.bayes_params(env_params)
    for e in expansions:
      rows.append(sweep.Row(f"bayes_planner_{e}",
                            adapters.bayes_planner(env_params, reference_config, e, distinct_only,
                                                  capacity, reuse_subtree),
                            tables,
                            sweep.RowInfo(label=f"Bayes-model planner (# expansions {e:,})",
                                          kind="bayes_planner", expansions=e,
                                          series="Bayes-model planner", paper_row=True,
                                          capacity=capacity)))
  if oracle_planner:
    for e in expansions:
      rows.append(sweep.Row(f"oracle_planner_{e}", adapters.oracle_planner(env_params, reference_config, e,
                                                                      distinct_only, reuse_subtree),
                            None,
                            sweep.RowInfo(label=f"Oracle-model planner (# expansions {e:,})",
                                          kind="oracle_planner", expansions=e,
                                          series="oracle-model planner")))
  return rows


def baseline_rows():
  return [
      sweep.Row("random_heuristic", random_heuristic, None,
                sweep.RowInfo(label="Random heuristic", kind="baseline",
                              quoted_key="random heuristic")),
      sweep.Row("oracle", exact_oracle, None,
                sweep.RowInfo(label="Exact oracle (knows the chemistry)", kind="baseline")),
  ]


def run(output_dir: str, settings: dict, rows, *, progress=True, stop_after_chunks=None,
        task_index: int = 0, num_tasks: int = 1, queue: bool = False) -> dict:
  """Runs the sweep (this task's share of it, `sweep.run_rows`) and, once every chunk is
  present, writes results.json, results.md and results.png in output_dir."""
  results = sweep.run_rows(output_dir, settings, rows, progress=progress,
                           stop_after_chunks=stop_after_chunks, task_index=task_index,
                           num_tasks=num_tasks, queue=queue)
  if len(results) < len(rows):
    return results  # Stopped early, or other tasks' chunks are missing: no table yet.
  episodes = (f"evaluation set, first {settings.get('first') or 1000}" if settings["evaluation_set"]
              else f"{settings['episodes']} random episodes of {settings['level']}")
  # The restored "path@step" of the learned rows (settings may say "latest": None).
  learned = [r for r in results.values() if r.get("checkpoint")]
  ckpts = sorted({r["checkpoint"] for r in learned})
  # The learned-model rows' path length (the belief planner's tree is the exact model's).
  depths = sorted({r["max_depth"] for r in learned if r.get("max_depth") is not None})
  learned_note = ""
  if learned:
    notes = [f"max_depth {', '.join(map(str, depths))}"] if depths else []
    if settings.get("belief_particles"):
      notes.append(f"{settings['belief_particles']:,} belief particles per search")
    learned_note = f" (learned model: {', '.join(notes)})"
  caption = (f"Mean episode return ± s.e. on {episodes}; seed {settings['seed']}; "
             f"checkpoint {', '.join(ckpts) or '–'}; search {settings.get('search')}{learned_note}; "
             f"distinct actions only: {settings.get('distinct_actions', False)}.")
  title = (f"{episodes}, seed {settings['seed']}"
           + "".join(f", model {os.path.basename(c)}" for c in ckpts))
  report.write_results(output_dir, settings, results, caption, title)
  return results


def write_combined(output_dir: str, parts: dict[str, str], caption: str,
                   series_names: dict[str, str] | None = None) -> dict:
  """One results.{json,md,png} in output_dir from several finished sweeps.

  Args:
    parts: {key prefix: sweep directory}; each sweep's row `name` becomes `prefix + name`
      (rows of several models side by side, each labelled by its sweep).
    caption: the table's caption (episodes, seed, which model is which).
    series_names: optional {key prefix: name}: that sweep's planner rows' labels and plot
      curves start with `name` (several sweeps of one planner, e.g. the algorithm as
      printed and with other search settings). Planner rows come first, by curve and then
      by budget, then one copy of each baseline (the first sweep's).

  Returns:
    {row key: row} as written to results.json.
  """
  rows, settings, baselines_seen = {}, {}, set()
  for prefix, path in parts.items():
    with open(os.path.join(path, "results.json")) as f:
      part = json.load(f)
    settings[prefix or "main"] = part["settings"]
    for name, row in part["rows"].items():
      if row.get("kind") == "baseline":
        if name in baselines_seen:
          continue  # One copy of each baseline: the first sweep's.
        baselines_seen.add(name)
      if series_names and prefix in series_names and row.get("expansions"):
        row = dict(row, series=f"{series_names[prefix]}: {row.get('series') or row['kind']}",
                   label=f"{series_names[prefix]}: {row['label']}")
      rows[prefix + name] = row
  # Planner rows by curve (in the order the curves first appear), then by budget; baselines last.
  curves = list(dict.fromkeys(report.curve_of(r) for r in rows.values()))
  rows = dict(sorted(rows.items(), key=lambda kv: (
      kv[1].get("kind") == "baseline", curves.index(report.curve_of(kv[1])),
      kv[1].get("expansions") or 0)))
  report.write_results(output_dir, settings, rows, caption, caption[:110])
  return rows


def settings_for(*, evaluation_set: bool, first, episodes, level, seed, batch, expansions, checkpoint,
                 checkpoint_step, search_config, distinct_only: bool = True,
                 bayes_capacity: int | None = None, reuse_subtree: bool = False,
                 search_preset: str | None = None, belief_particles: int = 0) -> dict:
  """The settings that define a sweep's results (pinned in settings.json).

  `bayes_capacity`: the Bayes model's particles, pinned when its rows are part of the sweep.
  `search_preset`: a label saved beside them (the preset of configs/search.py and what was
  overridden; `sweep.LABELS`: not compared when a sweep resumes, its values are).
  """
  if evaluation_set and level != aenv.DEFAULT_LEVEL:
    raise ValueError(f"the evaluation set is of level {aenv.DEFAULT_LEVEL!r}, got --level={level!r}")
  return {"evaluation_set": bool(evaluation_set), "first": first if evaluation_set else None,
          "episodes": None if evaluation_set else episodes, "level": level,
          "episode_seed": seed, "seed": seed, "batch": batch, "expansions": list(expansions),
          "checkpoint": portable_path(checkpoint) if checkpoint else None,
          "checkpoint_step": checkpoint_step, "search": dataclasses.asdict(search_config),
          "distinct_actions": bool(distinct_only),
          # How the learned model draws its samples: results of another sampler differ.
          "model_sampler": prng.SAMPLER if checkpoint else None,
          **({"bayes_capacity": bayes_capacity} if bayes_capacity else {}),
          **({"reuse_subtree": True} if reuse_subtree else {}),
          **({"belief_particles": belief_particles} if belief_particles else {}),
          **({"search_preset": search_preset} if search_preset else {})}
