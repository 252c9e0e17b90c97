"""Leaf values: what a new leaf of the tree is worth before anything is searched below it.

Algorithm 1 gives every leaf the value 0 (`"zero"`). `"cash_in"` is the model's own closed-form
heuristic of a payload (`SearchModel.heuristic_value`; the Alchemy adapters' is the return of
cashing in the positive stones now, `mbalchemy.search.models.alchemy.cash_in_value`), no model
call.

`"revealed"` and `"learned"` price a leaf by the value the model itself attaches to each sample
(`Expansion.values`). The Alchemy adapters (`mbalchemy.search.models`) give, for "revealed", the
optimum of the rest of the trial under the chemistry that produced the sample: the true optimum
with the true-chemistry model; one posterior draw of it with the Bayes model (its mean is the
value of perfect information, QMDP-like: it over-rates a leaf that still has to find the
chemistry out, and the tree above the leaf is what pays for that). "learned" is the learned
model's value head, trained on the same revealed values of uniform-random episodes: an
estimate of that posterior mean from the history.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def model_value_discount(config) -> float | None:
  """The discount a model must price its samples at (an adapter's `value_discount=`), or None
  when `config.leaf_value` does not use the model's values."""
  return config.discount if config.leaf_value == "revealed" else None


def leaf_values(root_step, depth, child_payloads, terminal, model, config, model_values=None):
  """float32 [K]: `config.leaf_value` of the K children of a new chance node at `depth`
  (0 at or beyond the horizon, at the depth limit and for terminal children).

  Args:
    root_step: int32 [] the search's root step; depth: int32 [] the expanded node's depth.
    child_payloads: the K children's decision payloads; terminal: bool [K].
    model: the `SearchModel` (its `heuristic_value` prices a payload for "cash_in").
    config: the `SearchConfig`.
    model_values: the expansion's `values` (float32 [K] or None).
  """
  if config.leaf_value == "zero":
    return jnp.zeros(terminal.shape, jnp.float32)
  step = root_step + depth + 1
  beyond = ((step >= config.horizon_end(root_step)) | (depth + 1 >= config.path_length)
            | terminal)
  if config.leaf_value in ("revealed", "learned"):
    if model_values is None:
      raise ValueError(f"SearchConfig.leaf_value={config.leaf_value!r} needs a model whose "
                       "expansions give `values` (true_chemistry_model / bayes_model built "
                       "with value_discount=, learned_model(leaf_values=...)); this one gives none.")
    return jnp.where(beyond, 0.0, jnp.asarray(model_values, jnp.float32))
  if model.heuristic_value is None:
    raise ValueError(f"SearchConfig.leaf_value={config.leaf_value!r} needs a SearchModel with "
                     "a `heuristic_value` function; this model has none.")
  values = jax.vmap(lambda p: model.heuristic_value(p, step, config.discount,
                                                    config.trial_length))(child_payloads)
  return jnp.where(beyond, 0.0, values)
