"""The belief head: a learned posterior over the chemistry, for revealed leaf values (not in the
paper).

The search's best leaf value with the exact Bayesian model is "revealed": the optimum of the rest
of the trial (`mbalchemy.env.optimum.trial_value`) under a chemistry drawn from the posterior. A
regression on that value (`mbalchemy.model.value`) has to learn the optimiser as well as the
inference; this head learns only the inference and leaves the optimum to the exact solver. It
predicts the four factors that index a chemistry (`chemistry_factors`: rotation, stone map,
potion map, graph: 1 x 8 x 48 x 109 = 41,856 chemistries on the evaluation level), each a
softmax, trained by cross-entropy against the episode's true chemistry (a training-only target
from the simulator, never a model input). The product of the four marginals approximates the
posterior; its draws price the learned model's leaves exactly as the Bayes model's particles do.

Inputs, as the value head's (the state after token t, so that the K children of a chance node
share e_t): e_t, the one-hot ids of o_{t+1}, the conditioning's state after o_{t+1} (the
outcome memory's table, if the model has one), and the steps left in the trial; with
`ModelConfig.belief_inputs="memory"` all but e_t (the memory holds what the history says about
the chemistry, and the head then trains without the Transformer).

Frames (`ModelConfig.belief_frame`). The chemistry's own indices are latent: the potion map's
signs and the graph's edges are those of the latent cube, which the stones show reflected by
the stone map (perceived = stone_signs * latent on this level's identity rotation). A dip shows
them in perceived coordinates: a colour's perceived direction is stone_sign * potion_sign on its
axis, an edge crossed or blocked is a perceived edge. In the "perceived" frame the head predicts
(stone map, potion map with the perceived signs, graph reflected into perceived coordinates):
the same 41,856 chemistries, one to one (the 109 graphs are closed under the cube's
reflections), but each factor a local function of the outcome memory instead of an XOR with the
stone map. `in_frame` maps between the frames (an involution).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy import env as aenv
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C
from mbalchemy.env.alchemy import split_observation
from mbalchemy.model.value import head_inputs, hidden_layers

FACTORS = ("rotation", "stone_map", "potion_map", "graph")
FACTOR_SIZES = (len(chem_lib.ROTATIONS), 8, 48, len(chem_lib.GRAPHS))
_GRAPH_CODES = (chem_lib.GRAPHS.reshape(len(chem_lib.GRAPHS), -1).astype(np.int64)
                << np.arange(24)).sum(-1)
_ROTATIONS = np.asarray(chem_lib.ROTATIONS, np.float32)
FRAMES = ("latent", "perceived")


def _frame_tables():
  """(reflect [109, 8]: the index of graph g reflected by sign vector s; product [8, 8]: the
  index of the elementwise product of two sign vectors)."""
  graphs = np.asarray(chem_lib.GRAPHS, bool)
  signs = np.asarray(chem_lib.SIGN_VECTORS)
  vertices = np.asarray(C.VERTEX_COORDS)
  index = {g.tobytes(): i for i, g in enumerate(graphs)}
  sign_index = {tuple(v): i for i, v in enumerate(signs.tolist())}
  # Vertex v reflected by s: the vertex with coordinates s * coords(v).
  moved = (vertices[None, :, None, :] * signs[:, None, None, :] == vertices[None, None]).all(-1)
  moved = moved.argmax(-1)  # [8 signs, 8 vertices]
  reflect = np.zeros((len(graphs), len(signs)), np.int32)
  for g, edges in enumerate(graphs):
    for s in range(len(signs)):
      out = np.zeros_like(edges)
      out[moved[s]] = edges  # edges[v, k] is the edge along axis k at v: at s * v after.
      reflect[g, s] = index[out.tobytes()]  # KeyError if the graphs were not closed.
  product = np.array([[sign_index[tuple((signs[a] * signs[b]).tolist())] for b in range(8)]
                      for a in range(8)], np.int32)
  return reflect, product


_REFLECT, _SIGN_PRODUCT = _frame_tables()


class Factors(NamedTuple):
  """A chemistry's four indices (any batch shape), int32 each."""
  rotation: jax.Array
  stone_map: jax.Array
  potion_map: jax.Array
  graph: jax.Array


def chemistry_factors(chem: aenv.Chemistry) -> Factors:
  """The indices of `chem` (batched or not): the belief head's targets."""
  codes = jnp.sum(chem.edges.reshape(chem.edges.shape[:-2] + (-1,)).astype(jnp.int32)
                  << jnp.arange(24, dtype=jnp.int32), axis=-1)
  graph = jnp.argmax(codes[..., None] == jnp.asarray(_GRAPH_CODES, jnp.int32), axis=-1)
  return Factors(rotation=jnp.asarray(chem.rotation, jnp.int32),
                 stone_map=chem.stone_map_index.astype(jnp.int32),
                 potion_map=chem.potion_map_index.astype(jnp.int32),
                 graph=graph.astype(jnp.int32))


