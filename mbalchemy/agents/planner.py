"""Planning agents: the stochastic tree search (paper Algorithm 1) as `Policy`s.

* `learned_planner`: searches with the learned Transformer world model. Its
  `params` are the world-model parameters (pass them as `policy_params` to
  `rollout` / `evaluate_fixed` / `evaluate_random`; they are never closed over).
  The agent state holds the KV cache of the real history (a `RootContext`,
  head-major, 200 tokens) and the last token's inputs. At step t the agent
  appends token t-1 = (o_{t-1}, r_{t-1}, a_{t-1}) (nothing at t = 0), then
  searches from the root (o_t, r_t) with the history's cache as root context:
  the cache grows by one token per real step and the search never recomputes it.
* `bayes_planner`: searches with the exact Bayesian model
  (`mbalchemy.search.models.posterior`). Its `params` are the level's hypothesis tables
  (`search.models.bayes_params(env_params)`); the agent state holds the exact posterior of the real
  history, a mask over the level's hypotheses, cut by every real step.
* `oracle_planner`: privileged; searches with the true-chemistry model
  (`mbalchemy.search.models.true_chemistry_model`) from the true simulator state.

Batching. The rollout vmaps `act` over the B episodes; `act` runs `search` on
a batch of one, so the vmapped act is a batch of B searches exactly as
`search` itself vmaps one search over B roots: one model call per expansion
for all B x K samples, inside one `fori_loop` over expansions (verified on the
jaxpr in `tests/test_agents_planner.py`).

Use: `agents.evaluate_fixed(learned_planner(net, config, 100), key, env_params,
es.chemistry, es.items, policy_params=params)` returns per-episode and
per-trial returns.
"""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy import env as aenv
from mbalchemy.agents.base import Policy
from mbalchemy.env import constants as C
from mbalchemy.env.levels import EnvParams
from mbalchemy.model import encoding as enc
from mbalchemy.model import memory as memory_lib
from mbalchemy.model.world_model import WorldModel
from mbalchemy.search import reuse as reuse_lib
from mbalchemy.search import values as values_lib
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.models import learned
from mbalchemy.search.models import posterior as bayes_lib
from mbalchemy.search.models import true_chemistry
from mbalchemy.search.search import init_trees
from mbalchemy.search.search import search as run_search
from mbalchemy.search.tree import Tree


@struct.dataclass
class PlannerState:
  """Agent state of `learned_planner` (one episode; the rollout adds [B]).

  Attributes:
    history: the real history's KV cache, tokens 0..t-1 after `act` at step t.
    prev_obs: ids of o_{t-1} (zeros before the first step).
    prev_reward: id of r_{t-1}.
    prev_action: a_{t-1}.
    memory: with `outcome_memory`, the packed outcome memory after prev_obs (zeros before
      the first step), else None.
  """
  history: learned.RootContext  # per layer [H, 200, Dh]; length [] int32
  prev_obs: chex.Array  # [39] int8
  prev_reward: chex.Array  # [] int8
  prev_action: chex.Array  # [] int32
  memory: chex.Array | None = None  # [WORDS] uint32


def _check(search_config, num_expansions, who):
  if not isinstance(search_config, SearchConfig):
    raise TypeError(f"{who}: search_config is a {type(search_config).__name__}; "
                    "expected a SearchConfig.")
  if not isinstance(num_expansions, int) or num_expansions < 1:
    raise ValueError(f"{who}: num_expansions={num_expansions!r}; expected an int >= 1.")
  if search_config.episode_length != C.EPISODE_LENGTH:
    raise ValueError(f"{who}: search_config.episode_length={search_config.episode_length}; "
                     f"expected the episode length {C.EPISODE_LENGTH}.")


