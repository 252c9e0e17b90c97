"""Validation entropy on held-out episodes: of a world model, and of the exact Bayesian
predictor (`mbalchemy.model.bayes`, the floor) on the same episodes."""

from __future__ import annotations

import functools

import jax
import numpy as np

from mbalchemy import data
from mbalchemy import model as wm
from mbalchemy.model import bayes
from mbalchemy.train import losses


def _parts(obs_nll, reward_nll):
  return losses.split_nll(obs_nll, reward_nll), losses.split_by_trial(obs_nll, reward_nll)


# `start` is traced: one program serves every batch of a validation set.
@functools.partial(jax.jit, static_argnums=(0, 2, 4))
def _model_sums(net, params, spec, start, batch_size):
  c = net.config
  if not (c.value_head or c.belief_head):
    batch = data.validation_batch(spec, start, batch_size)
    nll = wm.sequence_nll(net, params, batch.obs, batch.rewards, batch.actions)
    return _parts(nll.obs, nll.reward)
  batch = data.validation_batch(spec, start, batch_size,
                                c.value_discount if c.value_head else None)
  nll, heads = wm.sequence_nll_and_values(net, params, batch.obs, batch.rewards, batch.actions)
  total, by_trial = _parts(nll.obs, nll.reward)
  if c.value_head:
    total["value_mse"], by_trial["value_mse"] = losses.value_errors(heads["value"], batch.values)
  if c.belief_head:
    total["belief_ce"], by_trial["belief_ce"] = losses.belief_errors(
        heads["belief"], batch.chemistry, c.belief_frame)
  return total, by_trial


@functools.partial(jax.jit, static_argnums=(1, 3))
def _bayes_sums(hyp, spec, start, batch_size):
  batch = data.validation_batch(spec, start, batch_size)
  return _parts(*bayes.sequence_nll(hyp, batch.obs, batch.actions))


def _average(sums_of_batch, num_episodes: int, batch_size: int) -> dict:
  batch_size = min(batch_size, num_episodes)
  if num_episodes % batch_size:
    raise ValueError(f"num_episodes={num_episodes} must be a multiple of batch_size={batch_size}")
  parts = [jax.device_get(sums_of_batch(s, batch_size)) for s in range(0, num_episodes, batch_size)]
  out = {k: float(np.mean([p[k] for p, _ in parts])) for k in parts[0][0]}
  out["by_trial"] = {k: np.mean([t[k] for _, t in parts], axis=0).tolist() for k in parts[0][1]}
  return out


def evaluate(net, params, spec: data.DatasetSpec, num_episodes: int, batch_size: int = 50) -> dict:
  """Validation entropy of a world model on held-out episodes [0, num_episodes).

  Returns:
    {"total", "trial_start", "chemistry", "rest"}: floats (`losses.split_nll`), and
    "by_trial": the same parts as lists of 10 floats (`losses.split_by_trial`). With a value
    head, also "value_mse" (`losses.value_errors`), with a belief head "belief_ce"
    (`losses.belief_errors`), in both.
  """
  return _average(lambda s, b: _model_sums(net, params, spec, s, b), num_episodes, batch_size)


def evaluate_bayes(spec: data.DatasetSpec, num_episodes: int, batch_size: int = 50) -> dict:
  """As `evaluate`, for the exact Bayesian predictor of the spec's level (the entropy floor)."""
  hyp = bayes.hypotheses(spec.env_params)
  return _average(lambda s, b: _bayes_sums(hyp, spec, s, b), num_episodes, batch_size)
