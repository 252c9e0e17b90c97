"""One planning agent over a model adapter: the stochastic tree search (paper Algorithm 1) as a
`Policy`.

A planner is the same loop whatever the model: at real step t, update what the agent knows of the
real history with o_t (the adapter's *belief*), search from the root that belief gives, play the
search's action. With `reuse_subtree`, the search continues the subtree of the last search under
the action played and the observation seen (`mbalchemy.search.reuse`), in trees of 2 E
expansions. The three models differ only in their `ModelAdapter` (`mbalchemy.agents.adapters`):

* the learned Transformer world model (`learned_planner`): the belief is the KV cache of the real
  history; its `params` are the world-model parameters;
* the exact Bayesian model (`bayes_planner`): the belief is the exact posterior, a mask over the
  level's hypotheses; its `params` are the hypothesis tables;
* the true-chemistry model (`oracle_planner`): privileged, the root is the true simulator state.

Batching. The rollout vmaps `act` over the B episodes; `act` runs `search` on a batch of one, so
the vmapped act is a batch of B searches exactly as `search` itself vmaps one search over B
roots: one model call per expansion for all B x K samples, inside one `fori_loop` over
expansions (verified on the jaxpr in `tests/test_agents_planner.py`). With
`SearchConfig.certain_plan` the planner also has a batched step (`Policy.act_batch`, which the
rollout then calls): the roots whose belief holds one chemistry play its plan, the roots with one
legal action (`forced_actions`: every stone used, so only the no-op is distinct) play it, and
only the others' searches run, gathered into a smaller static sub-batch (`search_sizes`); it
plays what the vmapped `act` plays.

Use: `agents.evaluate_fixed(learned_planner(net, config, 100), key, env_params, es.chemistry,
es.items, policy_params=params)` returns per-episode and per-trial returns.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from mbalchemy.agents.base import Policy
from mbalchemy.env import constants as C
from mbalchemy.env import plans
from mbalchemy.search import protocol
from mbalchemy.search import reuse as reuse_lib
from mbalchemy.search.config import SearchConfig
from mbalchemy.search.search import SearchOutput
from mbalchemy.search.search import init_trees
from mbalchemy.search.search import legal_mask
from mbalchemy.search.search import search as run_search
from mbalchemy.search.tree import Tree


class ModelAdapter(NamedTuple):
  """What a planner needs of one world model (pure, unbatched functions; roots have B = 1).

  Attributes:
    name: the policy's name stem, e.g. "bayes_planner".
    model: the `SearchModel`.
    init: `(params, key, env_params) -> belief`, the belief before the first observation.
    observe: `(params, key, belief, prev_action, obs, reward, t, env_state) -> (belief, root,
      search_key)`: the belief after o_t (a_{t-1} = `prev_action`, ignored at t = 0), the root of
      the search from it, and the key the search draws from.
    search: optional `(params, key, root, tree, t, num_expansions) -> SearchOutput`; None:
      `search.search` with the planner's settings (`tree` None or the tree to continue; `t` the
      rollout's shared, unbatched step counter, which may choose a `lax.switch` branch;
      `num_expansions` the static budget of this step's search).
    template_root: with reuse only, `(params, key, env_params) -> Root`, any root of the right
      shapes (the first step never reuses).
    reusable: with reuse only, `(belief, root) -> bool []`: whether a tree searched from `root`
      may be continued later (the Bayes model: only when its particles were the whole posterior).
      A continued tree keeps the root context it was searched with.
    certain_state: for `SearchConfig.certain_plan`, `(params, key, root, obs, t) -> EnvState`:
      a simulator state showing `obs` at step t under the chemistry of a root whose support
      is 1 (its only hypothesis or particle); its value elsewhere is unused.
    privileged: the adapter reads the true env state.
  """
  name: str
  model: protocol.SearchModel
  init: Callable[..., Any]
  observe: Callable[..., tuple[Any, protocol.Root, chex.PRNGKey]]
  search: Callable[..., SearchOutput] | None = None
  template_root: Callable[..., protocol.Root] | None = None
  reusable: Callable[[Any, protocol.Root], chex.Array] | None = None
  certain_state: Callable[..., Any] | None = None
  privileged: bool = False


@struct.dataclass
class PlannerState:
  """Agent state of a planner (one episode; the rollout adds [B]).

  Attributes:
    belief: the adapter's knowledge of the real history up to o_{t-1}.
    prev_action: a_{t-1} (0 before the first step).
    tree: with `reuse_subtree`, the last search's tree (capacity 2 E), else None.
    context: ... and the root context it was searched with,
    reusable: ... and whether it may be continued.
  """
  belief: Any
  prev_action: chex.Array  # [] int32
  tree: Tree | None = None
  context: Any = None
  reusable: chex.Array | None = None  # [] bool


def check_settings(search_config, num_expansions, who):
  """Refuses settings a planner cannot run, with one message naming the value."""
  if not isinstance(search_config, SearchConfig):
    raise TypeError(f"{who}: search_config is a {type(search_config).__name__}; "
                    "expected a SearchConfig.")
  if not isinstance(num_expansions, int) or num_expansions < 1:
    raise ValueError(f"{who}: num_expansions={num_expansions!r}; expected an int >= 1.")
  if search_config.episode_length != C.EPISODE_LENGTH:
    raise ValueError(f"{who}: search_config.episode_length={search_config.episode_length}; "
                     f"expected the episode length {C.EPISODE_LENGTH}.")


def batch_of_one(tree):
  """A leading batch axis of size 1 on every leaf (the search runs on batches)."""
  return jax.tree.map(lambda x: x[None], tree)


def only_of_batch(tree):
  """The one element of a batch of one."""
  return jax.tree.map(lambda x: x[0], tree)


def model_planner(adapter: ModelAdapter, search_config: SearchConfig, num_expansions: int,
            reuse_subtree: bool = False) -> Policy:
  """The tree-search `Policy` over `adapter`, named "{adapter.name}_{E}[_reuse]" (and
  "_first_trial_x{k}" with `search_config.first_trial_budget` k > 1)."""
  check_settings(search_config, num_expansions, adapter.name)
  if reuse_subtree and search_config.root_selection == "gumbel":
    raise ValueError(f"{adapter.name}: reuse_subtree and root_selection='gumbel' do not combine.")
  if reuse_subtree and (adapter.reusable is None or adapter.template_root is None):
    raise ValueError(f"{adapter.name}: reuse_subtree=True, but this model's planner cannot "
                     "continue a tree; expected reuse_subtree=False.")
  if search_config.certain_plan and adapter.certain_state is None:
    raise ValueError(f"{adapter.name}: search_config.certain_plan=True plays the plan of a "
                     "certain root's one chemistry, which this model's roots do not name; "
                     "expected False.")
  first_trial = search_config.first_trial_budget * num_expansions
  scheduled = first_trial != num_expansions
  if reuse_subtree and scheduled:
    raise ValueError(f"{adapter.name}: reuse_subtree and search_config.first_trial_budget="
                     f"{search_config.first_trial_budget} do not combine (a continued tree has "
                     "one capacity); expected first_trial_budget=1.")
  model, capacity = adapter.model, 2 * num_expansions

  def search(params, key, root, t, tree=None, budget=num_expansions):
    if adapter.search is not None:
      return adapter.search(params, key, root, tree, t, budget)
    return run_search(params, key, root, model, search_config, budget, tree=tree)

  def scheduled_action(params, key, root, t):
    """The played action; with a budget schedule, the first trial's searches get `first_trial`
    expansions. `t` is the rollout's shared, unbatched step counter, so the vmapped cond stays
    a real branch: one search runs per step, not both under a select."""
    play = lambda budget: lambda: search(params, key, root, t, budget=budget).action[0]
    if not scheduled:
      return play(num_expansions)()
    return jax.lax.cond(t < search_config.trial_length, play(first_trial), play(num_expansions))

  def init(params, key, env_params):
    state = PlannerState(belief=adapter.init(params, key, env_params), prev_action=jnp.int32(0))
    if not reuse_subtree:
      return state
    root = adapter.template_root(params, key, env_params)
    tree = init_trees(params, root, model, search_config, capacity)
    return state.replace(tree=only_of_batch(tree), context=only_of_batch(root.context),
                         reusable=jnp.bool_(False))

  def certain_or(action, params, key, root, obs, t, env_params):
    """With `certain_plan`: a root of support 1 plays its chemistry's plan, not `action`.
    The plan's state draws from its own key, so the search's draws do not change."""
    if not search_config.certain_plan:
      return action
    state = adapter.certain_state(params, jax.random.fold_in(key, 0x5EED), root, obs, t)
    return jnp.where(root.support[0] == 1, plans.next_action(state, env_params), action)

  def act(params, key, state: PlannerState, obs, reward, t, env_state, env_params):
    belief, root, key = adapter.observe(params, key, state.belief, state.prev_action, obs, reward,
                                        t, env_state)
    if not reuse_subtree:
      action = certain_or(scheduled_action(params, key, root, t), params, key, root, obs, t,
                          env_params)
      return action, PlannerState(belief=belief, prev_action=action)
    fresh = only_of_batch(init_trees(params, root, model, search_config, capacity))
    tree, reused = reuse_lib.next_tree(state.tree, state.prev_action, obs, model.observation,
                                       fresh, num_expansions, (t > 0) & state.reusable)
    context = jax.tree.map(lambda old, new: jnp.where(reused, old, new[0]), state.context,
                           root.context)
    root = root._replace(context=batch_of_one(context))
    out = search(params, key, root, t, batch_of_one(tree))
    action = certain_or(out.action[0], params, key, root, obs, t, env_params)
    return action, PlannerState(belief=belief, prev_action=action, tree=only_of_batch(out.tree),
                                context=context,
                                reusable=jnp.where(reused, state.reusable,
                                                   adapter.reusable(belief, root)))

  batched = None
  if search_config.certain_plan and not reuse_subtree:
    observe = jax.vmap(adapter.observe, in_axes=(None, 0, 0, 0, 0, 0, None, 0))

    def act_batch(params, keys, state: PlannerState, obs, reward, t, env_state, env_params):
      """`act` for B episodes at once: the certain roots play their plan, the roots with one
      legal action play it, and only the others' searches run, gathered into the smallest of
      the sizes `search_sizes(B)` that holds them (a `lax.switch` on their count, which is
      unbatched here: a real branch)."""
      belief, root, key = observe(params, keys, state.belief, state.prev_action, obs, reward,
                                  t, env_state)
      certain = root.support[:, 0] == 1
      forced, forced_action = forced_actions(model, jax.vmap(only_of_batch)(root.payload))
      skip = certain | forced
      sizes = search_sizes(certain.shape[0])
      order = jnp.argsort(skip, stable=True)  # The roots that need a search first.

      def searched(size):
        def run():
          if size == 0:
            return jnp.zeros(certain.shape, jnp.int32)
          take = order[:size]
          sub = jax.tree.map(lambda x: x[take], (key, root))
          out = jax.vmap(lambda k, r: scheduled_action(params, k, r, t))(*sub)
          return jnp.zeros(certain.shape, jnp.int32).at[take].set(out.astype(jnp.int32))
        return run

      need = jnp.sum(~skip)
      branch = jnp.sum(jnp.asarray(sizes) >= need) - 1  # The smallest size >= need.
      action = jax.lax.switch(branch, [searched(size) for size in sizes])
      action = jnp.where(forced, forced_action, action)
      action = jax.vmap(lambda a, k, r, o: certain_or(a, params, k, r, o, t, env_params))(
          action, key, root, obs)
      return action, PlannerState(belief=belief, prev_action=action)

    batched = act_batch

  suffix = ("_reuse" if reuse_subtree else "") + (
      f"_first_trial_x{search_config.first_trial_budget}" if scheduled else "")
  return Policy(name=f"{adapter.name}_{num_expansions}{suffix}", init=init, act=act,
                privileged=adapter.privileged, act_batch=batched)


def forced_actions(model: protocol.SearchModel, payloads) -> tuple[chex.Array, chex.Array]:
  """The roots whose search has one action to choose from, and that action.

  A search restricted to the model's legal actions (`SearchModel.legal_actions`) puts every
  visit on a root's only legal action and plays it, whatever its settings, so it need not run:
  in Symbolic Alchemy with `distinct_only`, a root whose three stones are all in the cauldron
  has only the no-op left.

  Args:
    model: the `SearchModel` (all actions legal without `legal_actions`: nothing is forced).
    payloads: B roots' decision payloads (leaves [B, ...]).

  Returns:
    (forced bool [B], action int32 [B]: the only legal action where forced, else 0).
  """
  if model.legal_actions is None:
    batch = jax.tree.leaves(payloads)[0].shape[0]
    return jnp.zeros((batch,), bool), jnp.zeros((batch,), jnp.int32)
  legal = jax.vmap(lambda p: legal_mask(model, p))(payloads)  # The search's own mask.
  forced = jnp.sum(legal, axis=-1) == 1
  return forced, jnp.where(forced, jnp.argmax(legal, axis=-1), 0).astype(jnp.int32)


def search_sizes(batch: int) -> tuple[int, ...]:
  """The sub-batch sizes a batched planner step may search (`certain_plan`): B, B / 2, B / 4 and
  B / 8 (rounded up, each once), then 0 (no root to search): (20, 10, 5, 3, 0), (16, 8, 4, 2,
  0), (1, 0). Each size is one more compiled search; B / 8 is there for the late trials, where
  one to three roots of 20 still search (BUILD.md, "Searching only the roots that need it")."""
  return tuple(sorted({-(-batch // k) for k in (1, 2, 4, 8)}, reverse=True)) + (0,)
