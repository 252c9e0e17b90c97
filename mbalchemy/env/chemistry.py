"""Chemistries of symbolic Alchemy: graphs, potion maps, stone maps, rotations.

A chemistry is the hidden task of one episode (spec §3). It is stored in
latent terms so that dynamics never depend on how things look:

* `edges[v, k]`: is there an edge from latent vertex `v` along axis `k`
  (symmetric: `edges[v, k] == edges[v ^ (1 << k), k]`);
* potion map `(potion_perm, potion_signs)`: colour `(p, d)` pushes a stone
  toward `z[potion_perm[p]] = d * potion_signs[potion_perm[p]]`;
* stone map `stone_signs`: aligned coordinates `a = stone_signs * z`;
* `rotation`: index into `ROTATIONS` (perceived `f = M^-1 a`).

The 109 valid graphs and their prior (spec §3.3) are built at import from the
constraint rule, in dm_alchemy's enumeration order.
"""

from __future__ import annotations

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbalchemy.env import constants as C

# --------------------------------------------------------------------------
# Graph prior (spec §3.3).

_CONSTRAINT_VALUES = (-1, 1, None)  # dm_alchemy order: -1, +1, '*'.


def _graph_of_constraint(constraint) -> np.ndarray:
  """Edges bool[8, 3] of a constraint ((c[i][j_lo], c[i][j_hi]) per axis i)."""
  edges = np.zeros((C.NUM_VERTICES, C.NUM_AXES), dtype=bool)
  for axis, pair in enumerate(constraint):
    others = [j for j in range(C.NUM_AXES) if j != axis]
    for v in range(C.NUM_VERTICES):
      z = C.VERTEX_COORDS[v]
      edges[v, axis] = all(c is None or z[j] == c for j, c in zip(others, pair))
  return edges


def _is_valid_graph(edges: np.ndarray) -> bool:
  """Connected and touching all 8 vertices."""
  if not all(edges[v].any() for v in range(C.NUM_VERTICES)):
    return False
  seen, frontier = {0}, [0]
  while frontier:
    v = frontier.pop()
    for k in range(C.NUM_AXES):
      u = v ^ (1 << k)
      if edges[v, k] and u not in seen:
        seen.add(u)
        frontier.append(u)
  return len(seen) == C.NUM_VERTICES


def _build_graph_table():
  pairs = list(itertools.product(_CONSTRAINT_VALUES, repeat=2))
  graphs, num_fixed = [], []
  for constraint in itertools.product(pairs, repeat=C.NUM_AXES):
    edges = _graph_of_constraint(constraint)
    if _is_valid_graph(edges):
      graphs.append(edges)
      num_fixed.append(sum(c is not None for pair in constraint for c in pair))
  num_fixed = np.array(num_fixed)
  probs = np.array([0.25 / np.sum(num_fixed == k) for k in num_fixed])
  return np.stack(graphs), probs, num_fixed


GRAPHS, GRAPH_PRIOR, GRAPH_NUM_CONSTRAINTS = _build_graph_table()
# GRAPHS: bool[109, 8, 3]; GRAPH_PRIOR: float64[109] (sums to 1).
FULL_GRAPH_INDEX = int(np.flatnonzero(GRAPH_NUM_CONSTRAINTS == 0)[0])
FULL_GRAPH = GRAPHS[FULL_GRAPH_INDEX]

# --------------------------------------------------------------------------
# Potion maps (spec §3.4), stone maps (§3.5), rotations (§3.6).

PERMUTATIONS = np.array(list(itertools.permutations(range(3))), dtype=np.int32)  # [6, 3]
SIGN_VECTORS = C.VERTEX_COORDS  # [8, 3]: sign vector with index idx(sigma).

ROTATIONS = np.array([
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
    [[1, 1, 0], [-1, 1, 0], [0, 0, 1]],
    [[1, 0, -1], [0, 1, 0], [1, 0, 1]],
    [[1, 0, 0], [0, 1, 1], [0, -1, 1]],
], dtype=np.int32)  # [4, 3, 3]: a = M f.
INVERSE_ROTATIONS = np.linalg.inv(ROTATIONS).astype(np.float32)  # [4, 3, 3], entries 0, +-1/2, 1.


@struct.dataclass
class Chemistry:
  """The hidden task of one episode (batch dimensions lead if batched)."""
  potion_perm: chex.Array   # int32[3]: perceived potion dim p -> latent dim.
  potion_signs: chex.Array  # int32[3]: sign per LATENT dim, in {-1, +1}.
  stone_signs: chex.Array   # int32[3]: aligned = stone_signs * latent, in {-1, +1}.
  rotation: chex.Array      # int32[]: index into ROTATIONS (0 = none).
  edges: chex.Array         # bool[8, 3]: edge from vertex v along axis k.

  @property
  def potion_map_index(self):
    """dm_alchemy's index 8 * rank(perm) + idx(signs), in [0, 48)."""
    rank = jnp.argmax(jnp.all(jnp.asarray(PERMUTATIONS) == self.potion_perm[..., None, :], -1), -1)
    return 8 * rank + sign_index(self.potion_signs)

  @property
  def stone_map_index(self):
    return sign_index(self.stone_signs)

  @property
  def num_edges(self):
    return jnp.sum(self.edges, axis=(-2, -1)) // 2


