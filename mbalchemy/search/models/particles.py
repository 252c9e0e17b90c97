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
mask (replacing it by one of the expansion's explained samples instead was measured and
retired on 2026-12-24, BUILD.md). Cost per expansion: K N integer compares, against the head's
K dense layers.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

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
  """
  factors: belief_lib.Factors
  dips: chex.Array
  indicators: chex.Array


def check_count(num: int) -> None:
  if not isinstance(num, int) or num < 32 or num % 32:
    raise ValueError(f"belief_particles={num!r}; expected a positive multiple of 32 (0: draw "
                     "from the belief head at every child).")


def draw(logits: belief_lib.Factors, key: chex.PRNGKey, num: int,
         frame: str = "latent") -> BeliefParticles:
  """`num` independent draws from the head's factored posterior (logits unbatched, in `frame`)."""
  check_count(num)
  return of_factors(jax.vmap(lambda k: belief_lib.in_frame(belief_lib.sample(logits, k), frame))(
      jax.random.split(key, num)))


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
  return jnp.sum(jax.lax.population_count(mask), dtype=jnp.int32)


def pick(mask: chex.Array, key: chex.PRNGKey) -> chex.Array:
  """int32 []: one particle drawn uniformly among the set bits of `mask` (which has one).

  With u uniform in [0, count), the particle is the first position whose running count of set
  bits exceeds u, i.e. the (floor(u) + 1)-th set bit (the last position if rounding makes
  u = count). Found word by word: the words whose running popcount stays <= u are passed
  whole, and only the word where it exceeds u is unpacked (32 bits, not N: an expansion
  picks one particle per child)."""
  words = mask.shape[0]
  per_word = jax.lax.population_count(mask).astype(jnp.int32)
  counts = jnp.cumsum(per_word)  # set bits in words 0..w
  u = jax.random.uniform(key) * counts[-1]
  passed = jnp.sum(counts <= u, dtype=jnp.int32)  # words wholly at or below u
  word = mask[jnp.minimum(passed, words - 1)]
  before = jnp.where(passed > 0, counts[jnp.maximum(passed - 1, 0)], 0)
  bits = posterior.unpack_mask(word[None]).astype(jnp.int32)  # [32]
  width = bits.shape[0]
  inner = jnp.sum(before + jnp.cumsum(bits) <= u, dtype=jnp.int32)
  index = jnp.where(passed < words, width * passed + inner, width * words)
  return jnp.minimum(index, width * words - 1)


def revealed_value(particles: BeliefParticles, mask: chex.Array, key: chex.PRNGKey,
                   obs: chex.Array, t, discount: float) -> chex.Array:
  """float32 []: the optimum of the rest of the trial from observation `obs` (floats [39]) at
  step t under one particle of `mask`."""
  k_pick, k_items = jax.random.split(key)
  chem = belief_lib.chemistry_of(jax.tree.map(lambda x: x[pick(mask, k_pick)],
                                              particles.factors))
  return optimum.trial_value(belief_lib.state_showing(chem, k_items, obs, t), discount)


def first_state(particles: BeliefParticles, mask: chex.Array, key: chex.PRNGKey,
                obs: chex.Array, t):
  """A simulator state that shows `obs` (floats [39]) at step t under the first particle of
  `mask` (one search): where the mask holds one chemistry, that chemistry's state
  (`SearchConfig.certain_plan`). `key` draws the later trials' items."""
  first = jnp.argmax(posterior.unpack_mask(mask))
  chem = belief_lib.chemistry_of(jax.tree.map(lambda x: x[first], particles.factors))
  return belief_lib.state_showing(chem, key, obs, t)
