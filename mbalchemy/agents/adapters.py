"""The three world models as `ModelAdapter`s of the planner, and their planners.

* `learned_planner`: the learned Transformer world model. Its `params` are the world-model
  parameters (pass them as `policy_params` to `rollout` / `evaluate_fixed` / `evaluate_random`;
  they are never closed over). The belief holds the KV cache of the real history (a
  `RootContext`, head-major, 200 tokens) and the last token's inputs. At step t the agent appends
  token t-1 = (o_{t-1}, r_{t-1}, a_{t-1}) (nothing at t = 0), then searches from the root
  (o_t, r_t) with the history's cache as root context: the cache grows by one token per real
  step and the search never recomputes it.
* `bayes_planner`: the exact Bayesian model (`mbalchemy.search.models.posterior`). Its `params`
  are the level's hypothesis tables (`search.models.bayes_params(env_params)`); the belief is the
  exact posterior of the real history, a mask over the level's hypotheses, cut by every real step.
* `oracle_planner`: privileged; searches with the true-chemistry model
  (`mbalchemy.search.models.true_chemistry_model`) from the true simulator state.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy import env as aenv
from mbalchemy.agents.base import Policy
from mbalchemy.agents.planner import ModelAdapter, batch_of_one, model_planner, only_of_batch
from mbalchemy.env import constants as C
from mbalchemy.env.levels import EnvParams
from mbalchemy.model import conditioning
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search import values as values_lib
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.models import learned
from mbalchemy.search.models import learned_belief
from mbalchemy.search.models import particles as particles_lib
from mbalchemy.search.models import posterior as bayes_lib
from mbalchemy.search.models import true_chemistry
from mbalchemy.search.search import search as run_search


# ---------------------------------------------------------------------------- learned model


@struct.dataclass
class LearnedBelief:
  """What the learned planner knows of the real history before step t.

  Attributes:
    history: the real history's KV cache, tokens 0..t-1 after `act` at step t.
    prev_obs: ids of o_{t-1} (zeros before the first step).
    prev_reward: id of r_{t-1}.
    memory: with a conditioning state (`conditioning.has_state`), the packed outcome memory
      after prev_obs (zeros before
      the first step), else None.
    seen_obs, seen_actions: with `SearchConfig.history_cut`, the real o_0..o_{t-1} (floats)
      and a_0..a_{t-2}, which cut the root's belief particles; else None.
  """
  history: learned.RootContext  # per layer [H, 200, Dh]; length [] int32
  prev_obs: chex.Array  # [39] int8
  prev_reward: chex.Array  # [] int8
  memory: chex.Array | None = None  # [WORDS] uint32
  seen_obs: chex.Array | None = None  # [201, 39] float32
  seen_actions: chex.Array | None = None  # [200] int32


def root_capacities(num_buckets: int, episode_length: int = C.EPISODE_LENGTH) -> tuple[int, ...]:
  """Root-context capacities of `learned_planner`'s buckets: ceil(i L / n), i = 1..n."""
  if not isinstance(num_buckets, int) or not 1 <= num_buckets <= episode_length:
    raise ValueError(f"root_buckets={num_buckets!r}; expected an int in 1..{episode_length}.")
  return tuple(-(-i * episode_length // num_buckets) for i in range(1, num_buckets + 1))


def _learned_leaf_values(net: WorldModel, search_config: SearchConfig) -> str | None:
  leaf_values = (search_config.leaf_value if search_config.leaf_value in ("learned", "revealed")
                 else None)
  head = {"learned": ("value", net.config.value_head),
          "revealed": ("belief", net.config.belief_head)}.get(leaf_values)
  if head is not None and not head[1]:
    raise ValueError(f"learned_planner: search_config.leaf_value={leaf_values!r} needs a world "
                     f"model with a {head[0]} head (ModelConfig.{head[0]}_head=True, the "
                     "cpu_icl_value preset); use 'zero' or 'cash_in' without one.")
  if head is not None and search_config.discount != net.config.value_discount:
    raise ValueError(f"learned_planner: search_config.discount={search_config.discount} but the "
                     f"{head[0]} head prices leaves at value_discount={net.config.value_discount}; "
                     "expected them equal.")
  return leaf_values


def _no_history_cut(planner: str, search_config: SearchConfig, why: str) -> None:
  if search_config.history_cut:
    raise ValueError(f"{planner}: search_config.history_cut=True cuts the learned root's belief "
                     f"particles; {why}: expected False.")


def learned_adapter(net: WorldModel, search_config: SearchConfig, distinct_only: bool = True,
                    root_buckets: int = 4, belief_particles: int = 0) -> ModelAdapter:
  """The learned world model `net` as a `ModelAdapter` (see `learned_planner`)."""
  leaf_values = _learned_leaf_values(net, search_config)
  if belief_particles and leaf_values != "revealed":
    raise ValueError(f"learned_planner: belief_particles={belief_particles} draws the chemistries "
                     "of revealed leaf values; expected search_config.leaf_value='revealed', got "
                     f"{search_config.leaf_value!r}.")
  if search_config.max_backup_support and not belief_particles:
    raise ValueError(f"learned_planner: search_config.max_backup_support="
                     f"{search_config.max_backup_support} reads the root's support, which the "
                     "learned model counts only among its belief particles; expected "
                     "belief_particles > 0 (e.g. --search.belief_particles=1024).")
  if search_config.history_cut and not belief_particles:
    raise ValueError("learned_planner: search_config.history_cut=True cuts the root's belief "
                     "particles by the real history; expected belief_particles > 0.")
  model = learned.learned_model(net, search_config.episode_length, distinct_only, leaf_values,
                                belief_particles)
  capacities = root_capacities(root_buckets)

  def init(params, key, env_params):
    del params, key, env_params
    seen = search_config.history_cut
    return LearnedBelief(history=learned.init_root_context(net, C.EPISODE_LENGTH),
                         prev_obs=jnp.zeros((enc.OBS_DIM,), jnp.int8),
                         prev_reward=jnp.int8(enc.ZERO_REWARD_ID),
                         memory=(jnp.zeros((memory_lib.WORDS,), jnp.uint32)
                                 if conditioning.has_state(net.config) else None),
                         seen_obs=(jnp.zeros((C.EPISODE_LENGTH + 1, C.OBS_DIM), jnp.float32)
                                   if seen else None),
                         seen_actions=(jnp.zeros((C.EPISODE_LENGTH,), jnp.int32)
                                       if seen else None))

  def observe(params, key, belief: LearnedBelief, prev_action, obs, reward, t, env_state):
    del env_state
    # Token t-1 (dropped at t = 0, where prev_* are placeholders).
    grown = learned.append_token(net, params, belief.history, belief.prev_obs,
                                 belief.prev_reward, prev_action, belief.memory)
    history = jax.tree.map(lambda new, old: jnp.where(t > 0, new, old), grown, belief.history)
    obs_ids = enc.encode_obs(obs)[0].astype(jnp.int8)
    reward_id = enc.encode_reward(reward)[0].astype(jnp.int8)
    memory = None
    if conditioning.has_state(net.config):  # The table after o_t (at t = 0: o_0's indicators only).
      memory = memory_lib.pack(memory_lib.update_ids(belief.memory, belief.prev_obs,
                                                     prev_action, obs_ids, t))
    root = learned.learned_root(batch_of_one(history), obs_ids[None], reward_id[None],
                                None if memory is None else memory[None])
    seen_obs, seen_actions = belief.seen_obs, belief.seen_actions
    if search_config.history_cut:
      seen_obs = seen_obs.at[t].set(jnp.asarray(obs, jnp.float32))
      seen_actions = seen_actions.at[jnp.maximum(t - 1, 0)].set(
          jnp.where(t > 0, prev_action, 0).astype(jnp.int32))
    if belief_particles:
      k_root, key = jax.random.split(key)
      # With the cut: only the particles that explain steps 0..t-1 (root.step = t).
      root = learned_belief.with_belief_particles(
          net, params, k_root, root, belief_particles,
          (seen_obs, seen_actions) if search_config.history_cut else None)
    return LearnedBelief(history=history, prev_obs=obs_ids, prev_reward=reward_id,
                         memory=memory, seen_obs=seen_obs, seen_actions=seen_actions), root, key

  def search(params, key, root, tree, t, num_expansions):
    del tree  # The learned planner does not continue trees.

    def plan(capacity, root):
      root = root._replace(context=learned.truncate_root(root.context, capacity))
      return run_search(params, key, root, model, search_config, num_expansions)

    if len(capacities) == 1:
      return plan(capacities[0], root)
    # The history holds t tokens: the first capacity >= t. `t` is the rollout's shared step
    # counter (unbatched), so the vmapped switch stays a real branch, not a select.
    bucket = jnp.sum(jnp.asarray(capacities) < t)
    return jax.lax.switch(bucket, [functools.partial(plan, c) for c in capacities], root)

  def certain_state(params, key, root, obs, t):
    del params
    return particles_lib.first_state(only_of_batch(root.context.particles),
                                     root.payload.mask[0], key, obs, t)

  return ModelAdapter(name="learned_planner", model=model, init=init, observe=observe,
                      search=search, certain_state=certain_state if belief_particles else None)


@functools.lru_cache(maxsize=None)
def learned_planner(net: WorldModel, search_config: SearchConfig = SearchConfig(
    max_depth=learned.DEFAULT_MAX_DEPTH), num_expansions: int = 100,
                    distinct_only: bool = True, root_buckets: int = 4,
                    belief_particles: int = 0) -> Policy:
  """The tree-search agent with the learned world model (paper §2.4).

  Cached: equal arguments give the same `Policy`, so rollouts compile once.

  Args:
    net: the (unbound) Transformer `WorldModel`; its parameters are the
      policy's `params`.
    search_config: `SearchConfig` (static; paper defaults, and a bounded
      `max_depth`: each expansion gathers D ancestor KVs).
    num_expansions: expansions per real step (static).
    distinct_only: search only `mbalchemy.env.actions.distinct_actions` (default;
      False searches all 40 actions, as the paper's Algorithm 1 is printed).
    root_buckets: n (static). Every expansion's attention reads the whole root
      context, so at step t the search runs on the history cut to the smallest
      of n capacities ceil(i * 200 / n) that holds its t tokens (one
      `lax.switch` branch per capacity, chosen by the step counter, which the
      rollout shares across episodes: a real branch, not a select). n = 4
      reads 125 of 200 slots on average; 1 reads all 200 at every step. The
      results do not depend on n (up to float rounding); compilation grows
      with n.
    belief_particles: N (static). With revealed leaf values, draw N chemistries per search from
      the belief head at the root and condition them in the tree
      (`mbalchemy.search.models.particles`) instead of running the head on every child; 0
      (the default) runs it on every child.

  Returns:
    A `Policy` named "learned_planner_{num_expansions}".
  """
  return model_planner(learned_adapter(net, search_config, distinct_only,
                                       root_buckets, belief_particles),
                       search_config, num_expansions)


# ---------------------------------------------------------------------------- exact Bayes model


@struct.dataclass
class BayesBelief:
  """What the Bayes planner knows of the real history before step t.

  Attributes:
    posterior: bool[H], the hypotheses that explain the real history up to o_{t-1}.
    prev_obs: o_{t-1} (zeros before the first step).
  """
  posterior: chex.Array  # [H] bool
  prev_obs: chex.Array  # [39] float32


def bayes_adapter(env_params: EnvParams, search_config: SearchConfig,
                  distinct_only: bool = True,
                  capacity: int = bayes_lib.DEFAULT_CAPACITY) -> ModelAdapter:
  """The exact Bayesian model as a `ModelAdapter` (see `bayes_planner`)."""
  _no_history_cut("bayes_planner", search_config, "its posterior is the exact one")
  model = bayes_lib.bayes_model(env_params, distinct_only,
                                values_lib.model_value_discount(search_config))

  def root_of(params, key, posterior, obs, t):
    return bayes_lib.bayes_root(params, key, posterior[None], obs[None], jnp.reshape(t, (1,)),
                                capacity)

  def init(params, key, env_params_):
    del key, env_params_
    return BayesBelief(posterior=jnp.ones(params.hypotheses.log_prior.shape, bool),
                       prev_obs=jnp.zeros((C.OBS_DIM,), jnp.float32))

  def observe(params, key, belief: BayesBelief, prev_action, obs, reward, t, env_state):
    del reward, env_state
    first = bayes_lib.prior_mask(params, obs)
    later = bayes_lib.update_mask(params, belief.posterior, belief.prev_obs, prev_action, obs, t)
    posterior = jnp.where(t > 0, later, belief.posterior & first)
    k_root, k_search = jax.random.split(key)
    return (BayesBelief(posterior=posterior, prev_obs=obs),
            root_of(params, k_root, posterior, obs, t), k_search)

  def template_root(params, key, env_params_):
    belief = init(params, key, env_params_)
    return root_of(params, key, belief.posterior, belief.prev_obs, jnp.int32(0))

  def reusable(belief: BayesBelief, root):
    del root  # A tree may be continued only if its particles were the whole posterior.
    return jnp.sum(belief.posterior) <= capacity

  def certain_state(params, key, root, obs, t):
    # Support 1 fits any capacity: the root's first particle is the one hypothesis left.
    return bayes_lib.state_under(params, root.context.index[0, 0], key, obs, t)

  return ModelAdapter(name="bayes_planner", model=model, init=init, observe=observe,
                      template_root=template_root, reusable=reusable,
                      certain_state=certain_state)


@functools.lru_cache(maxsize=None)
def bayes_planner(env_params: EnvParams, search_config: SearchConfig = SearchConfig(),
                  num_expansions: int = 100, distinct_only: bool = True,
                  capacity: int = bayes_lib.DEFAULT_CAPACITY,
                  reuse_subtree: bool = False) -> Policy:
  """The tree-search agent with the exact Bayesian model (posterior predictive).

  Not privileged: it sees only the observations and its own actions. Cached: equal arguments
  give the same `Policy`.

  Args:
    env_params: the level's static `EnvParams` (must equal the rollout's).
    search_config: `SearchConfig` (static).
    num_expansions: expansions per real step (static).
    distinct_only: search only `mbalchemy.env.actions.distinct_actions`.
    capacity: N, the particles of each search (`mbalchemy.search.models.posterior`).
    reuse_subtree: start each search from the subtree of the last one under the action
      played and the observation seen (`mbalchemy.search.reuse`), with its particles, when
      they were the whole posterior; the trees then hold 2 E expansions.

  Returns:
    A `Policy` named "bayes_planner_{num_expansions}" whose params are
    `search.models.bayes_params(env_params)`.
  """
  return model_planner(bayes_adapter(env_params, search_config, distinct_only, capacity),
                 search_config, num_expansions, reuse_subtree)


# ---------------------------------------------------------------------------- true chemistry


def true_chemistry_adapter(env_params: EnvParams, search_config: SearchConfig,
                           distinct_only: bool = True) -> ModelAdapter:
  """The true-chemistry model as a `ModelAdapter` (privileged; see `oracle_planner`)."""
  _no_history_cut("oracle_planner", search_config, "it knows the chemistry")
  model = true_chemistry.true_chemistry_model(env_params, distinct_only,
                                              values_lib.model_value_discount(search_config))

  def observe(params, key, belief, prev_action, obs, reward, t, env_state):
    del params, prev_action, obs, reward, t
    return belief, true_chemistry.true_chemistry_root(batch_of_one(env_state)), key

  def template_root(params, key, env_params_):
    del params
    return true_chemistry.true_chemistry_root(batch_of_one(aenv.reset(key, env_params_)[1]))

  def certain_state(params, key, root, obs, t):
    del params, key, obs, t  # The root is the true state.
    return only_of_batch(root.payload)

  return ModelAdapter(name="oracle_planner", model=model, init=lambda *_: (), observe=observe,
                      template_root=template_root, reusable=lambda belief, root: jnp.bool_(True),
                      certain_state=certain_state, privileged=True)


@functools.lru_cache(maxsize=None)
def oracle_planner(env_params: EnvParams, search_config: SearchConfig = SearchConfig(),
                   num_expansions: int = 100, distinct_only: bool = True,
                   reuse_subtree: bool = False) -> Policy:
  """The tree-search agent with the true-chemistry model: an upper bound.

  Privileged: reads the true simulator state. The true-chemistry model redraws the
  items of later trials at every sample, so it never sees the future.
  Cached: equal arguments give the same `Policy`.

  Args:
    env_params: the level's static `EnvParams` (must equal the rollout's).
    search_config: `SearchConfig` (static).
    num_expansions: expansions per real step (static).
    distinct_only: search only `mbalchemy.env.actions.distinct_actions` (default;
      False searches all 40 actions, as the paper's Algorithm 1 is printed).
    reuse_subtree: start each search from the subtree of the last one under the action
      played and the observation seen (`mbalchemy.search.reuse`); trees of 2 E expansions.

  Returns:
    A privileged `Policy` named "oracle_planner_{num_expansions}"; `params` unused.
  """
  return model_planner(true_chemistry_adapter(env_params, search_config, distinct_only),
                 search_config, num_expansions, reuse_subtree)
