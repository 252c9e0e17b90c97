"""DeepMind's 1000 released evaluation episodes of L-EVAL, shipped with the package.

`evaluation_set.npz` was converted once from `shared/fixtures/evaluation_set.json`
by `experiments/convert_evaluation_set.py` (dm_alchemy's chemistries are
Apache-2.0, Copyright DeepMind Technologies Limited; see `data/NOTICE`).
"""

from __future__ import annotations

import functools
import json
import os

import chex
import jax
import numpy as np
from flax import struct

from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env.alchemy import Items, validate_items

LEVEL = "perceptual_mapping_randomized_with_random_bottleneck"
DATA_FILE = os.path.join(os.path.dirname(__file__), "data", "evaluation_set.npz")


@struct.dataclass
class EvaluationSet:
  """N fixed episodes: chemistry and items, plus DeepMind's released returns."""
  chemistry: chem_lib.Chemistry       # batched: leaves lead with [N].
  items: Items                        # stones int32[N, 10, 3], potions int32[N, 10, 12].
  ideal_observer: chex.Array          # float32[N, 10]: released ideal-observer trial returns.
  search_oracle: chex.Array           # float32[N, 10]: released search-oracle trial returns.

  @property
  def size(self) -> int:
    return int(self.items.stones.shape[0])

  def first(self, n: int | None) -> "EvaluationSet":
    """The first n episodes (all if n is None); ValueError if n is out of range."""
    if n is None:
      return self
    if not 1 <= n <= self.size:
      raise ValueError(f"first={n} is out of range: expected 1 <= first <= {self.size}")
    return self.__class__(**{f: jax.tree.map(lambda x: x[:n], getattr(self, f)) for f in
                             ("chemistry", "items", "ideal_observer", "search_oracle")})


def convert_json(json_path: str, out_path: str = DATA_FILE) -> EvaluationSet:
  """Converts the fixture JSON into the compact npz shipped in the package."""
  with open(json_path) as f:
    data = json.load(f)
  if data["level"] != LEVEL:
    raise ValueError(f"expected an evaluation set of level {LEVEL!r}, got {data['level']!r}")
  chems = [chem_lib.chemistry_from_dict(e["chemistry"]) for e in data["episodes"]]
  arrays = {
      "potion_perm": np.stack([c.potion_perm for c in chems]).astype(np.int8),
      "potion_signs": np.stack([c.potion_signs for c in chems]).astype(np.int8),
      "stone_signs": np.stack([c.stone_signs for c in chems]).astype(np.int8),
      "rotation": np.array([c.rotation for c in chems], np.int8),
      "edges": np.stack([c.edges for c in chems]),
      "stones": np.array([[t["stones"] for t in e["trials"]] for e in data["episodes"]], np.int8),
      "potions": np.array([[t["potions"] for t in e["trials"]] for e in data["episodes"]], np.int8),
      "ideal_observer": np.array([e["released_per_trial"]["ideal_observer"] for e in data["episodes"]], np.float32),
      "search_oracle": np.array([e["released_per_trial"]["search_oracle"] for e in data["episodes"]], np.float32),
  }
  for e, io, so in zip(data["episodes"], arrays["ideal_observer"], arrays["search_oracle"]):
    if io.sum() != e["released_returns"]["ideal_observer"] or so.sum() != e["released_returns"]["search_oracle"]:
      raise ValueError(f"episode {e['index']}: per-trial returns do not sum to the episode return")
  np.savez_compressed(out_path, **arrays)
  return _from_arrays(arrays)


def _from_arrays(a) -> EvaluationSet:
  chemistry = chem_lib.Chemistry(
      potion_perm=np.asarray(a["potion_perm"], np.int32), potion_signs=np.asarray(a["potion_signs"], np.int32),
      stone_signs=np.asarray(a["stone_signs"], np.int32), rotation=np.asarray(a["rotation"], np.int32),
      edges=np.asarray(a["edges"], bool))
  items = Items(stones=np.asarray(a["stones"], np.int32), potions=np.asarray(a["potions"], np.int32))
  return EvaluationSet(chemistry=chemistry, items=items,
                       ideal_observer=np.asarray(a["ideal_observer"], np.float32),
                       search_oracle=np.asarray(a["search_oracle"], np.float32))


@functools.lru_cache(maxsize=1)
def _load_cached() -> EvaluationSet:
  if not os.path.exists(DATA_FILE):
    raise FileNotFoundError(f"evaluation set data file missing: {DATA_FILE} "
                            "(run experiments/convert_evaluation_set.py)")
  with np.load(DATA_FILE) as a:
    es = _from_arrays(dict(a))
  # Validate every episode once (cheap: 1000 small checks).
  for i in range(es.size):
    chem_lib.validate_chemistry(jax.tree.map(lambda x: x[i], es.chemistry), rotation_allowed=False)
    validate_items(jax.tree.map(lambda x: x[i], es.items))
  return es


def load(first: int | None = None) -> EvaluationSet:
  """DeepMind's evaluation set (all 1000 episodes, or the first `first`)."""
  return _load_cached().first(first)

