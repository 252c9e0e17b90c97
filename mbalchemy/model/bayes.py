"""Exact Bayesian next-observation predictor: the entropy floor of any world model.

A learned world model can at best predict o_{t+1} as the posterior predictive
of the true generative process: a mixture over every chemistry of the level's
prior, weighted by how well each explains the history. With a finite
hypothesis space that mixture is exact:

* hypotheses: every (rotation, stone map, potion map, graph) in the level's
  support (default level: 8 x 48 x 109 = 41,856), with the level's prior;
* given a hypothesis the dynamics inside a trial are deterministic, so a dip
  (stone s into potion p) has likelihood 1 if the hypothesis predicts the
  stone seen at t + 1 and 0 otherwise; no-ops and cauldrons tell nothing;
* a trial start shows fresh items drawn i.i.d. uniform (latent stones over 8
  vertices, potions over 6 types): likelihood (1/8)^3 (1/6)^12 times 1 if every
  stone's (features, reward indicator) is an image of a vertex under the
  hypothesis; o_0 conditions the posterior the same way but is not scored.

`sequence_nll` returns the NLL of each predicted step in the layout of
`mbalchemy.model.sequence_nll`, so the training losses' split and per-trial
split apply unchanged: a model's entropy minus this one is how far it is from
optimal on the same episodes.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mbalchemy.env import alchemy
from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import constants as C
from mbalchemy.env.levels import EnvParams

# Fresh items' NLL at a trial start when the stones' indicators are certain: 3 ln 8 + 12 ln 6.
FRESH_ITEMS_NATS = float(C.NUM_STONES * np.log(C.NUM_VERTICES)
                         + C.NUM_POTIONS * np.log(C.NUM_POTION_TYPES))
_NUM_CODES = 27  # Perceived stone features in {-1, 0, 1}^3, coded sum_i (f_i + 1) 3^i.


@struct.dataclass
class Hypotheses:
  """Every chemistry of a level's support, as lookup tables (H hypotheses).

  Ordered by (rotation, stone map index, potion map index, graph index), the graph fastest.
  """
  log_prior: chex.Array      # float32[H], normalised.
  latent_of_code: chex.Array  # int32[H, 27]: perceived-feature code -> latent vertex (-1: none).
  code_of_latent: chex.Array  # int32[H, 8]: latent vertex -> perceived-feature code.
  latent_of_colour: chex.Array  # int32[H, 6]: perceived colour -> latent potion type.
  edges: chex.Array          # bool[H, 8, 3].
  chemistry: chem_lib.Chemistry  # the hypotheses themselves (batched over H), for tests/lookup.

  @property
  def size(self) -> int:
    return int(self.log_prior.shape[0])


def feature_code(features, xp=jnp):
  """int32[...]: code of perceived features float[..., 3] in {-1, 0, 1}; -1 if not such values.

  `xp` is `jnp` (traceable) or `np` (host tables).
  """
  features = xp.asarray(features, xp.float32)
  f = xp.round(features)
  ok = xp.all((f == features) & (xp.abs(f) <= 1), axis=-1)
  code = xp.sum((f + 1).astype(xp.int32) * xp.array([1, 3, 9], xp.int32), axis=-1)
  return xp.where(ok, code, -1)


def hypotheses(params: EnvParams) -> Hypotheses:
  """The level's chemistries (support of `chemistry.sample_chemistry`) with their prior."""
  if params.end_trial_action:
    raise ValueError("the Bayesian predictor supports levels without the end-trial action "
                     f"(got end_trial_action={params.end_trial_action})")
  rotations = range(len(chem_lib.ROTATIONS)) if params.rotation else [0]
  identity_signs = int(chem_lib.sign_index(np.ones(3, np.int32)))  # index of (+1, +1, +1)
  stone_maps = range(8) if params.randomize_maps else [identity_signs]
  # Potion map index 8 * rank(perm) + idx(signs); the identity permutation has rank 0.
  potion_maps = range(48) if params.randomize_maps else [identity_signs]
  graphs = range(len(chem_lib.GRAPHS)) if params.random_graph else [chem_lib.FULL_GRAPH_INDEX]
  grid = np.array([(r, s, m, g) for r in rotations for s in stone_maps for m in potion_maps
                   for g in graphs], dtype=np.int32)  # [H, 4]
  r, s, m, g = grid.T
  stone_signs = chem_lib.SIGN_VECTORS[s]
  chem = chem_lib.Chemistry(
      potion_perm=chem_lib.PERMUTATIONS[m // 8], potion_signs=chem_lib.SIGN_VECTORS[m % 8],
      stone_signs=stone_signs, rotation=r, edges=chem_lib.GRAPHS[g])
  # Perceived features of each latent vertex (as `alchemy.observation`): f = M^-1 (s * z).
  aligned = stone_signs[:, None, :] * C.VERTEX_COORDS[None]                     # [H, 8, 3]
  features = np.einsum("hij,hvj->hvi", chem_lib.INVERSE_ROTATIONS[r], aligned)  # [H, 8, 3]
  codes = feature_code(features, np)                                 # [H, 8]
  if (codes < 0).any():
    raise AssertionError("perceived stone features outside {-1, 0, 1}")
  latent_of_code = np.full((len(grid), _NUM_CODES), -1, np.int32)
  np.put_along_axis(latent_of_code, codes, np.arange(8, dtype=np.int32)[None], axis=1)
  colour = np.asarray(jax.jit(jax.vmap(alchemy.colour_of_latent_potion))(chem))  # [H, 6]
  latent_of_colour = np.argsort(colour, axis=1).astype(np.int32)
  log_prior = np.log(np.asarray(chem_lib.GRAPH_PRIOR, np.float64)[g])
  log_prior -= np.logaddexp.reduce(log_prior)
  return Hypotheses(log_prior=jnp.asarray(log_prior, jnp.float32),
                    latent_of_code=jnp.asarray(latent_of_code),
                    code_of_latent=jnp.asarray(codes, jnp.int32),
                    latent_of_colour=jnp.asarray(latent_of_colour),
                    edges=jnp.asarray(chem.edges),
                    chemistry=jax.tree.map(jnp.asarray, chem))


def indicator_index(indicator, xp=jnp):
  """int32[...]: index 0..3 of a reward indicator in {-1, -1/3, 1/3, 1} (sum of latent coords / 3)."""
  return xp.round((xp.asarray(indicator, xp.float32) + 1.0) * 1.5).astype(xp.int32)


def stone_code(features, indicator, xp=jnp):
  """int32[...]: observable code of a stone, feature code + 27 * indicator index (-1: no such)."""
  code = feature_code(features, xp)
  return xp.where(code >= 0, code + _NUM_CODES * indicator_index(indicator, xp), -1)


NUM_DIPS = C.NUM_POTION_TYPES * _NUM_CODES  # (perceived colour, perceived stone) pairs.


@jax.jit  # One program: dispatched op by op it compiles each primitive (3.4 s against 0.7 s).
def dip_table(hyp: Hypotheses) -> jax.Array:
  """int8[6 * 27, H]: `stone_code` of the stone after each dip, by hypothesis.

  Row `27 * colour + code` is the dip of potion colour c into the stone of perceived features
  `code`; -1 where the hypothesis has no stone with those features. Inside a trial a dip is
  deterministic given the chemistry, so a hypothesis explains a dip iff its entry equals the
  `stone_code` seen after it.
  """
  colour, code = np.divmod(np.arange(NUM_DIPS), _NUM_CODES)
  z = hyp.latent_of_code[:, code]                                            # [H, R]
  latent = hyp.latent_of_colour[:, colour]                                   # [H, R]
  k, bit = latent // 2, latent % 2
  zc = jnp.maximum(z, 0)
  edge = hyp.edges[jnp.arange(hyp.size)[:, None], zc, k]                     # [H, R]
  moves = (((zc >> k) & 1) != bit) & edge
  new_z = jnp.where(moves, zc ^ (1 << k), zc)
  after = (jnp.take_along_axis(hyp.code_of_latent, new_z, 1)
           + _NUM_CODES * jnp.asarray(_INDICATOR_INDEX)[new_z])
  return jnp.where(z >= 0, after, -1).T.astype(jnp.int8)


@jax.jit
def indicator_table(hyp: Hypotheses) -> jax.Array:
  """int8[27, H]: indicator index of the stone with perceived features `code` (-1: none)."""
  z = hyp.latent_of_code                                                     # [H, 27]
  return jnp.where(z >= 0, jnp.asarray(_INDICATOR_INDEX)[jnp.maximum(z, 0)], -1).T.astype(jnp.int8)


_INDICATOR_INDEX = np.round((np.asarray(C.INDICATOR_BY_VERTEX) + 1.0) * 1.5).astype(np.int32)


def stones_consistent(indicators, obs) -> jax.Array:
  """bool[H]: every present stone of `obs` (float[39]) is (features, indicator) of a vertex.

  `indicators` is `indicator_table(hyp)` (or its columns for a subset of hypotheses).
  """
  stones, _ = alchemy.split_observation(obs)
  present = stones[:, 4] == 0
  code = feature_code(stones[:, :3])                                        # [3]
  seen = indicator_index(stones[:, 3])
  ok = (code[:, None] >= 0) & (indicators[jnp.maximum(code, 0)] == seen[:, None])  # [3, H]
  return jnp.all(ok | ~present[:, None], axis=0)


def dip_of(obs, action) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(is a dip, dip row of `dip_table`, stone slot) of `action` at observation `obs`.

  A dip is a potion action on a present stone and a present potion (else a no-op or a
  cauldron, which tell nothing about the chemistry).
  """
  a = action - 1
  s = jnp.clip(a // C.ACTIONS_PER_STONE, 0, C.NUM_STONES - 1)
  q = jnp.where(a >= 0, a % C.ACTIONS_PER_STONE, 0)
  p = jnp.clip(q - 1, 0, C.NUM_POTIONS - 1)
  base = C.STONE_FEATURES * s
  potion = C.NUM_STONES * C.STONE_FEATURES + C.POTION_FEATURES * p
  is_dip = (a >= 0) & (q > 0) & (obs[base + 4] == 0) & (obs[potion + 1] == 0)
  colour = jnp.clip(jnp.round((obs[potion] + 1.0) * 3.0).astype(jnp.int32), 0, 5)
  code = feature_code(jax.lax.dynamic_slice(obs, (base,), (3,)))
  return is_dip, _NUM_CODES * colour + jnp.maximum(code, 0), s


def consistent(dips, indicators, obs, action, next_obs, start) -> jax.Array:
  """bool[H]: which hypotheses explain the step (obs, action) -> next_obs.

  Args:
    dips, indicators: `dip_table(hyp)` and `indicator_table(hyp)` (or the same columns of
      both, for a subset of hypotheses).
    obs, next_obs: float[39]; action: int; start: next_obs shows a new trial's fresh items.
  """
  is_dip, row, s = dip_of(obs, action)
  base = C.STONE_FEATURES * s
  seen = stone_code(jax.lax.dynamic_slice(next_obs, (base,), (3,)), next_obs[base + 3])
  dip_ok = dips[row].astype(jnp.int32) == seen
  return jnp.where(start, stones_consistent(indicators, next_obs), ~is_dip | dip_ok)


def _log_normalise(log_w):
  total = jax.nn.logsumexp(log_w)
  return log_w - total, total


@jax.jit  # Called on concrete arrays too (evaluation, tests): one program, not op by op.
def episode_nll(hyp: Hypotheses, obs, actions) -> tuple[jax.Array, jax.Array]:
  """NLL of each predicted step of one episode under the exact posterior predictive.

  Args:
    hyp: `hypotheses(params)` of the episode's level.
    obs: float[T + 1, 39] o_0..o_T; actions: int[T] a_0..a_{T-1} (T <= 200).

  Returns:
    nll: float32[T] nats (inf where the data are impossible under the level);
    log_posterior: float32[H] after o_T (normalised; -inf for ruled-out chemistries).
  """
  neg_inf = jnp.float32(-jnp.inf)
  dips, indicators = dip_table(hyp), indicator_table(hyp)
  log_w, _ = _log_normalise(jnp.where(stones_consistent(indicators, obs[0]), hyp.log_prior,
                                      neg_inf))
  t_next = jnp.arange(1, actions.shape[0] + 1)
  starts = (t_next % C.STEPS_PER_TRIAL == 0) & (t_next < C.EPISODE_LENGTH)

  def body(log_w, x):
    o, a, o_next, start = x
    ok = consistent(dips, indicators, o, a, o_next, start)
    log_w, log_evidence = _log_normalise(jnp.where(ok, log_w, neg_inf))
    nll = -log_evidence + jnp.where(start, FRESH_ITEMS_NATS, 0.0)
    return log_w, nll

  log_w, nll = jax.lax.scan(body, log_w, (obs[:-1], actions, obs[1:], starts))
  return nll, log_w


@jax.jit
def sequence_nll(hyp: Hypotheses, obs, actions) -> tuple[jax.Array, jax.Array]:
  """Batched `episode_nll` in the layout of `mbalchemy.model.sequence_nll`'s (obs, reward).

  Returns:
    obs_nll: float32[B, T, 39] with each step's NLL in stone 0's indicator entry (a chemistry
      dimension: `train.split_nll` then puts it under trial_start at trial starts and under
      chemistry elsewhere), zeros elsewhere; reward_nll: float32[B, T] zeros (rewards are
      determined by the observations).
  """
  nll, _ = jax.vmap(episode_nll, in_axes=(None, 0, 0))(hyp, obs, actions)
  obs_nll = jnp.zeros(nll.shape + (C.OBS_DIM,), jnp.float32).at[..., 3].set(nll)
  return obs_nll, jnp.zeros_like(nll)


def hypotheses_of(chem: chem_lib.Chemistry) -> Hypotheses:
  """The lookup tables of N given chemistries (batched over N), with a uniform prior.

  Traceable: what `hypotheses` computes on the host for a level's whole support, for any set
  of chemistries (e.g. draws from a learned posterior, `mbalchemy.search.models.particles`),
  so that `dip_table`, `indicator_table` and `consistent` apply to them unchanged.
  """
  rotation = jnp.asarray(chem.rotation, jnp.int32)
  n = rotation.shape[0]
  aligned = (jnp.asarray(chem.stone_signs, jnp.float32)[:, None, :]
             * jnp.asarray(C.VERTEX_COORDS, jnp.float32)[None])                   # [N, 8, 3]
  features = jnp.einsum("hij,hvj->hvi", jnp.asarray(chem_lib.INVERSE_ROTATIONS)[rotation],
                        aligned)                                                   # [N, 8, 3]
  codes = feature_code(features)                                                  # [N, 8]
  latent_of_code = jnp.full((n, _NUM_CODES), -1, jnp.int32).at[
      jnp.arange(n)[:, None], jnp.where(codes >= 0, codes, _NUM_CODES)].set(
          jnp.arange(8, dtype=jnp.int32)[None], mode="drop")
  colour = jax.vmap(alchemy.colour_of_latent_potion)(chem)                        # [N, 6]
  return Hypotheses(log_prior=jnp.full((n,), -jnp.log(n), jnp.float32),
                    latent_of_code=latent_of_code, code_of_latent=codes.astype(jnp.int32),
                    latent_of_colour=jnp.argsort(colour, axis=1).astype(jnp.int32),
                    edges=jnp.asarray(chem.edges, bool), chemistry=chem)


def chemistry_index(hyp: Hypotheses, chem: chem_lib.Chemistry) -> int:
  """Index of a concrete chemistry among `hyp` (ValueError if outside the level's support)."""
  fields = ("potion_perm", "potion_signs", "stone_signs", "rotation", "edges")
  same = np.ones(hyp.size, bool)
  for name in fields:
    a, b = np.asarray(getattr(hyp.chemistry, name)), np.asarray(getattr(chem, name))
    same &= (a == b[None]).reshape(hyp.size, -1).all(-1)
  found = np.flatnonzero(same)
  if found.size != 1:
    raise ValueError(f"chemistry {chem} is not in the level's support ({found.size} matches)")
  return int(found[0])
