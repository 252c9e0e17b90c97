"""The learned belief with the known rules: a planner whose root belief is the learned world
model's and whose tree is the exact model's (not in the paper; a decomposition of the learned
planner's gap to the exact-model planner).

The learned planner with belief particles (`SearchConfig.history_cut`, `certain_plan`) already
prices its leaves by the Alchemy rules applied to chemistries drawn from its belief head; what
the learned Transformer still does inside its tree is draw each expansion's outcomes (the
observation head) and carry the sampled history (the token step). This planner keeps the
learned part at the root only: after each real step, the learned adapter's root (its belief
head's N particles, cut by the real history) becomes the root of the exact model's tree
(`mbalchemy.search.models.posterior`): the same particles, each a hypothesis of the level,
whose rules draw the outcomes of every expansion and cut the particles at every node. So it is the Bayes-model planner with the exact posterior
replaced by the learned one; against the learned planner it measures what the learned
transitions cost, and against the Bayes-model planner what the learned belief costs.

Cost: one learned token step and one belief-head call per real step (the learned adapter's root
work, reused as it is), then an exact-model search (no Transformer in the tree). The token step
is not needed here (the belief head reads the outcome memory alone): a learned adapter that can
skip its KV history would save one Transformer step per real step, small beside the search.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from mbalchemy.agents import adapters
from mbalchemy.agents.base import Policy
from mbalchemy.agents.planner import ModelAdapter, batch_of_one, model_planner, only_of_batch
from mbalchemy.env.levels import EnvParams
from mbalchemy.model import bayes
from mbalchemy.model import belief as belief_lib
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search import protocol
from mbalchemy.search import values as values_lib
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.models import particles as particles_lib
from mbalchemy.search.models import posterior
from mbalchemy.search.search import search as run_search


class BeliefPlannerParams(NamedTuple):
  """The planner's params: the world model's (`{'params': ...}`) and the level's tables."""
  net: dict
  tables: posterior.BayesParams


def planner_params(net_params, env_params: EnvParams) -> BeliefPlannerParams:
  return BeliefPlannerParams(net=net_params, tables=posterior.bayes_params(env_params))


def hypothesis_index_table(env_params: EnvParams) -> np.ndarray:
  """int32[4, 8, 48, 109]: the index among `bayes.hypotheses(env_params)` of each chemistry's
  latent factor indices (`belief.Factors`), -1 off the level's support."""
  hyp = bayes.hypotheses(env_params)
  table = np.full(belief_lib.FACTOR_SIZES, -1, np.int32)
  factors = belief_lib.chemistry_factors(hyp.chemistry)
  table[tuple(np.asarray(f) for f in factors)] = np.arange(hyp.size, dtype=np.int32)
  return table


def exact_root(tables: posterior.BayesParams, index_of, particles: particles_lib.BeliefParticles,
               mask, support, obs, t) -> protocol.Root:
  """The exact model's root (a batch of one) holding the particles of one learned root.

  Args:
    tables: the level's `posterior.BayesParams`.
    index_of: `hypothesis_index_table` of the level.
    particles: the learned root's `BeliefParticles` (one search, unbatched).
    mask: uint32[N / 32], the particles it keeps (cut by the real history).
    support: int32[1], its support (distinct kept chemistries).
    obs: the real observation o_t (floats [39]); t: its step.

  Each kept particle is a slot of the exact model's root context, with its hypothesis and log
  weight 0 (each kept draw alike, as the learned planner's leaves draw them; a chemistry drawn
  n times weighs n); the others are empty slots (-inf). A
  root that keeps no particle of the level's support (a head trained on another level) keeps
  every drawn one that is on it.
  """
  index = jnp.asarray(index_of)[particles.factors]
  on_support = index >= 0
  kept = posterior.unpack_mask(mask) & on_support
  kept = jnp.where(jnp.any(kept), kept, on_support)
  index = jnp.maximum(index, 0)
  context = posterior.Particles(index=index, log_weight=jnp.where(kept, 0.0, -jnp.inf),
                                dips=tables.dips[:, index], indicators=tables.indicators[:, index])
  payload = posterior.BayesNode(obs=jnp.asarray(obs, jnp.float32), mask=posterior.pack_mask(kept))
  return protocol.Root(payload=batch_of_one(payload), step=jnp.reshape(t, (1,)).astype(jnp.int32),
                       context=batch_of_one(context), support=support)


def belief_adapter(net: WorldModel, env_params: EnvParams, search_config: SearchConfig,
                   distinct_only: bool = True, belief_particles: int = 1024) -> ModelAdapter:
  """The learned belief in the exact model's tree as a `ModelAdapter` (see `belief_planner`)."""
  if not belief_particles:
    raise ValueError("belief_planner: belief_particles=0; expected the particles per search "
                     "(e.g. 1024) that carry the learned belief to the exact model's tree.")
  if not search_config.history_cut:
    raise ValueError("belief_planner: search_config.history_cut=False; the exact model's tree "
                     "takes the kept particles as a posterior, so they must explain the real "
                     "history: expected True.")
  learned = adapters.learned_adapter(net, search_config, distinct_only, root_buckets=1,
                                     belief_particles=belief_particles)
  model = posterior.bayes_model(env_params, distinct_only,
                                values_lib.model_value_discount(search_config))
  index_of = hypothesis_index_table(env_params)

  def init(params, key, env_params_):
    return learned.init(params.net, key, env_params_)

  def observe(params, key, belief, prev_action, obs, reward, t, env_state):
    belief, root, key = learned.observe(params.net, key, belief, prev_action, obs, reward, t,
                                        env_state)
    return belief, exact_root(params.tables, index_of, only_of_batch(root.context.particles),
                              root.payload.mask[0], root.support, obs, t), key

  def search(params, key, root, tree, t, num_expansions):
    del t
    return run_search(params.tables, key, root, model, search_config, num_expansions, tree=tree)

  def certain_state(params, key, root, obs, t):
    first = jnp.argmax(posterior.unpack_mask(root.payload.mask[0]))
    return posterior.state_under(params.tables, root.context.index[0, first], key, obs, t)

  return ModelAdapter(name="belief_planner", model=model, init=init, observe=observe,
                      search=search, certain_state=certain_state)


@functools.lru_cache(maxsize=None)
def belief_planner(net: WorldModel, env_params: EnvParams, search_config: SearchConfig,
                   num_expansions: int = 100, distinct_only: bool = True,
                   belief_particles: int = 1024) -> Policy:
  """The tree-search agent with the learned world model's root belief and the exact model's
  tree (module docstring). Not privileged: it sees only the observations and its own actions.
  Cached: equal arguments give the same `Policy`.

  Args:
    net: a `WorldModel` whose belief head reads the memory alone (e.g. the checkpoint
      `artifacts/cpu_world_model_icl_belief`).
    env_params: the level's static `EnvParams` (must equal the rollout's).
    search_config: `SearchConfig` (static) with `history_cut=True` and the exact model's
      settings (`max_depth` None: the horizon bounds the tree).
    num_expansions: expansions per real step (static).
    distinct_only: search only `mbalchemy.env.actions.distinct_actions`.
    belief_particles: N, the learned root's particles, which become the tree's.

  Returns:
    A `Policy` named "belief_planner_{num_expansions}" whose params are `planner_params(world
    model params, env_params)`.
  """
  return model_planner(belief_adapter(net, env_params, search_config, distinct_only,
                                      belief_particles), search_config, num_expansions)
