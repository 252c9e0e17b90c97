"""Evaluation sweeps that survive interruption.

A sweep evaluates several *rows* (an agent at a budget: a planner at E
expansions, a baseline) on the same episodes. Episodes are processed in
chunks of `batch` (split over all local devices); each finished chunk is
written atomically to `<output_dir>/chunks/<row>/<start>.json`, so a killed
sweep loses no finished chunk and a rerun with the same output directory
resumes. The settings are pinned in `<output_dir>/settings.json`: a rerun
with other settings is an error, never a silent mix.

Every chunk's randomness is `fold_in(seed, row, chunk start)`: results do not
depend on where a sweep was interrupted, nor on which process computed a chunk.

Across processes or machines, two ways. A job array (e.g. SLURM's `--array=0-7`): task i
of n computes the chunks whose index in the (row, chunk) enumeration is i mod n, into the same
directory on a shared file system, and reads the chunks others finished. A work queue
(`queue=True`): each process claims the next missing chunk nobody holds
(`mbalchemy.agents.sweep_chunks`), so the processes stay balanced however the finished chunks
fall. Either way the task that finds every chunk present (or a final run) returns all rows.
The settings and their format versions: `mbalchemy.agents.sweep_settings`.
"""

from __future__ import annotations

import dataclasses
import os
import time
import zlib

import jax
import numpy as np
import tqdm
from absl import logging
from jax.sharding import Mesh

from mbalchemy import env as aenv
from mbalchemy import sharding
from mbalchemy.agents.rollout import reset_batch, reset_fixed_batch, rollout_on_mesh
from mbalchemy.agents.base import Policy
from mbalchemy.agents.report import summarize
from mbalchemy.agents import sweep_chunks
from mbalchemy.agents.sweep_settings import (
    FORMAT_KEY, FORMAT_VERSION, LABELS, SETTINGS_FILE, check_settings, saved_expansions,
    upgrade_settings)
from mbalchemy.env import evaluation_set

__all__ = ["FORMAT_KEY", "FORMAT_VERSION", "LABELS", "SETTINGS_FILE", "Row", "RowInfo",
           "check_settings", "episodes_from_settings", "run_rows", "saved_expansions",
           "upgrade_settings"]


@dataclasses.dataclass(frozen=True)
class RowInfo:
  """What a row's results say about it, saved beside its returns in results.json.

  Attributes:
    label: the row's label in tables and plots.
    kind: one of `KINDS`: a planner with the learned, Bayes or true-chemistry model (or the
      learned belief in the Bayes model's tree), or a baseline.
    expansions: a planner's budget per step.
    series: a planner's curve in the plot (its model, and the search when several are compared).
    paper_row: the table shows the paper's quoted figure at this budget beside it.
    quoted_key: a baseline's key in `report.QUOTED_BASELINES`.
    checkpoint: a learned planner's world model, "path@step".
    max_depth: a learned planner's path length D.
    capacity: a Bayes planner's particles N.
  """
  label: str = ""
  kind: str = "baseline"
  expansions: int | None = None
  series: str | None = None
  paper_row: bool = False
  quoted_key: str | None = None
  checkpoint: str | None = None
  max_depth: int | None = None
  capacity: int | None = None

  KINDS = ("planner", "belief_planner", "bayes_planner", "oracle_planner", "baseline")

  def __post_init__(self):
    if self.kind not in self.KINDS:
      raise ValueError(f"RowInfo.kind={self.kind!r}: expected one of {self.KINDS}.")

  def as_dict(self) -> dict:
    """The fields that say something (results.json's keys for the row)."""
    return {k: v for k, v in dataclasses.asdict(self).items()
            if v is not None and not (k == "paper_row" and not v)}


class Row:
  """One line of a sweep: a policy (with its params) under a stable name, and its `RowInfo`."""

  def __init__(self, name: str, policy: Policy, policy_params=None,
               info: RowInfo | None = None):
    self.name, self.policy, self.policy_params = name, policy, policy_params
    self.info = info or RowInfo(label=name)


def episodes_from_settings(settings: dict):
  """(env_params, batched Chemistry, batched Items) of the sweep's episodes."""
  if settings["evaluation_set"]:
    es = evaluation_set.load(settings.get("first"))
    return aenv.make_params(evaluation_set.LEVEL), es.chemistry, es.items
  params = aenv.make_params(settings["level"])
  keys = jax.random.split(jax.random.key(settings["episode_seed"]), settings["episodes"])
  _, states = reset_batch(keys, params)
  return params, jax.device_get(states.chemistry), jax.device_get(states.items)