def sign_index(signs):
  """idx(sigma) = sum_i ((sigma_i + 1) / 2) 2^i."""
  return jnp.sum(((signs + 1) // 2) * jnp.array([1, 2, 4]), axis=-1)


def sample_chemistry(key: chex.PRNGKey, params) -> Chemistry:
  """Draws a chemistry from the level's prior (spec §3.7).

  Args:
    key: PRNG key.
    params: `EnvParams` of the level.

  Returns:
    An unbatched `Chemistry`.
  """
  k_perm, k_psign, k_ssign, k_graph, k_rot = jax.random.split(key, 5)
  identity = jnp.arange(3, dtype=jnp.int32)
  ones = jnp.ones(3, jnp.int32)
  if params.randomize_maps:
    perm = jnp.asarray(PERMUTATIONS)[jax.random.randint(k_perm, (), 0, 6)]
    potion_signs = jnp.asarray(SIGN_VECTORS)[jax.random.randint(k_psign, (), 0, 8)]
    stone_signs = jnp.asarray(SIGN_VECTORS)[jax.random.randint(k_ssign, (), 0, 8)]
  else:
    perm, potion_signs, stone_signs = identity, ones, ones
  if params.random_graph:
    graph = jax.random.categorical(k_graph, jnp.log(jnp.asarray(GRAPH_PRIOR, jnp.float32)))
    edges = jnp.asarray(GRAPHS)[graph]
  else:
    edges = jnp.asarray(FULL_GRAPH)
  if params.rotation:
    rotation = jax.random.randint(k_rot, (), 0, 4)
  else:
    rotation = jnp.zeros((), jnp.int32)
  return Chemistry(potion_perm=perm.astype(jnp.int32), potion_signs=potion_signs.astype(jnp.int32),
                   stone_signs=stone_signs.astype(jnp.int32), rotation=rotation.astype(jnp.int32),
                   edges=edges)


# --------------------------------------------------------------------------
# Conversions and host-side validation.

def edges_from_cube_edge_flags(flags) -> np.ndarray:
  """bool[8, 3] edges from 12 flags in the cube-edge order of spec §3.1."""
  flags = np.asarray(flags)
  if flags.shape != (12,) or not np.isin(flags, (0, 1)).all():
    raise ValueError(f"expected 12 edge flags in {{0, 1}}, got {flags.tolist()}")
  edges = np.zeros((C.NUM_VERTICES, C.NUM_AXES), dtype=bool)
  for (u, v), present in zip(C.CUBE_EDGES, flags):
    axis = int(np.log2(u ^ v))
    edges[u, axis] = edges[v, axis] = bool(present)
  return edges


def cube_edge_flags(edges) -> np.ndarray:
  """Inverse of `edges_from_cube_edge_flags`: int32[12]."""
  edges = np.asarray(edges)
  return np.array([edges[u, int(np.log2(u ^ v))] for u, v in C.CUBE_EDGES], dtype=np.int32)


def chemistry_from_dict(d: dict) -> Chemistry:
  """Parses the fixture encoding (spec fixtures/README.md) into a Chemistry."""
  rotation = np.asarray(d["rotation_matrix"], dtype=np.int32)
  matches = np.flatnonzero((ROTATIONS == rotation).all(axis=(1, 2)))
  if matches.size != 1:
    raise ValueError(f"rotation_matrix {rotation.tolist()} is not one of the 4 rotations of spec §3.6")
  chem = Chemistry(
      potion_perm=np.asarray(d["potion_dim_map"], np.int32),
      potion_signs=np.asarray(d["potion_dir_map"], np.int32),
      stone_signs=np.asarray(d["stone_map"], np.int32),
      rotation=np.int32(matches[0]),
      edges=edges_from_cube_edge_flags(d["edges_present_in_cube_edge_order"]))
  validate_chemistry(chem)
  return chem


def graph_index(edges) -> int:
  """Index of `edges` in GRAPHS; ValueError if it is not one of the 109 valid graphs."""
  edges = np.asarray(edges, dtype=bool)
  matches = np.flatnonzero((GRAPHS == edges).all(axis=(1, 2)))
  if matches.size != 1:
    raise ValueError(
        f"edges {cube_edge_flags(edges).tolist()} (cube-edge order) is not one of the "
        f"{len(GRAPHS)} valid graphs of spec §3.3")
  return int(matches[0])


def validate_chemistry(chem: Chemistry, rotation_allowed: bool = True) -> None:
  """Raises ValueError naming the bad field if `chem` is not a valid chemistry.

  Works on concrete (host) values of one unbatched chemistry.
  """
  perm = np.asarray(chem.potion_perm)
  if perm.shape != (3,) or sorted(perm.tolist()) != [0, 1, 2]:
    raise ValueError(f"potion_perm must be a permutation of (0, 1, 2), got {perm.tolist()}")
  for name in ("potion_signs", "stone_signs"):
    v = np.asarray(getattr(chem, name))
    if v.shape != (3,) or not np.isin(v, (-1, 1)).all():
      raise ValueError(f"{name} must be 3 values in {{-1, +1}}, got {v.tolist()}")
  rot = np.asarray(chem.rotation)
  if rot.shape != () or not 0 <= int(rot) < len(ROTATIONS):
    raise ValueError(f"rotation must be a scalar index in [0, 4), got {rot.tolist()}")
  if not rotation_allowed and int(rot) != 0:
    raise ValueError(f"rotation {int(rot)} given for a level without rotation (expected 0)")
  edges = np.asarray(chem.edges)
  if edges.shape != (C.NUM_VERTICES, C.NUM_AXES):
    raise ValueError(f"edges must have shape (8, 3), got {edges.shape}")
  graph_index(edges)
