"""The exact Bayesian model as a `SearchModel`: plan with the posterior predictive.

The paper's learned model was 0.02 nats/step above the exact Bayesian floor, so planning with the
posterior predictive of `mbalchemy.model.bayes` is planning with a paper-quality world model,
without training one. Inside a trial the dynamics are deterministic given the chemistry, so the
posterior at any history is the prior restricted to the chemistries that explain it.

Particles. A search starts from the exact posterior of the real history (a mask over the level's
H hypotheses, 41,856 by default, kept by the agent). Its support becomes the search's *particles*,
N slots of hypothesis indices with their weights (the root context):

* support size <= N: every consistent hypothesis with its prior weight; the search then uses the
  exact posterior predictive;
* larger (early in trial 1, before any dip): N systematic draws from the posterior with equal
  weights, a Monte Carlo approximation of it.

A decision node carries its observation and a bit mask over the N particles: those that explain
the path from the root (N / 32 words, 256 bytes at N = 2,048). An expansion at (node, action)
draws K particles in proportion to their weights among the node's mask, rebuilds a simulator
state from the node's observation under each (`state_under`: latent stones and potions of the
perceived ones, fresh items for later trials), steps the simulator, and gives each child the
parent's mask cut to the particles that explain the sampled step (`bayes.consistent` on the
particles' columns of the dip and indicator tables). A child's mask always holds the particle
that produced it, so no node is ever left without a posterior.

Cost: an expansion is O(K N) integer compares plus K simulator steps, independent of the tree.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mbalchemy import env as aenv
from mbalchemy.env import constants as C
from mbalchemy.env import optimum
from mbalchemy.env.alchemy import split_observation
from mbalchemy.model import bayes
from mbalchemy.search import protocol
from mbalchemy.search.models import alchemy

DEFAULT_CAPACITY = 2048
_WORD = 32


class BayesParams(NamedTuple):
  """The level's hypotheses and their lookup tables (`search` params, shared by the batch)."""
  hypotheses: bayes.Hypotheses
  dips: chex.Array        # int8[6 * 27, H]: `bayes.dip_table`.
  indicators: chex.Array  # int8[27, H]: `bayes.indicator_table`.


def bayes_params(env_params: aenv.EnvParams) -> BayesParams:
  """The hypotheses of `env_params`' level with their tables."""
  hyp = bayes.hypotheses(env_params)
  return BayesParams(hypotheses=hyp, dips=bayes.dip_table(hyp),
                     indicators=bayes.indicator_table(hyp))


class Particles(NamedTuple):
  """Root context: the N particles of one search (slot n is hypothesis `index[n]`)."""
  index: chex.Array       # int32[N]
  log_weight: chex.Array  # float32[N]; -inf for empty slots.
  dips: chex.Array        # int8[6 * 27, N]: the particles' columns of `BayesParams.dips`.
  indicators: chex.Array  # int8[27, N]


class BayesNode(NamedTuple):
  """Decision payload: the node's observation and the particles that explain its path."""
  obs: chex.Array   # float32[39]
  mask: chex.Array  # uint32[N / 32]


def pack_mask(bits: chex.Array) -> chex.Array:
  """uint32[N / 32] of bool[N] (bit i of word w is entry 32 w + i)."""
  chex.assert_rank(bits, 1)
  words = bits.reshape(-1, _WORD).astype(jnp.uint32)
  return jnp.sum(words << jnp.arange(_WORD, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


def unpack_mask(words: chex.Array) -> chex.Array:
  """bool[32 W] of uint32[W]; inverse of `pack_mask`."""
  bits = (words[:, None] >> jnp.arange(_WORD, dtype=jnp.uint32)) & 1
  return bits.reshape(-1).astype(bool)


def _check_capacity(capacity):
  if not isinstance(capacity, int) or capacity < _WORD or capacity % _WORD:
    raise ValueError(f"capacity={capacity!r}; expected a positive multiple of {_WORD}.")


def prior_mask(params: BayesParams, obs0: chex.Array) -> chex.Array:
  """bool[H]: the hypotheses that explain the episode's first observation."""
  return bayes.stones_consistent(params.indicators, obs0)


def new_trial(t_next) -> chex.Array:
  """bool []: the observation at step t_next shows a new trial's fresh items."""
  return (t_next % C.STEPS_PER_TRIAL == 0) & (t_next < C.EPISODE_LENGTH)


def update_mask(params: BayesParams, mask, obs, action, next_obs, t_next) -> chex.Array:
  """bool[H]: `mask` cut to the hypotheses that explain obs -(action)-> next_obs at step t_next."""
  return mask & bayes.consistent(params.dips, params.indicators, obs, action, next_obs,
                                 new_trial(t_next))


def particles(params: BayesParams, key: chex.PRNGKey, mask: chex.Array,
              capacity: int = DEFAULT_CAPACITY) -> Particles:
  """The N = `capacity` particles of a posterior `mask` (bool[H], one search).

  The whole support with its prior weights when it fits, else N systematic draws from the
  posterior with equal weights (see the module docstring).
  """
  _check_capacity(capacity)
  log_prior = params.hypotheses.log_prior
  count = jnp.sum(mask)
  (support,) = jnp.nonzero(mask, size=capacity, fill_value=0)
  filled = jnp.arange(capacity) < count
  probs = jax.nn.softmax(jnp.where(mask, log_prior, -jnp.inf))
  cdf = jnp.cumsum(probs)
  u = (jnp.arange(capacity) + jax.random.uniform(key)) / capacity * cdf[-1]
  drawn = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), mask.shape[0] - 1)
  fits = count <= capacity
  index = jnp.where(fits, support, drawn).astype(jnp.int32)
  log_weight = jnp.where(fits, jnp.where(filled, log_prior[index], -jnp.inf), 0.0)
  return Particles(index=index, log_weight=log_weight.astype(jnp.float32),
                   dips=params.dips[:, index], indicators=params.indicators[:, index])