def _compute_chunk(row, policy_params, settings, start, stop, chemistry, items, env_params,
                   mesh) -> dict:
  """One chunk of a row: its episodes [start, stop) played under the chunk's own key."""
  take = lambda tree: jax.tree.map(lambda x: np.asarray(x)[start:stop], tree)
  states = reset_fixed_batch(take(chemistry), take(items), env_params)[1]
  key = jax.random.fold_in(jax.random.fold_in(jax.random.key(settings["seed"]),
                                              zlib.crc32(row.name.encode())), start)
  t0 = time.perf_counter()
  # Padded to a multiple of the device count and unpadded (`rollout_on_mesh`).
  res = rollout_on_mesh(row.policy, key, states, env_params, policy_params, mesh)
  return {"start": start, "trial_returns": res.trial_returns.tolist(),
          "wall_s": time.perf_counter() - t0}


def run_rows(output_dir: str, settings: dict, rows: list[Row], *, progress: bool = True,
             mesh: Mesh | None = None, stop_after_chunks: int | None = None,
             task_index: int = 0, num_tasks: int = 1, queue: bool = False,
             stale_after_s: float | None = None) -> dict[str, dict]:
  """Runs (or resumes) every row on the sweep's episodes.

  Args:
    output_dir: the sweep directory.
    settings: everything that defines the results (episodes, seed, batch, checkpoint, ...);
      must include "seed" and "batch".
    rows: the rows to evaluate.
    mesh: devices to shard episodes over (default: all local devices).
    stop_after_chunks: stop after computing this many new chunks (tests of resumption).
    task_index, num_tasks: this process computes only the missing chunks whose index in the
      (row, chunk) enumeration is task_index mod num_tasks (a job array over machines).
    queue: instead, take the missing chunks one at a time by claiming them
      (`sweep_chunks.try_claim`), so that any number of processes sharing output_dir divide the
      work as it comes, however unevenly the chunks are already done or take.
    stale_after_s: in a queue, another host's claim older than this is taken over (None: only
      the claims of this host's dead processes are).

  Returns:
    {row name: {"trial_returns" [N, 10], "wall_s", **summary}} for the rows whose chunks are
    all present (all rows unless stopped early or other tasks still have chunks to do).
  """
  if not (isinstance(num_tasks, int) and num_tasks >= 1 and 0 <= task_index < num_tasks):
    raise ValueError(f"task_index={task_index}, num_tasks={num_tasks}: expected num_tasks >= 1 "
                     "and 0 <= task_index < num_tasks")
  if queue and num_tasks != 1:
    raise ValueError(f"queue=True with num_tasks={num_tasks}: a queue hands out the chunks by "
                     "claims, not by task index; give one or the other")
  check_settings(output_dir, settings)
  env_params, chemistry, items = episodes_from_settings(settings)
  n, batch = int(items.stones.shape[0]), settings["batch"]
  mesh = mesh or sharding.data_mesh()
  replicated = sharding.replicated(mesh)
  # Replicated on the mesh once per row (restored parameters are committed to one device,
  # which jit refuses to mix with the sharded states).
  params = [jax.device_put(row.policy_params, replicated) for row in rows]
  computed = 0

  def one_pass():
    """(complete rows, chunks held by others as they were passed, stopped early)."""
    nonlocal computed
    results, index, held = {}, -1, []
    for row, policy_params in zip(rows, params):
      trial_returns, wall, complete = [], 0.0, True
      for start in tqdm.tqdm(range(0, n, batch), desc=row.name, unit="chunk",
                             disable=not progress):
        index += 1
        path = sweep_chunks.chunk_path(output_dir, row.name, start)
        if os.path.exists(path):
          chunk = sweep_chunks.read_chunk(path)
        else:
          mine = queue or index % num_tasks == task_index
          if mine and stop_after_chunks is not None and computed >= stop_after_chunks:
            return results, held, True
          if mine and queue:
            mine = sweep_chunks.try_claim(path, stale_after_s=stale_after_s)
          if not mine:
            complete = False  # Another task's chunk, not finished yet.
            if queue and (holder := sweep_chunks.read_claim(path)) is not None:
              held.append((path, holder))
            continue
          try:
            chunk = _compute_chunk(row, policy_params, settings, start, min(start + batch, n),
                                   chemistry, items, env_params, mesh)
            sweep_chunks.write_chunk(path, chunk)
          finally:
            if queue:
              sweep_chunks.release(path)
          computed += 1
        trial_returns.extend(chunk["trial_returns"])
        wall += chunk["wall_s"]
      if complete:
        tr = np.asarray(trial_returns, np.float64)
        results[row.name] = {"trial_returns": tr, "wall_s": wall, **row.info.as_dict(),
                             **summarize(tr.sum(1), tr)}
    return results, held, False

  while True:
    results, held, stopped = one_pass()
    # What others held as this process passed them may be done now (they finished first):
    # then one more pass reads it, so the last process to finish returns every row.
    if stopped or not (held and all(os.path.exists(path) for path, _ in held)):
      break
  for path, holder in held:
    logging.info("%s: held by pid %s on %s since %s (delete the .claim file if that task is "
                 "gone)", path, holder.get("pid"), holder.get("host"),
                 time.strftime("%Y-%m-%d %H:%M", time.localtime(float(holder.get("time") or 0))))
  return results
