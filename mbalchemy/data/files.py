"""Datasets on disk: export a generated dataset as shards, and read them back.

Format (version 1): a directory with `meta.json` and `shard_XXXXX.npz`, each
shard holding `indices` int64[n], `obs_thirds` int8[n, 201, 39] (3 * obs,
exact: every observation value is a multiple of 1/3), `rewards` int8[n, 201]
and `actions` int8[n, 200]. Writing never overwrites an existing shard with
different content: a rerun skips finished shards (resume) and refuses a
directory made with another spec.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np
import tqdm

from mbalchemy.data import trajectories as tr

FORMAT_VERSION = 1


def to_arrays(batch: tr.Trajectories) -> dict:
  obs_thirds = np.rint(np.asarray(batch.obs, np.float64) * 3)
  return {"obs_thirds": obs_thirds.astype(np.int8), "rewards": np.asarray(batch.rewards).astype(np.int8),
          "actions": np.asarray(batch.actions).astype(np.int8)}


def from_arrays(arrays: dict) -> tr.Trajectories:
  obs = (np.asarray(arrays["obs_thirds"], np.float64) / 3.0).astype(np.float32)
  return tr.Trajectories(obs=obs, rewards=np.asarray(arrays["rewards"], np.float32),
                         actions=np.asarray(arrays["actions"], np.int32))


def _meta(spec: tr.DatasetSpec, split: int, num_episodes: int, shard_size: int) -> dict:
  return {"format_version": FORMAT_VERSION, "spec": dataclasses.asdict(spec), "split": split,
          "num_episodes": num_episodes, "shard_size": shard_size}


def export(spec: tr.DatasetSpec, out_dir: str, num_episodes: int, shard_size: int = 10_000,
           split: int = tr.TRAIN, progress: bool = True) -> list[str]:
  """Writes episodes [0, num_episodes) of a split as shards; resumes a partial export.

  Raises:
    ValueError: if out_dir holds a dataset with other settings.
  """
  os.makedirs(out_dir, exist_ok=True)
  meta = _meta(spec, split, num_episodes, shard_size)
  meta_path = os.path.join(out_dir, "meta.json")
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      existing = json.load(f)
    if existing != meta:
      raise ValueError(f"{out_dir} already holds a dataset with other settings: {existing} "
                       f"(requested {meta}); use another directory")
  else:
    with open(meta_path, "w") as f:
      json.dump(meta, f, indent=1)
  gen = jax.jit(tr.generate, static_argnums=2)
  key = spec.split_key(split)
  paths = []
  starts = range(0, num_episodes, shard_size)
  for shard, start in enumerate(tqdm.tqdm(starts, desc="export", unit="shard", disable=not progress)):
    path = os.path.join(out_dir, f"shard_{shard:05d}.npz")
    paths.append(path)
    if os.path.exists(path):
      continue
    indices = np.arange(start, min(start + shard_size, num_episodes))
    arrays = to_arrays(jax.device_get(gen(key, indices, spec.env_params)))
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, indices=indices, **arrays)
    os.replace(tmp, path)  # Atomic: an interrupted export never leaves a truncated shard.
  return paths


class FileDataset:
  """An exported dataset loaded into host memory, with step-indexed batches."""

  def __init__(self, directory: str):
    meta_path = os.path.join(directory, "meta.json")
    if not os.path.exists(meta_path):
      raise FileNotFoundError(f"no dataset at {directory}: {meta_path} is missing")
    with open(meta_path) as f:
      self.meta = json.load(f)
    if self.meta.get("format_version") != FORMAT_VERSION:
      raise ValueError(f"{directory}: format_version {self.meta.get('format_version')} is not "
                       f"supported (expected {FORMAT_VERSION})")
    num_shards = -(-self.meta["num_episodes"] // self.meta["shard_size"])
    parts = []
    for shard in range(num_shards):
      path = os.path.join(directory, f"shard_{shard:05d}.npz")
      if not os.path.exists(path):
        raise FileNotFoundError(f"{directory} is incomplete: {path} is missing (rerun the export)")
      with np.load(path) as z:
        parts.append({k: z[k] for k in z.files})
    self.arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    self.spec = tr.DatasetSpec(**self.meta["spec"])

  def __len__(self) -> int:
    return int(self.arrays["indices"].shape[0])

  def episodes(self, indices) -> tr.Trajectories:
    return from_arrays({k: v[np.asarray(indices)] for k, v in self.arrays.items() if k != "indices"})

  def train_batch(self, step: int, batch_size: int) -> tr.Trajectories:
    """Batch of step `step`: uniform with replacement, a pure function of (seed, step)."""
    rng = np.random.default_rng([self.spec.seed, 1000, int(step)])
    return self.episodes(rng.integers(0, len(self), batch_size))