def bayes_root(params: BayesParams, key: chex.PRNGKey, masks: chex.Array, obs: chex.Array,
               steps: chex.Array, capacity: int = DEFAULT_CAPACITY) -> protocol.Root:
  """`Root` of B searches from posterior masks bool[B, H], observations [B, 39], steps [B]."""
  keys = jax.random.split(key, masks.shape[0])
  context = jax.vmap(lambda k, m: particles(params, k, m, capacity))(keys, masks)
  filled = jnp.isfinite(context.log_weight)
  payload = BayesNode(obs=jnp.asarray(obs, jnp.float32), mask=jax.vmap(pack_mask)(filled))
  return protocol.Root(payload=payload, step=jnp.asarray(steps, jnp.int32), context=context,
                       support=jnp.sum(masks, axis=-1, dtype=jnp.int32))


def state_under(params: BayesParams, h: chex.Array, key: chex.PRNGKey, obs: chex.Array,
                t: chex.Array) -> aenv.EnvState:
  """A simulator state that shows `obs` at step t if the chemistry is hypothesis `h`.

  The present stones and potions get the latent values that hypothesis h gives to their
  perceived features and colours; the items of later trials are fresh draws from the prior.
  """
  hyp = params.hypotheses
  obs = jnp.asarray(obs, jnp.float32)
  chem = jax.tree.map(lambda x: x[h], hyp.chemistry)
  stones, potions = split_observation(obs)
  latent_stones = jnp.maximum(hyp.latent_of_code[h][jnp.maximum(bayes.feature_code(
      stones[:, :3]), 0)], 0)
  colours = jnp.clip(jnp.round((potions[:, 0] + 1.0) * 3.0).astype(jnp.int32), 0, 5)
  latent_potions = hyp.latent_of_colour[h][colours]
  items = aenv.sample_items(key, None)
  trial = jnp.minimum(t // C.STEPS_PER_TRIAL, C.NUM_TRIALS - 1)
  items = items.replace(potions=items.potions.at[trial].set(latent_potions),
                        stones=items.stones.at[trial].set(latent_stones))
  return aenv.EnvState(chemistry=chem, items=items, stones=latent_stones,
                       stone_exists=stones[:, 4] == 0, potion_exists=potions[:, 1] == 0,
                       t=jnp.asarray(t, jnp.int32))


def particle_probs(context: Particles, mask: chex.Array) -> chex.Array:
  """float32[N]: the posterior over a node's particles (packed `mask`), normalised."""
  return jax.nn.softmax(jnp.where(unpack_mask(mask), context.log_weight, -jnp.inf))


def draw_particles(context: Particles, mask: chex.Array, key: chex.PRNGKey,
                   shape: tuple[int, ...] = ()) -> chex.Array:
  """int32[*shape]: slots of particles drawn from the posterior of a node (packed `mask`)."""
  cdf = jnp.cumsum(particle_probs(context, mask))
  u = jax.random.uniform(key, shape) * cdf[-1]
  return jnp.minimum(jnp.searchsorted(cdf, u, side="right"), cdf.shape[0] - 1)


@functools.lru_cache(maxsize=None)
def bayes_model(env_params: aenv.EnvParams, distinct_only: bool = True,
                value_discount: float | None = None) -> protocol.SearchModel:
  """A `SearchModel` that samples the exact posterior predictive (particles as above).

  Cached: equal arguments give the same object, so jitted searches are reused. Pass
  `bayes_params(env_params)` as the search's `params` and `bayes_root` as its root.

  Args:
    env_params: the level's static `EnvParams`.
    distinct_only: restrict the search to `mbalchemy.env.actions.distinct_actions`.
    value_discount: if given, each expansion also gives each child's value: the optimum of
      the rest of its trial (`mbalchemy.env.optimum.trial_value`, at this discount) under the
      particle that produced it, a one-draw estimate of the value of perfect information,
      for `SearchConfig.leaf_value="revealed"`.
  """
  def expand(params: BayesParams, key, context: Particles, node: protocol.NodeView, action,
             num_samples: int) -> protocol.Expansion:
    obs = node.payload.obs
    k_pick, k_items = jax.random.split(key)
    slot = draw_particles(context, node.payload.mask, k_pick, (num_samples,))
    start = new_trial(node.step + 1)

    def sample(n, k):
      state = state_under(params, context.index[n], k, obs, node.step)
      next_obs, next_state, reward, done, _ = aenv.step(k, state, action, env_params)
      ok = bayes.consistent(context.dips, context.indicators, obs, action, next_obs, start)
      mask = node.payload.mask & pack_mask(ok)
      if value_discount is None:
        value = jnp.float32(0)
      else:
        value = optimum.trial_value(next_state, value_discount)
      return next_obs, reward, done, mask, value

    next_obs, rewards, done, masks, values = jax.vmap(sample)(
        slot, jax.random.split(k_items, num_samples))
    return protocol.Expansion(child_payloads=BayesNode(obs=next_obs, mask=masks),
                              rewards=rewards.astype(jnp.float32), chance_payload=(),
                              merge_keys=next_obs, terminal=done,
                              values=None if value_discount is None else values)

  return alchemy.search_model(expand, protocol.no_chance_payload, lambda node: node.obs,
                              distinct_only, env_params.num_actions)
