"""Batched stochastic tree search: Algorithm 1 of Pinon et al. 2022.

Each expansion runs Select -> Expand -> Backup. The search is written for one
tree and `jax.vmap`ped once, in `search`, so B searches advance in lockstep:

* the `lax.fori_loop` over expansions has a static trip count, so under vmap it
  stays a plain loop whose carry (the tree) is updated in place;
* the selection descent is a `lax.while_loop` whose carry holds only the
  current node, the depth and two path buffers of static length D (the tree is
  read from the closure, never carried), so vmap's per-iteration select only
  touches O(D) numbers;
* the model is called unconditionally once per expansion (B x K samples);
  a search whose selection ended on a terminal node just discards the result;
* every tree write is an O(1) or O(K) slice/scatter, and the backup is one
  O(D) scatter, so the cost of an expansion does not depend on the tree size.

Terminal nodes. A decision node at the horizon (step `episode_length`, or the
end of the root's trial with `SearchConfig.horizon="trial"`), at depth
`max_depth`, or marked terminal by the model (`Expansion.terminal`) is
terminal: value 0, never expanded. When selection reaches one, nothing is
created and the path above it is backed up as in Algorithm 1 with G = 0 at the
terminal node, i.e. its parent's Q is updated with G = r (the reward on
entering the terminal node), and so on up to the root.

Unvisited actions have Q = 0 (the paper's zero value function), so the
selection score of an unvisited action is its exploration bonus alone.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy import prng
from mbalchemy.search import action_selection
from mbalchemy.search import backup as backup_lib
from mbalchemy.search import config as config_lib
from mbalchemy.search import gumbel as gumbel_lib
from mbalchemy.search import protocol
from mbalchemy.search import reuse as reuse_lib
from mbalchemy.search import tree as tree_lib
from mbalchemy.search import values as values_lib

Tree = tree_lib.Tree


class SearchOutput(NamedTuple):
  """Result of `search` for a batch of B searches.

  Attributes:
    action: int32 `[B]`, the action sampled from `action_probs`.
    action_probs: float32 `[B, A]`, N(a)^(1/T) normalised at the root.
    root_visits: int32 `[B, A]`, N(a) at the root.
    root_values: float32 `[B, A]`, Q(a) at the root (0 where N(a) = 0).
    tree: the batched `Tree` (every field has a leading B axis).
  """
  action: chex.Array  # [B] int32
  action_probs: chex.Array  # [B, A] float32
  root_visits: chex.Array  # [B, A] int32
  root_values: chex.Array  # [B, A] float32
  tree: Tree  # [B, ...]


def _select(seed: chex.Array, tree: Tree, config: config_lib.SearchConfig,
            root_action: chex.Array | None = None,
            root_prior: chex.Array | None = None) -> backup_lib.Path:
  """Descends from the root to a leaf (unexpanded action) or a terminal node.

  `seed` (uint32 [2]) feeds `hash_bits`: A tie-break words and one child
  uniform per level, counters (A + 1) * depth + [0, A]. `root_action`, if given,
  is the action taken at the root (the Gumbel root's schedule). `root_prior`
  (float [A]), if given, is the root's prior in the selection score (`Root.prior`).
  """
  path_len = config.path_length
  num_samples = tree.num_samples
  num_actions = tree.num_actions
  levels = jnp.arange(path_len)
  action_ids = jnp.arange(num_actions + 1)

  def cond(p: backup_lib.Path):
    return ~p.done

  def body(p: backup_lib.Path) -> backup_lib.Path:
    terminal = ((tree.root_step + p.depth >= config.horizon_end(tree.root_step))
                | (p.depth >= path_len) | tree.decision_terminal[p.node])
    bits = prng.hash_bits(seed, (num_actions + 1) * p.depth + action_ids)
    visits, values = tree.action_stats(p.node)
    if config.q_transform == "minmax":
      values = action_selection.normalize_values(visits, values, tree.value_min,
                                                 tree.value_max)
    legal = tree.decision_legal[p.node]
    if root_prior is None:
      action = action_selection.select_action(visits, values, bits[:num_actions],
                                              config.c1, config.c2, legal)
    else:  # The root's prior at depth 0, uniform over the legal actions below it.
      uniform = legal / jnp.maximum(jnp.sum(legal), 1).astype(jnp.float32)
      prior = jnp.where(p.depth == 0, root_prior, uniform)
      action = action_selection.select_action(visits, values, bits[:num_actions],
                                              config.c1, config.c2, legal, prior)
    if root_action is not None:
      action = jnp.where(p.depth == 0, root_action, action)
    chance = tree.decision_children[p.node, action]
    expanded = chance != Tree.UNVISITED
    safe_chance = jnp.where(expanded, chance, 0)
    slot = action_selection.sample_weighted(
        tree.chance_weights[safe_chance],
        prng.bits_to_uniform(bits[num_actions]))
    child = 1 + safe_chance * num_samples + slot
    descend = expanded & ~terminal
    write = descend & (levels == p.depth)  # One-hot: no scatter in the loop.
    return backup_lib.Path(
        node=jnp.where(descend, child, p.node),
        depth=jnp.where(descend, p.depth + 1, p.depth),
        action=action,
        chance=jnp.where(write, chance, p.chance),
        decision=jnp.where(write, child, p.decision),
        reward=jnp.where(write, tree.decision_reward[child], p.reward),
        terminal=terminal,
        done=~descend,
    )

  init = backup_lib.Path(
      node=jnp.int32(Tree.ROOT_INDEX), depth=jnp.int32(0), action=jnp.int32(0),
      chance=jnp.full((path_len,), Tree.NO_PARENT, jnp.int32),
      decision=jnp.full((path_len,), Tree.ROOT_INDEX, jnp.int32),
      reward=jnp.zeros((path_len,), jnp.float32),
      terminal=jnp.bool_(False), done=jnp.bool_(False))
  return jax.lax.while_loop(cond, body, init)


def _node_view(tree: Tree, path: backup_lib.Path, config: config_lib.SearchConfig
               ) -> protocol.NodeView:
  """Gathers what the model sees of the leaf: payload and ancestors' payloads."""
  mask = jnp.arange(config.path_length) < path.depth
  safe = jnp.where(mask, path.chance, 0)
  ancestors = jax.tree.map(lambda x: x[safe], tree.chance_payload)
  payload = jax.tree.map(lambda x: x[path.node], tree.decision_payload)
  return protocol.NodeView(
      payload=payload, step=tree.root_step + path.depth, depth=path.depth,
      ancestor_chance=ancestors, ancestor_mask=mask)


def _check_expansion(tree: Tree, out: protocol.Expansion) -> None:
  """Trace-time shape check of a model's answer (a clear error, not a crash)."""
  num_samples = tree.num_samples

  def fail(what, got, expected):
    raise ValueError(f"SearchModel.expand returned {what} with shape {got}; "
                     f"expected {expected} (K = num_samples = {num_samples}).")

  if not isinstance(out, protocol.Expansion):
    raise TypeError(f"SearchModel.expand returned a {type(out).__name__}; "
                    "expected an Expansion.")
  if jnp.shape(out.rewards) != (num_samples,):
    fail("rewards", jnp.shape(out.rewards), (num_samples,))
  for name in ("terminal", "values"):
    got = getattr(out, name)
    if got is not None and jnp.shape(got) != (num_samples,):
      fail(name, jnp.shape(got), (num_samples,))
  for leaf in jax.tree.leaves(out.merge_keys):
    if jnp.shape(leaf)[:1] != (num_samples,):
      fail("a merge_keys leaf", jnp.shape(leaf), "[K, ...]")
  for name, got, stored in (
      ("child_payloads", out.child_payloads, tree.decision_payload),
      ("chance_payload", out.chance_payload, tree.chance_payload)):
    got_leaves, stored_leaves = jax.tree.leaves(got), jax.tree.leaves(stored)
    if jax.tree.structure(got) != jax.tree.structure(stored):
      raise ValueError(f"SearchModel.expand returned {name} with structure "
                       f"{jax.tree.structure(got)}; expected "
                       f"{jax.tree.structure(stored)}.")
    for g, t in zip(got_leaves, stored_leaves):
      expected = ((num_samples,) if name == "child_payloads" else ()) + t.shape[1:]
      if jnp.shape(g) != expected:
        fail(f"a {name} leaf", jnp.shape(g), expected)


def legal_mask(model: protocol.SearchModel, payload: Any) -> chex.Array | None:
  """The legal-action mask of one decision payload as the search uses it (None: all legal)."""
  if model.legal_actions is None:
    return None
  legal = jnp.asarray(model.legal_actions(payload), bool)
  if legal.shape != (model.num_actions,):
    raise ValueError(f"SearchModel.legal_actions returned shape {legal.shape}; "
                     f"expected ({model.num_actions},).")
  return legal | ~jnp.any(legal)  # Nothing legal: everything is.


def _write_expansion(tree: Tree, index: chex.Array, path: backup_lib.Path,
                     out: protocol.Expansion, model: protocol.SearchModel,
                     config: config_lib.SearchConfig) -> tuple[Tree, chex.Array]:
  """Stores chance node `index` and its K children; returns (tree, G), G the new chance
  node's first return: its mean reward plus gamma times its children's mean leaf value."""
  _check_expansion(tree, out)
  num_samples = tree.num_samples
  live = ~path.terminal
  weights = action_selection.merge_weights(out.merge_keys, out.rewards)
  weights = jnp.where(live, weights, 0)
  rewards = out.rewards.astype(jnp.float32)
  mean_reward = jnp.sum(weights * rewards) / jnp.maximum(jnp.sum(weights), 1)
  first = 1 + index * num_samples
  if out.terminal is None:
    terminal = jnp.zeros((num_samples,), bool)
  else:
    terminal = jnp.asarray(out.terminal, bool)
  leaf = values_lib.leaf_values(tree.root_step, path.depth, out.child_payloads, terminal,
                                model, config, out.values)
  first_return = mean_reward + config.discount * (
      jnp.sum(weights * leaf) / jnp.maximum(jnp.sum(weights), 1))

  def put_block(dst, src):  # K contiguous decision slots.
    return jax.lax.dynamic_update_slice_in_dim(dst, src.astype(dst.dtype), first, 0)

  old_link = tree.decision_children[path.node, path.action]
  if model.legal_actions is None:
    legal = jnp.ones((num_samples, tree.num_actions), bool)
  else:
    legal = jax.vmap(functools.partial(legal_mask, model))(out.child_payloads)
  kept = weights > 0  # Slots of merged-away samples stay empty (but payload).
  tree = tree.replace(
      decision_parent=put_block(tree.decision_parent,
                                jnp.where(kept, index, Tree.NO_PARENT)),
      decision_reward=put_block(tree.decision_reward, jnp.where(kept, rewards, 0.0)),
      decision_depth=put_block(tree.decision_depth,
                               jnp.where(kept, path.depth + 1, 0)),
      decision_terminal=put_block(tree.decision_terminal, kept & terminal),
      decision_value=put_block(tree.decision_value, jnp.where(kept, leaf, 0.0)),
      decision_children=tree.decision_children.at[path.node, path.action].set(
          jnp.where(live, index, old_link)),
      decision_legal=put_block(tree.decision_legal, legal),
      decision_payload=jax.tree.map(put_block, tree.decision_payload,
                                    out.child_payloads),
      chance_parent=tree.chance_parent.at[index].set(
          jnp.where(live, path.node, Tree.NO_PARENT)),
      chance_action=tree.chance_action.at[index].set(jnp.where(live, path.action, 0)),
      chance_weights=tree.chance_weights.at[index].set(weights),
      chance_reward=tree.chance_reward.at[index].set(mean_reward),
      chance_payload=jax.tree.map(lambda d, s: d.at[index].set(s.astype(d.dtype)),
                                  tree.chance_payload, out.chance_payload),
  )
  return tree, first_return


def _search_one(params: Any, key: chex.PRNGKey, root: protocol.Root,
                model: protocol.SearchModel, config: config_lib.SearchConfig,
                num_expansions: int, tree: Tree | None = None):
  """One (unbatched) search; `search` vmaps this over the batch."""
  # All randomness is drawn up front with one split: O(E) once, nothing per
  # expansion except the model's own use of its key.
  keys = jax.random.split(key, 2 * num_expansions + 1)
  expand_keys = keys[:num_expansions]
  seeds = prng.key_words(keys[num_expansions:])  # [E + 1, 2] uint32
  if tree is None:
    chance_template = model.init_chance_payload(params, root.context)
    tree = tree_lib.init_tree(root.payload, root.step, chance_template,
                              model.num_actions, config.num_samples, num_expansions,
                              legal_mask(model, root.payload))
    offset = jnp.int32(0)
  else:  # Continue a (re-rooted) tree: the new chance nodes go after the ones it holds.
    offset = reuse_lib.num_chance_nodes(tree)

  gumbel_root = config.root_selection == "gumbel"
  if gumbel_root:
    noise = gumbel_lib.draw(jax.random.fold_in(key, 0x6762), model.num_actions)
    chosen, num_chosen = gumbel_lib.considered(
        noise, tree.decision_legal[Tree.ROOT_INDEX], config.gumbel_actions)
    schedule = jnp.asarray(gumbel_lib.visit_table(min(config.gumbel_actions, model.num_actions),
                                                  num_expansions))[num_chosen]  # [E]

  def root_q(tree):
    visits, values = tree.action_stats(Tree.ROOT_INDEX)
    return visits, action_selection.normalize_values(visits, values, tree.value_min,
                                                     tree.value_max)

  certain = backup_lib.certain_of(root, config)
  backup = backup_lib.backup_of(config, certain)

  def body(i, tree):
    root_action = None
    if gumbel_root:
      visits, q = root_q(tree)
      root_action = gumbel_lib.root_action(noise, chosen, visits, q, schedule[i],
                                           config.gumbel_c_visit, config.gumbel_c_scale)
    path = _select(seeds[i], tree, config, root_action, root.prior)
    node = _node_view(tree, path, config)
    out = model.expand(params, expand_keys[i], root.context, node, path.action,
                       config.num_samples)
    index = offset + i
    tree, first_return = _write_expansion(tree, index, path, out, model, config)
    return backup(tree, index, path, first_return, config)

  tree = jax.lax.fori_loop(0, num_expansions, body, tree)
  visits, values = tree.action_stats(Tree.ROOT_INDEX)
  if gumbel_root:  # Deterministic given the noise: the played action's probability is 1.
    action = gumbel_lib.final_action(noise, chosen, visits, root_q(tree)[1],
                                     config.gumbel_c_visit, config.gumbel_c_scale)
    probs = jax.nn.one_hot(action, model.num_actions, dtype=jnp.float32)
  else:
    legal = tree.decision_legal[Tree.ROOT_INDEX]
    if config.played_action == "value":
      probs = action_selection.best_value_probs(visits, values, legal)
    else:
      probs = action_selection.root_action_probs(visits, config.temperature, legal)
      if certain is not None:
        probs = jnp.where(certain, action_selection.best_value_probs(visits, values, legal),
                          probs)
    u = prng.bits_to_uniform(seeds[num_expansions, 0])
    action = action_selection.sample_weighted(probs, u)
  return SearchOutput(action=action, action_probs=probs, root_visits=visits,
                      root_values=values, tree=tree)


def init_trees(params: Any, root: protocol.Root, model: protocol.SearchModel,
               config: config_lib.SearchConfig, capacity: int) -> Tree:
  """Fresh batched trees holding only their roots, with room for `capacity` expansions
  (what `search` allocates itself; use it for trees that continue over real steps)."""
  def one(r):
    return tree_lib.init_tree(r.payload, r.step, model.init_chance_payload(params, r.context),
                              model.num_actions, config.num_samples, capacity,
                              legal_mask(model, r.payload))
  return jax.vmap(one)(root._replace(step=jnp.asarray(root.step, jnp.int32)))


def _batch_keys(key: chex.PRNGKey, batch_size: int) -> chex.PRNGKey:
  """One key per search: a single key is split, a batch of keys is used as is."""
  key = jnp.asarray(key)
  typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
  single_rank = 0 if typed else 1
  if key.ndim == single_rank:
    return jax.random.split(key, batch_size)
  if key.ndim == single_rank + 1 and key.shape[0] == batch_size:
    return key
  raise ValueError(
      f"search: key has shape {key.shape}; expected one PRNG key or a batch of "
      f"{batch_size} keys (one per root).")


def search(params: Any, key: chex.PRNGKey, root: protocol.Root,
           model: protocol.SearchModel, config: config_lib.SearchConfig,
           num_expansions: int, tree: Tree | None = None) -> SearchOutput:
  """Runs B independent searches in lockstep and samples one action for each.

  Jit it with `model`, `config` and `num_expansions` static, e.g.
  `jax.jit(search, static_argnames=("model", "config", "num_expansions"))`.
  Search b with key `keys[b]` gives the same result whatever the batch it is
  part of.

  Args:
    params: model parameters, passed unchanged to `model.expand` (not batched).
    key: one PRNG key (split into B) or a batch of B keys, one per search.
    root: `Root` with leading batch axis B on every leaf.
    model: the `SearchModel`.
    config: `SearchConfig` (static).
    num_expansions: static int E >= 1, expansions per search.
    tree: optional batched `Tree` to continue instead of a fresh one (subtree
      reuse: `mbalchemy.search.reuse.reroot`); its root is the search's root
      (`root.context` and `root.step` are still used, `root.payload` is not),
      its chance nodes are slots 0..n-1 and its capacity must be >= n + E.

  Returns:
    `SearchOutput` with leading batch axis B.
  """
  if not isinstance(num_expansions, int) or num_expansions < 1:
    raise ValueError(f"search: num_expansions={num_expansions!r}; expected an int >= 1.")
  if not isinstance(config, config_lib.SearchConfig):
    raise TypeError(f"search: config is a {type(config).__name__}; expected SearchConfig.")
  step = root.step
  if jnp.ndim(step) != 1:
    raise ValueError(f"search: root.step has shape {jnp.shape(step)}; expected [B].")
  if not isinstance(step, jax.core.Tracer):
    bad = np.asarray(step)[(np.asarray(step) < 0)
                           | (np.asarray(step) >= config.episode_length)]
    if bad.size:
      raise ValueError(
          f"search: root.step contains {bad.tolist()}; expected steps in "
          f"[0, {config.episode_length}) (config.episode_length).")
  step = jnp.asarray(step)
  batch_size = step.shape[0]
  for leaf in jax.tree.leaves((root.payload, root.context)):
    if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != batch_size:
      raise ValueError(
          f"search: a root leaf has shape {jnp.shape(leaf)}; expected a leading "
          f"batch axis of size {batch_size} (from root.step).")
  if root.prior is not None and jnp.shape(root.prior) != (batch_size, model.num_actions):
    raise ValueError(f"search: root.prior has shape {jnp.shape(root.prior)}; expected "
                     f"[{batch_size}, {model.num_actions}] (a distribution over each root's "
                     "actions).")
  if root.prior is not None and config.root_selection == "gumbel":
    raise ValueError("search: root.prior is a prior of the selection score; the Gumbel root "
                     "has none (root_selection='uct').")
  keys = _batch_keys(key, batch_size)
  if tree is not None and config.root_selection == "gumbel":
    raise ValueError("search: a continued tree (subtree reuse) and the Gumbel root do not "
                     "combine (the halving schedule assumes a fresh root).")
  one = lambda k, r, t: _search_one(params, k, r, model, config, num_expansions, t)
  return jax.vmap(one)(keys, root._replace(step=step.astype(jnp.int32)), tree)
