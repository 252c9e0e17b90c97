"""Chemistry particles drawn from the learned belief head once per search, conditioned inside the
tree by the rules (the learned model's revealed leaf values; not in the paper).

`SearchConfig.leaf_value="revealed"` prices a child by the optimum of the rest of its trial
under one chemistry drawn from the posterior after the child's history. The learned model can
draw it from the belief head at every child (`mbalchemy.model.belief`), which runs the head's
first layer on each child's outcome memory: 44 % of a learned expansion. Here the head runs once
per search instead, at the root:

* root: N chemistries drawn from the head's posterior after the real history (the search's
  particles, with their dip and indicator tables, `mbalchemy.model.bayes.hypotheses_of`), and a
  bit mask of all N;
* expansion: each sampled child's mask is its parent's cut to the particles that explain the
  sampled step (`bayes.consistent`: inside a trial a dip's outcome is a function of the
  chemistry), and its value is the trial optimum under one particle of its mask.

What is learned: the real history reaches the particles only through the head (no particle is
checked against the real history); the rules only condition them on the tree's own
hypothetical steps, which the learned transition model drew. When the model draws a step that
no particle explains (the model and its belief head disagree), the child keeps its parent's
mask. Cost per expansion: K N integer compares, against the head's K dense layers.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import chemistry as chem_lib
from mbalchemy.env import optimum
from mbalchemy.model import bayes
from mbalchemy.model import belief as belief_lib
from mbalchemy.search import action_selection
from mbalchemy.search.models import posterior


class BeliefParticles(NamedTuple):
  """N chemistries of one search (a leading B axis when batched).

  Attributes:
    factors: the chemistries' indices in the latent frame (`belief.Factors`, int32[N] each).
    dips: int8[6 * 27, N], their columns of `bayes.dip_table`.
    indicators: int8[27, N], their columns of `bayes.indicator_table`.
    log_weights: None (each particle a mask keeps weighs the same: draws from the head's
      posterior restricted to the mask) or float32[N], the log importance weights
      log prior(c) - log q(c) of the draws (`SearchConfig.particle_weights="posterior"`):
      the particles a mask keeps, so weighted, are a draw from the level's prior restricted
      to the chemistries they hold, which is the exact posterior on them when the mask keeps
      only chemistries that explain the history.
  """
  factors: belief_lib.Factors
  dips: chex.Array
  indicators: chex.Array
  log_weights: chex.Array | None = None



def check_count(num: int) -> None:
  if not isinstance(num, int) or num < 32 or num % 32:
    raise ValueError(f"belief_particles={num!r}; expected a positive multiple of 32 (0: draw "
                     "from the belief head at every child).")


def draw(logits: belief_lib.Factors, key: chex.PRNGKey, num: int, frame: str = "latent",
         prior: belief_lib.Factors | None = None) -> BeliefParticles:
  """`num` independent draws from the head's factored posterior q (logits unbatched, in
  `frame`). With `prior` (`level_log_prior`), the particles also hold their log importance
  weights log prior - log q (`SearchConfig.particle_weights="posterior"`)."""
  check_count(num)
  drawn = jax.vmap(lambda k: belief_lib.sample(logits, k))(jax.random.split(key, num))
  particles = of_factors(belief_lib.in_frame(drawn, frame))
  if prior is None:
    return particles
  # q of each draw: the product of its four factors' probabilities under the head, in the
  # frame it drew them in (the frame map is a bijection of chemistries); the prior's factors
  # are in the latent frame.
  log_q = sum(jax.nn.log_softmax(l)[i] for l, i in zip(logits, drawn))
  log_p = sum(table[i] for table, i in zip(prior, particles.factors))
  return particles._replace(log_weights=log_p - log_q)


def level_log_prior(params) -> belief_lib.Factors:
  """The level's prior over chemistries (`chemistry.sample_chemistry`: four independent
  factors) as log-probability tables over the latent indices, -inf off its support (a draw
  there never weighs: the head of a model trained on another level may put mass on it)."""
  # The identity signs' index (host-side: this runs while a planner's init is traced).
  identity = int(np.flatnonzero((np.asarray(chem_lib.SIGN_VECTORS) == 1).all(-1))[0])
  def only(size, index):
    return np.where(np.arange(size) == index, 0.0, -np.inf)
  rotation = (np.full(len(chem_lib.ROTATIONS), -np.log(len(chem_lib.ROTATIONS)))
              if params.rotation else only(len(chem_lib.ROTATIONS), 0))
  stone_map = np.full(8, -np.log(8.0)) if params.randomize_maps else only(8, identity)
  # Potion map index 8 * rank(perm) + idx(signs): the identity permutation has rank 0.
  potion_map = np.full(48, -np.log(48.0)) if params.randomize_maps else only(48, identity)
  graph = (np.log(np.asarray(chem_lib.GRAPH_PRIOR, np.float64)) if params.random_graph
           else only(len(chem_lib.GRAPHS), chem_lib.FULL_GRAPH_INDEX))
  return belief_lib.Factors(*(jnp.asarray(t, jnp.float32)
                              for t in (rotation, stone_map, potion_map, graph)))


def of_factors(factors: belief_lib.Factors) -> BeliefParticles:
  """The particles that are the chemistries `factors` (latent frame, int32[N] each)."""
  hyp = bayes.hypotheses_of(belief_lib.chemistry_of(factors))
  return BeliefParticles(factors=factors, dips=bayes.dip_table(hyp),
                         indicators=bayes.indicator_table(hyp))


def distinct_count(particles: BeliefParticles, mask: chex.Array | None = None) -> chex.Array:
  """int32 []: how many different chemistries the N particles hold (1: the belief is certain),
  or, given a packed `mask`, the particles it keeps."""
  num = jax.tree.leaves(particles.factors)[0].shape[0]
  keep = jnp.ones((num,), bool) if mask is None else posterior.unpack_mask(mask)
  # The search's own merge of identical samples: one nonzero weight per distinct chemistry; a
  # particle left out gets a key of its own (a negative "reward"), so it merges with none.
  keys = jnp.where(keep, 0.0, -1.0 - jnp.arange(num, dtype=jnp.float32))
  weights = action_selection.merge_weights(particles.factors, keys)
  return jnp.sum((weights > 0) & keep, dtype=jnp.int32)


def all_mask(num: int) -> chex.Array:
  """uint32[num / 32]: every particle."""
  check_count(num)
  return jnp.full((num // 32,), 0xFFFFFFFF, jnp.uint32)


def condition(particles: BeliefParticles, mask: chex.Array, obs: chex.Array, action,
              next_obs: chex.Array, t_next) -> chex.Array:
  """uint32[N / 32]: `mask` cut to the particles that explain obs -(action)-> next_obs (floats
  [39]) at step t_next; `mask` itself if none of them does."""
  ok = bayes.consistent(particles.dips, particles.indicators, obs, action, next_obs,
                        posterior.new_trial(t_next))
  cut = mask & posterior.pack_mask(ok)
  return jnp.where(jnp.any(cut != 0), cut, mask)


def condition_on_history(particles: BeliefParticles, mask: chex.Array, obs: chex.Array,
                         actions: chex.Array, length) -> chex.Array:
  """uint32[N / 32]: `mask` cut, step after step, by the first `length` transitions of a
  history (obs floats [T + 1, 39], actions int [T]): `condition` at each step t < length, so
  the particles left are those whose chemistry explains every dip and every trial start seen
  (a step that none explains keeps the mask it had)."""
  def body(t, m):
    return condition(particles, m, obs[t], actions[t], obs[t + 1], t + 1)
  # `length` steps, not T: a traced bound is a while loop (under vmap it runs to the batch's
  # longest history and keeps each shorter one's mask), whose carry is the N / 32-word mask.
  return jax.lax.fori_loop(0, jnp.minimum(length, actions.shape[0]), body, mask)


def mask_count(mask: chex.Array) -> chex.Array:
  """int32 []: the particles set in a packed mask."""
  return jnp.sum(posterior.unpack_mask(mask), dtype=jnp.int32)


def pick(mask: chex.Array, key: chex.PRNGKey, log_weights: chex.Array | None = None) -> chex.Array:
  """int32 []: one particle drawn among the set bits of `mask` (which has one): uniformly, or
  with probability proportional to exp(log_weights) (float32[N])."""
  keep = posterior.unpack_mask(mask)
  if log_weights is None:
    counts = jnp.cumsum(keep.astype(jnp.int32))
  else:  # The kept weights relative to the largest kept one: no overflow, and one is 1
    # (uniform if every kept one weighs nothing, off the level's support).
    top = jnp.max(jnp.where(keep, log_weights, -jnp.inf))
    weights = jnp.where(keep, jnp.exp(log_weights - top), 0.0)
    counts = jnp.cumsum(jnp.where(top > -jnp.inf, weights, keep.astype(jnp.float32)))
  u = jax.random.uniform(key) * counts[-1]
  return jnp.minimum(jnp.searchsorted(counts, u, side="right"), counts.shape[0] - 1)


def revealed_value(particles: BeliefParticles, mask: chex.Array, key: chex.PRNGKey,
                   obs: chex.Array, t, discount: float) -> chex.Array:
  """float32 []: the optimum of the rest of the trial from observation `obs` (floats [39]) at
  step t under one particle of `mask` (`pick`, by the particles' weights if they have them)."""
  k_pick, k_items = jax.random.split(key)
  chosen = pick(mask, k_pick, particles.log_weights)
  chem = belief_lib.chemistry_of(jax.tree.map(lambda x: x[chosen], particles.factors))
  return optimum.trial_value(belief_lib.state_showing(chem, k_items, obs, t), discount)


def first_state(particles: BeliefParticles, mask: chex.Array, key: chex.PRNGKey,
                obs: chex.Array, t):
  """A simulator state that shows `obs` (floats [39]) at step t under the first particle of
  `mask` (one search): where the mask holds one chemistry, that chemistry's state
  (`SearchConfig.certain_plan`). `key` draws the later trials' items."""
  first = jnp.argmax(posterior.unpack_mask(mask))
  chem = belief_lib.chemistry_of(jax.tree.map(lambda x: x[first], particles.factors))
  return belief_lib.state_showing(chem, key, obs, t)
