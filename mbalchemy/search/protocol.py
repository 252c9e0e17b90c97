"""The model interface of the tree search: the library's main extension point.

The search (`mbalchemy.search.search`) never looks inside a model. Everything it
knows about the world goes through one pure function, `SearchModel.expand`,
called once per expansion for a whole batch of searches. A model is any
`SearchModel`: the core imports no model and no environment. The Symbolic Alchemy
adapters (the learned world model, the exact Bayesian posterior predictive, the true
chemistry) are in `mbalchemy.search.models`; a tabular MDP for tests is in
`mbalchemy.search.testing`.

Vocabulary (paper §2.4). A *decision node* is a history; a *chance node* is a
history plus an action. Every node carries a *payload*, a pytree the model
defines and the search stores in fixed-capacity arrays:

* decision payload (one per decision node): what the model needs to continue
  from that history. True-chemistry model: the simulator's `EnvState`. Toy MDP: the state id.
  Learned model: the node's last observation and reward (the inputs of the next
  token).
* chance payload (one per chance node): what the model wants to remember about
  the step (history, action) for later expansions below it. True chemistry and toy: `()`
  (nothing is stored, nothing is gathered). Learned model with a tree KV cache:
  the keys/values of the single token (obs, reward, action) of this chance node,
  e.g. `[layers, 2, heads, head_dim]`.
* root context (one per search, not per node): what is shared by every node of
  one search. Learned model: the KV cache of the real history up to the root.
  True chemistry and toy: `()`.

An expansion at leaf decision node `d` (depth `L`) with action `a*` receives the
chance payloads of the `L` chance nodes on the path root -> d, root first, in a
buffer of static length `D = config.max_depth` with a validity mask. A
Transformer with a tree KV cache attends over `root_context` + those `L` cached
tokens + the new token, so the cost of one expansion is O(D), independent of the
size of the tree.

All functions are written for ONE search (unbatched); the search `jax.vmap`s
them over the batch, so the model runs once per expansion on B x K samples.

Writing a model (the learned Transformer with a tree KV cache, as an example):

* `Root(payload=(o_t, r_t), step=t, context=kv_root)`: `kv_root` holds the
  keys/values of the real history's tokens (o_i, r_i, a_i), i < t, padded to
  a static length with a length field; it grows by one token per real step
  and is never recomputed by the search.
* `init_chance_payload` returns zeros shaped like one token's keys/values,
  e.g. `[layers, 2, heads, head_dim]`.
* `expand` builds the token (node.payload's obs and reward, `action`) at
  position `node.step`, runs the Transformer on that single token with
  attention over `root_context` (valid length from the context) and
  `node.ancestor_chance` (valid where `node.ancestor_mask`), samples K
  (o', r') from the output heads with `key`, and returns the token's
  keys/values as `chance_payload`, `(o', r')` as `child_payloads`, and an
  integer code of (o', r') as `merge_keys`. The cost is O(context + D) per
  expansion, and every cached token is computed exactly once.
* Pick `SearchConfig.max_depth` (D) to bound that gather: paths rarely get
  deeper than ~10 at 1,250 expansions, and a node at depth D is treated as a
  leaf with value 0.

Rules: `expand` must be pure and jittable, must not branch on traced values
with Python `if`, and must return the same shapes/dtypes on every call.
`num_samples` is a static Python int.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex

Payload = Any  # A pytree of arrays; the search adds leading node axes.


class Root(NamedTuple):
  """Where a batch of searches starts. Every leaf has a leading batch axis B.

  Attributes:
    payload: decision payload of each root history, `[B, ...]`.
    step: int32 `[B]`, the episode step index `t` of each root history
      (0 <= t < episode_length); a decision node at depth d is step t + d.
    context: root context pytree, `[B, ...]` (use `()` when unused).
    support: optional int32 `[B]`: how many hypotheses (chemistries) the
      model's belief at each root still holds; 1 means the model is certain
      (the Bayes model: its samples are then the true dynamics'; the learned
      model with belief particles: every particle is one chemistry, its
      samples still the network's). None: not counted (the learned model
      without particles). Read only by `SearchConfig.max_backup_support`.
    prior: optional float32 `[B, A]`: a distribution over each root's
      actions that replaces the uniform 1/|legal| of the selection score at
      the root (`action_selection.selection_scores`); None: uniform, as in
      Algorithm 1. Zero on an action leaves it no exploration bonus at the root.
  """
  payload: Payload  # [B, ...]
  step: chex.Array  # [B] int32
  context: Any  # [B, ...]
  support: Any = None  # [B] int32 or None
  prior: Any = None  # [B, A] float32 or None


class NodeView(NamedTuple):
  """What an expansion sees of the leaf it expands (one search, unbatched).

  Attributes:
    payload: decision payload of the leaf decision node, `[...]`.
    step: int32 `[]`, episode step of the leaf's history (root step + depth).
    depth: int32 `[]`, number of chance nodes between the root and the leaf.
    ancestor_chance: chance payloads of the chance nodes on the path from the
      root to the leaf, root first, `[D, ...]`; entry i is the chance node
      leaving the decision node at depth i. Entries i >= depth are padding.
    ancestor_mask: bool `[D]`, `ancestor_mask[i] = i < depth`.
  """
  payload: Payload  # [...]
  step: chex.Array  # [] int32
  depth: chex.Array  # [] int32
  ancestor_chance: Payload  # [D, ...]
  ancestor_mask: chex.Array  # [D] bool


class Expansion(NamedTuple):
  """The model's answer for one (history, action): K samples of the next step.

  Attributes:
    child_payloads: decision payloads of the K sampled next histories,
      `[K, ...]`, same structure as the decision payload.
    rewards: float32 `[K]`, the sampled rewards.
    chance_payload: the payload to store on the new chance node, `[...]`, same
      structure as `SearchModel.init_chance_payload` returns.
    merge_keys: a pytree with leaves `[K, ...]`; samples j and k are merged
      (one child, weight = count) iff every leaf of merge_keys is exactly
      equal at j and k AND `rewards[j] == rewards[k]`. Use an identifier of
      the next observation (the observation itself, or an int code of it).
    terminal: optional bool `[K]`: the sampled next history ends the episode
      (e.g. the simulator's `done`), so that child is never expanded. None
      means no sample is terminal; the horizon (`SearchConfig.episode_length`)
      is enforced by the search either way. A merged group keeps the flag of
      its first sample.
    values: optional float32 `[K]`: the model's own estimate of each sampled
      child's value, used as its leaf value under `SearchConfig.leaf_value=
      "revealed"` (e.g. `mbalchemy.env.optimum.trial_value` under the
      chemistry that produced the sample). None: the model gives none.
  """
  child_payloads: Payload  # [K, ...]
  rewards: chex.Array  # [K]
  chance_payload: Payload  # [...]
  merge_keys: Any  # [K, ...]
  terminal: chex.Array | None = None  # [K] bool
  values: chex.Array | None = None  # [K] float32


# expand(params, key, root_context, node, action, num_samples) -> Expansion.
#   params: the model's parameters (passed unchanged from `search`, shared by
#     all searches of the batch); key: a PRNG key for this search; root_context:
#     this search's root context; node: `NodeView`; action: int32 []; num_samples:
#     static Python int K. Must be a pure, jittable function.
ExpandFn = Callable[[Any, chex.PRNGKey, Any, NodeView, chex.Array, int], Expansion]
# init_chance_payload(params, root_context) -> one chance payload (e.g. zeros).
#   Used to allocate the chance-node arrays and as the padding value of
#   `NodeView.ancestor_chance`. Return `()` if the model stores nothing.
InitChanceFn = Callable[[Any, Any], Payload]


# legal_actions(decision_payload) -> bool [A]: the actions the search may try
#   at a decision node (e.g. `mbalchemy.env.actions.distinct_actions` of its
#   observation). Pure, unbatched; if no action is legal, all are.
LegalActionsFn = Callable[[Payload], chex.Array]

# observation(decision_payload) -> array: what the payload shows of its history (pure,
#   unbatched), e.g. Alchemy's 39-float observation. Subtree reuse (`mbalchemy.search.reuse`)
#   finds the child of the played action whose observation equals the real one.
ObservationFn = Callable[[Payload], chex.Array]

# heuristic_value(decision_payload, step, discount, trial_length) -> float32 []: a closed-form
#   value of a payload at episode step `step` (pure, unbatched), the leaf value of
#   `SearchConfig.leaf_value="cash_in"` (`mbalchemy.search.values`).
HeuristicValueFn = Callable[[Payload, chex.Array, float, int], chex.Array]


class SearchModel(NamedTuple):
  """A world model as the search sees it: static sizes and pure functions.

  Attributes:
    num_actions: static number of discrete actions |A|.
    expand: `ExpandFn`, K samples of (next payload, reward) at (node, action).
    init_chance_payload: `InitChanceFn`, a template chance payload.
    legal_actions: optional `LegalActionsFn`; None means every action is
      legal (Algorithm 1 as printed).
    observation: optional `ObservationFn`, needed by subtree reuse.
    heuristic_value: optional `HeuristicValueFn`, needed by `SearchConfig.leaf_value="cash_in"`.
  """
  num_actions: int
  expand: ExpandFn
  init_chance_payload: InitChanceFn
  legal_actions: LegalActionsFn | None = None
  observation: ObservationFn | None = None
  heuristic_value: HeuristicValueFn | None = None


def no_chance_payload(params: Any, root_context: Any) -> Payload:
  """`init_chance_payload` for models that store nothing on chance nodes."""
  del params, root_context
  return ()
