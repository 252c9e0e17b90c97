"""Leaf values: what a new leaf of the tree is worth before anything is searched below it.

Algorithm 1 gives every leaf the value 0, so a stone worth +15 counts only once the search has
reached the step that puts it in the cauldron, 3-4 levels down. `cash_in_value` is the exact
return of one fixed policy from the leaf, computed in closed form from its observation: put
every stone whose reward indicator says it is worth more than 0 into the cauldron now, best
first, one per step, while the trial lasts (left-over stones are lost at the trial's end). It is
a lower bound on the optimal value inside the trial, cheap (no model call), and the same for
every model that can show the leaf's observation.

`"revealed"` and `"learned"` price a leaf by the value the model itself attaches to it
(`Expansion.values`).
The oracle and Bayes models give `mbalchemy.env.optimum.trial_value` under the chemistry that
produced the sample: the best return of the rest of the trial if that chemistry were revealed.
With the oracle model it is the true optimum; with the Bayes model, one draw of it from the
posterior, whose mean is the value of perfect information (QMDP-like: it over-rates a leaf
that still has to find the chemistry out, and the tree above the leaf is what pays for that).
`"learned"` is the learned model's value head (`mbalchemy.model.value`), trained on the same
revealed values of uniform-random episodes: an estimate of that posterior mean from the history.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import constants as C

# Reward of a stone by its reward indicator (sum of latent coordinates / 3, spec §7).
_INDICATORS = np.array([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0], np.float32)
_REWARDS = np.array([-3.0, -1.0, 1.0, 15.0], np.float32)
assert all(_REWARDS[np.argmin(np.abs(_INDICATORS - ind))] == r
           for ind, r in zip(C.INDICATOR_BY_VERTEX, C.VERTEX_REWARD))


def stone_rewards(obs):
  """float32[..., 3]: the cauldron reward of each stone of `obs` (float[..., 39]); 0 if used."""
  stones = obs[..., :C.NUM_STONES * C.STONE_FEATURES].reshape(
      obs.shape[:-1] + (C.NUM_STONES, C.STONE_FEATURES))
  nearest = jnp.argmin(jnp.abs(stones[..., 3:4] - _INDICATORS), axis=-1)
  return jnp.where(stones[..., 4] == 0, jnp.asarray(_REWARDS)[nearest], 0.0)


def cash_in_value(obs, step, discount: float, trial_length: int = C.STEPS_PER_TRIAL):
  """The return of cashing in the positive stones of `obs` from step `step`, best first.

  Args:
    obs: float[39] the leaf's observation; step: int32 [] its episode step.
    discount: gamma of the search.
    trial_length: steps per trial; the stones are lost at the trial's end.

  Returns:
    float32 []: sum_i gamma^i r_(i) over the positive stone rewards sorted in decreasing order,
    for the first `trial_end - step` of them.
  """
  rewards = -jnp.sort(-jnp.maximum(stone_rewards(obs), 0.0))          # [3], best first.
  steps_left = (step // trial_length + 1) * trial_length - step
  order = jnp.arange(C.NUM_STONES)
  weights = jnp.where(order < steps_left, discount ** order.astype(jnp.float32), 0.0)
  return jnp.sum(weights * rewards).astype(jnp.float32)


def model_value_discount(config) -> float | None:
  """The discount a model must price its samples at (`oracle_model(value_discount=)`), or
  None when `config.leaf_value` does not use the model's values."""
  return config.discount if config.leaf_value == "revealed" else None


def leaf_values(root_step, depth, child_payloads, terminal, model, config, model_values=None):
  """float32 [K]: `config.leaf_value` of the K children of a new chance node at `depth`
  (0 at or beyond the horizon, at the depth limit and for terminal children).

  Args:
    root_step: int32 [] the search's root step; depth: int32 [] the expanded node's depth.
    child_payloads: the K children's decision payloads; terminal: bool [K].
    model: the `SearchModel` (its `observation` shows a payload's observation).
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
                       "expansions give `values` (oracle_model / bayes_model built with "
                       "value_discount=, learned_model(values=True)); this one gives none.")
    return jnp.where(beyond, 0.0, jnp.asarray(model_values, jnp.float32))
  if model.observation is None:
    raise ValueError(f"SearchConfig.leaf_value={config.leaf_value!r} needs a SearchModel with "
                     "an `observation` function; this model has none.")
  obs = jax.vmap(model.observation)(child_payloads)
  values = jax.vmap(lambda o: cash_in_value(o, step, config.discount, config.trial_length))(obs)
  return jnp.where(beyond, 0.0, values)