def root_capacities(num_buckets: int, episode_length: int = C.EPISODE_LENGTH) -> tuple[int, ...]:
  """Root-context capacities of `learned_planner`'s buckets: ceil(i L / n), i = 1..n."""
  if not isinstance(num_buckets, int) or not 1 <= num_buckets <= episode_length:
    raise ValueError(f"root_buckets={num_buckets!r}; expected an int in 1..{episode_length}.")
  return tuple(-(-i * episode_length // num_buckets) for i in range(1, num_buckets + 1))


@functools.lru_cache(maxsize=None)
def learned_planner(net: WorldModel, search_config: SearchConfig = SearchConfig(
    max_depth=learned.DEFAULT_MAX_DEPTH), num_expansions: int = 100,
                    distinct_only: bool = True, root_buckets: int = 4) -> Policy:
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

  Returns:
    A `Policy` named "learned_planner_{num_expansions}".
  """
  _check(search_config, num_expansions, "learned_planner")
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
  model = learned.learned_model(net, search_config.episode_length, distinct_only, leaf_values)
  capacities = root_capacities(root_buckets)

  def init(params, key, env_params):
    del params, key, env_params
    return PlannerState(history=learned.init_root_context(net, C.EPISODE_LENGTH),
                        prev_obs=jnp.zeros((enc.OBS_DIM,), jnp.int8),
                        prev_reward=jnp.int8(enc.ZERO_REWARD_ID),
                        prev_action=jnp.int32(0),
                        memory=(jnp.zeros((memory_lib.WORDS,), jnp.uint32)
                                if net.config.outcome_memory else None))

  def act(params, key, state: PlannerState, obs, reward, t, env_state, env_params):
    del env_state, env_params
    # Token t-1 (dropped at t = 0, where prev_* are placeholders).
    grown = learned.append_token(net, params, state.history, state.prev_obs,
                                 state.prev_reward, state.prev_action, state.memory)
    history = jax.tree.map(lambda new, old: jnp.where(t > 0, new, old), grown, state.history)
    obs_ids = enc.encode_obs(obs)[0].astype(jnp.int8)
    reward_id = enc.encode_reward(reward)[0].astype(jnp.int8)
    memory = None
    if net.config.outcome_memory:  # The table after o_t (at t = 0: o_0's indicators only).
      memory = memory_lib.pack(memory_lib.update_ids(state.memory, state.prev_obs,
                                                     state.prev_action, obs_ids, t))

    def plan(capacity, history):
      context = learned.truncate_root(jax.tree.map(lambda x: x[None], history), capacity)
      root = learned.learned_root(context, obs_ids[None], reward_id[None],
                                  None if memory is None else memory[None])
      return run_search(params, key, root, model, search_config, num_expansions).action[0]

    if len(capacities) == 1:
      action = plan(capacities[0], history)
    else:  # The history holds t tokens: the first capacity >= t.
      bucket = jnp.sum(jnp.asarray(capacities) < t)
      action = jax.lax.switch(bucket, [functools.partial(plan, c) for c in capacities], history)
    return action, PlannerState(history=history, prev_obs=obs_ids, prev_reward=reward_id,
                                prev_action=action, memory=memory)

  return Policy(name=f"learned_planner_{num_expansions}", init=init, act=act)


@struct.dataclass
class BayesPlannerState:
  """Agent state of `bayes_planner` (one episode; the rollout adds [B]).

  Attributes:
    posterior: bool[H], the hypotheses that explain the real history up to o_{t-1}.
    prev_obs: o_{t-1} (zeros before the first step).
    prev_action: a_{t-1}.
  """
  posterior: chex.Array  # [H] bool
  prev_obs: chex.Array  # [39] float32
  prev_action: chex.Array  # [] int32
  tree: Tree | None = None  # With reuse_subtree: the last search's tree (capacity 2 E).
  particles: bayes_lib.Particles | None = None  # ... and the particles it used,
  exact: chex.Array | None = None  # ... and whether they were the whole posterior.


def _capacity_check(reuse_subtree, search_config, who):
  if reuse_subtree and search_config.root_selection == "gumbel":
    raise ValueError(f"{who}: reuse_subtree and root_selection='gumbel' do not combine.")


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
  _check(search_config, num_expansions, "bayes_planner")
  _capacity_check(reuse_subtree, search_config, "bayes_planner")
  model = bayes_lib.bayes_model(env_params, distinct_only,
                                   values_lib.model_value_discount(search_config))

  def fresh_root(params, key, posterior, obs, t):
    return bayes_lib.bayes_root(params, key, posterior[None], obs[None], jnp.reshape(t, (1,)),
                                   capacity)

  def init(params, key, env_params_):
    del env_params_
    posterior = jnp.ones(params.hypotheses.log_prior.shape, bool)
    state = BayesPlannerState(posterior=posterior, prev_obs=jnp.zeros((C.OBS_DIM,), jnp.float32),
                              prev_action=jnp.int32(0))
    if not reuse_subtree:
      return state
    root = fresh_root(params, key, posterior, state.prev_obs, jnp.int32(0))
    tree = init_trees(params, root, model, search_config, 2 * num_expansions)
    return state.replace(tree=jax.tree.map(lambda x: x[0], tree),
                         particles=jax.tree.map(lambda x: x[0], root.context),
                         exact=jnp.bool_(False))

  def act(params, key, state: BayesPlannerState, obs, reward, t, env_state, env_params_):
    del reward, env_state, env_params_
    first = bayes_lib.prior_mask(params, obs)
    later = bayes_lib.update_mask(params, state.posterior, state.prev_obs, state.prev_action,
                                    obs, t)
    posterior = jnp.where(t > 0, later, state.posterior & first)
    k_root, k_search = jax.random.split(key)
    root = fresh_root(params, k_root, posterior, obs, t)
    if not reuse_subtree:
      action = run_search(params, k_search, root, model, search_config, num_expansions).action[0]
      return action, BayesPlannerState(posterior=posterior, prev_obs=obs, prev_action=action)
    fresh = jax.tree.map(lambda x: x[0],
                         init_trees(params, root, model, search_config, 2 * num_expansions))
    tree, reused = reuse_lib.next_tree(state.tree, state.prev_action, obs, model.observation,
                                       fresh, num_expansions, (t > 0) & state.exact)
    particles = jax.tree.map(lambda old, new: jnp.where(reused, old, new[0]), state.particles,
                             root.context)
    root = root._replace(context=jax.tree.map(lambda x: x[None], particles))
    out = run_search(params, k_search, root, model, search_config, num_expansions,
                     tree=jax.tree.map(lambda x: x[None], tree))
    exact = jnp.where(reused, state.exact, jnp.sum(posterior) <= capacity)
    action = out.action[0]
    return action, BayesPlannerState(posterior=posterior, prev_obs=obs, prev_action=action,
                                     tree=jax.tree.map(lambda x: x[0], out.tree),
                                     particles=particles, exact=exact)

  suffix = "_reuse" if reuse_subtree else ""
  return Policy(name=f"bayes_planner_{num_expansions}{suffix}", init=init, act=act)


@struct.dataclass
class OraclePlannerState:
  """Agent state of `oracle_planner` with `reuse_subtree` (one episode)."""
  tree: Tree  # The last search's tree (capacity 2 E).
  prev_action: chex.Array  # [] int32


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
  _check(search_config, num_expansions, "oracle_planner")
  _capacity_check(reuse_subtree, search_config, "oracle_planner")
  model = true_chemistry.true_chemistry_model(env_params, distinct_only,
                              values_lib.model_value_discount(search_config))

  def init(params, key, env_params_):
    del params
    if not reuse_subtree:
      return ()
    _, state = aenv.reset(key, env_params_)
    tree = init_trees((), true_chemistry.true_chemistry_root(jax.tree.map(lambda x: x[None], state)), model,
                      search_config, 2 * num_expansions)
    return OraclePlannerState(tree=jax.tree.map(lambda x: x[0], tree), prev_action=jnp.int32(0))

  def act(params, key, agent_state, obs, reward, t, env_state, env_params_):
    del params, reward, env_params_
    root = true_chemistry.true_chemistry_root(jax.tree.map(lambda x: x[None], env_state))
    if not reuse_subtree:
      out = run_search((), key, root, model, search_config, num_expansions)
      return out.action[0], agent_state
    fresh = jax.tree.map(lambda x: x[0], init_trees((), root, model, search_config,
                                                     2 * num_expansions))
    tree, _ = reuse_lib.next_tree(agent_state.tree, agent_state.prev_action, obs,
                                  model.observation, fresh, num_expansions, t > 0)
    out = run_search((), key, root, model, search_config, num_expansions,
                     tree=jax.tree.map(lambda x: x[None], tree))
    action = out.action[0]
    return action, OraclePlannerState(tree=jax.tree.map(lambda x: x[0], out.tree),
                                      prev_action=action)

  suffix = "_reuse" if reuse_subtree else ""
  return Policy(name=f"oracle_planner_{num_expansions}{suffix}", init=init, act=act,
                privileged=True)