def chemistry_of(f: Factors) -> aenv.Chemistry:
  """The chemistry with indices `f` (the inverse of `chemistry_factors`)."""
  return aenv.Chemistry(
      potion_perm=jnp.asarray(chem_lib.PERMUTATIONS)[f.potion_map // 8],
      potion_signs=jnp.asarray(chem_lib.SIGN_VECTORS)[f.potion_map % 8],
      stone_signs=jnp.asarray(chem_lib.SIGN_VECTORS)[f.stone_map],
      rotation=f.rotation, edges=jnp.asarray(chem_lib.GRAPHS)[f.graph])


def state_showing(chem: aenv.Chemistry, key, obs, t) -> aenv.EnvState:
  """A simulator state (one episode) that shows observation `obs` (float[39]) at step t if the
  chemistry is `chem`: its present stones and potions get the latent values `chem` gives their
  perceived features and colours; later trials' items are fresh draws."""
  obs = jnp.asarray(obs, jnp.float32)
  stones, potions = split_observation(obs)
  aligned = stones[:, :3] @ jnp.asarray(_ROTATIONS)[chem.rotation].T   # a = M f
  z = jnp.round(chem.stone_signs * aligned)                           # [3, 3] in {-1, 1}
  vertex = jnp.argmax(jnp.all(z[:, None, :] == jnp.asarray(C.VERTEX_COORDS)[None], -1), -1)
  colours = jnp.clip(jnp.round((potions[:, 0] + 1.0) * 3.0).astype(jnp.int32), 0, 5)
  latent_potions = jnp.argsort(aenv.colour_of_latent_potion(chem))[colours]
  items = aenv.sample_items(key, None)
  trial = jnp.minimum(t // C.STEPS_PER_TRIAL, C.NUM_TRIALS - 1)
  items = items.replace(potions=items.potions.at[trial].set(latent_potions),
                        stones=items.stones.at[trial].set(vertex))
  return aenv.EnvState(chemistry=chem, items=items, stones=vertex.astype(jnp.int32),
                       stone_exists=stones[:, 4] == 0, potion_exists=potions[:, 1] == 0,
                       t=jnp.asarray(t, jnp.int32))


def in_frame(f: Factors, frame: str) -> Factors:
  """The indices of the same chemistry in the other frame: latent -> `frame`, and (an
  involution: reflecting twice by the same signs is the identity) `frame` -> latent."""
  if frame not in FRAMES:
    raise ValueError(f"belief frame {frame!r}: expected one of {FRAMES}")
  if frame == "latent":
    return f
  s = f.stone_map
  return Factors(rotation=f.rotation, stone_map=s,
                 potion_map=8 * (f.potion_map // 8) + jnp.asarray(_SIGN_PRODUCT)[s, f.potion_map % 8],
                 graph=jnp.asarray(_REFLECT)[f.graph, s])


def targets(chem: aenv.Chemistry, frame: str = "latent") -> Factors:
  """The belief head's training targets: the indices of `chem` in `frame`."""
  return in_frame(chemistry_factors(chem), frame)


def draw(logits: Factors, key, frame: str = "latent") -> aenv.Chemistry:
  """One chemistry drawn from the head's factored posterior (logits in `frame`)."""
  return chemistry_of(in_frame(sample(logits, key), frame))


def cross_entropy(logits: Factors, target: Factors) -> jax.Array:
  """float32[...]: the sum over the four factors of -log p(true index)."""
  return sum(-jnp.take_along_axis(jax.nn.log_softmax(l), jnp.asarray(t)[..., None], -1)[..., 0]
             for l, t in zip(logits, target))


def sample(logits: Factors, key) -> Factors:
  """One draw of the four indices from their (independent) softmaxes."""
  keys = jax.random.split(key, len(FACTORS))
  return Factors(*(jax.random.categorical(k, l).astype(jnp.int32) for k, l in zip(keys, logits)))


class BeliefHead(nn.Module):
  """(e_t [..., E], ids of o_{t+1} [..., 39], memory after o_{t+1} or None, step t + 1 [...])
  -> `Factors` of logits [..., size] each: the learned posterior over the chemistry."""

  hidden: int = 256
  dtype: str = "float32"
  read_e: bool = True  # False: `ModelConfig.belief_inputs="memory"` (e_t is ignored).

  @nn.compact
  def __call__(self, e, next_obs_ids, memory, position) -> Factors:
    dtype = jnp.dtype(self.dtype)
    x = head_inputs(e if self.read_e else None, next_obs_ids, memory, position, dtype)
    x = hidden_layers(x, self.hidden, dtype)
    return Factors(*(nn.Dense(n, dtype=dtype, name=name)(x).astype(jnp.float32)
                     for name, n in zip(FACTORS, FACTOR_SIZES)))
