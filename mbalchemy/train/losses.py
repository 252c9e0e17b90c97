"""Validation entropy in the paper's unit, and its split.

Unit: nats per predicted step, summed over the 39 observation dimensions and
the reward, averaged over the 200 predicted steps of an episode. The split
(parts add up to the total):

* `trial_start`: steps whose next observation starts a new trial (9 per
  episode; irreducible: ~27.7 nats each, ~1.248 per step in total);
* `chemistry`: the stone dimensions that can change inside a trial (the
  perceived features and reward indicator of the 3 stones, 12 dims) at the
  other steps: the part that depends on inferring the chemistry (paper 0.066);
* `rest`: everything else (used flags, potion colours, reward) at the other steps.

`split_by_trial` spreads the same parts over the 10 trials (by the trial of the
predicted observation): a model that infers the chemistry from the history has
a chemistry part that falls from trial to trial, one that does not is flat.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mbalchemy.env import constants as C

# Observation dims of stone features + indicator (5s + 0..3 for s = 0, 1, 2).
CHEMISTRY_DIMS = np.array([5 * s + j for s in range(C.NUM_STONES) for j in range(4)])
_CHEM_MASK = np.zeros(C.OBS_DIM, bool)
_CHEM_MASK[CHEMISTRY_DIMS] = True

PARTS = ("total", "trial_start", "chemistry", "rest")
PAPER = {"total": 1.31, "chemistry": 0.066}  # The paper's validation entropy (quoted).


def trial_start_mask(num_steps: int = C.EPISODE_LENGTH) -> np.ndarray:
  """bool[T]: predicted step t (o_{t+1}) shows a fresh trial's items."""
  nxt = np.arange(1, num_steps + 1)
  return (nxt % C.STEPS_PER_TRIAL == 0) & (nxt < C.EPISODE_LENGTH)


def split_nll(obs_nll, reward_nll) -> dict:
  """Sums of NLL per part over a batch of whole episodes, in nats per predicted step.

  Args:
    obs_nll: float[B, 200, 39]; reward_nll: float[B, 200] (from `model.sequence_nll`).

  Returns:
    {"total", "trial_start", "chemistry", "rest"}: scalars, mean over the batch
    of (sum over the episode's steps) / 200.
  """
  return _parts(obs_nll, reward_nll, lambda x: x.sum())


def trial_of_prediction(num_steps: int = C.EPISODE_LENGTH) -> np.ndarray:
  """int[T]: trial (0..9) of the observation o_{t+1} that step t predicts."""
  nxt = np.arange(1, num_steps + 1)
  return np.minimum(nxt // C.STEPS_PER_TRIAL, C.NUM_TRIALS - 1)


def split_by_trial(obs_nll, reward_nll) -> dict:
  """The parts of `split_nll` per trial: {"total", "trial_start", "chemistry", "rest"}: float[10].

  Entry k sums the steps whose predicted observation lies in trial k (its start
  included: `trial_start[k]` is the NLL of trial k's fresh items, 0 for k = 0),
  in the same unit as `split_nll`, so each part's 10 entries add up to that part.
  """
  onehot = jnp.asarray(np.eye(C.NUM_TRIALS, dtype=np.float32)[trial_of_prediction(
      reward_nll.shape[1])])  # [T, 10]
  return _parts(obs_nll, reward_nll, lambda x: x.sum(0) @ onehot)


def _parts(obs_nll, reward_nll, reduce) -> dict:
  """The four parts, each `reduce`d from its float[B, T] per-step NLL, in nats per step."""
  b, t = reward_nll.shape
  start = jnp.asarray(trial_start_mask(t))[None, :]
  per_step = obs_nll.sum(-1) + reward_nll
  chem = jnp.where(jnp.asarray(_CHEM_MASK), obs_nll, 0.0).sum(-1)
  norm = 1.0 / (b * C.EPISODE_LENGTH)
  total = reduce(per_step) * norm
  trial_start = reduce(jnp.where(start, per_step, 0.0)) * norm
  chemistry = reduce(jnp.where(start, 0.0, chem)) * norm
  return {"total": total, "trial_start": trial_start, "chemistry": chemistry,
          "rest": total - trial_start - chemistry}


def value_mask(num_steps: int = C.EPISODE_LENGTH) -> np.ndarray:
  """bool[T]: the value targets that count: every state after a step but the episode's end."""
  return np.arange(1, num_steps + 1) < C.EPISODE_LENGTH


def _masked_mean(per_step):
  """(mean [], mean by trial [10]) of float[B, T] over the `value_mask`ed steps."""
  t = per_step.shape[1]
  mask = jnp.asarray(value_mask(t), jnp.float32)
  sq = per_step * mask
  onehot = jnp.asarray(np.eye(C.NUM_TRIALS, dtype=np.float32)[trial_of_prediction(t)])
  by_trial = (sq.sum(0) @ onehot) / (per_step.shape[0] * (mask @ onehot))
  return sq.sum() / (per_step.shape[0] * mask.sum()), by_trial


def belief_errors(logits, chemistry, frame: str = "latent") -> tuple:
  """Cross-entropy in nats of the belief head (`mbalchemy.model.belief`) against the true
  chemistry, summed over its four factors: (mean [], mean by trial [10]) as `value_errors`.

  Args:
    logits: `belief.Factors` of logits [B, T, size] in `frame` (`ModelConfig.belief_frame`);
      chemistry: the episodes' `Chemistry` [B].
  """
  from mbalchemy.model import belief  # The model package imports nothing from train.
  target = jax.tree.map(lambda x: jnp.broadcast_to(x[:, None], logits[0].shape[:2]),
                        belief.targets(chemistry, frame))
  return _masked_mean(belief.cross_entropy(logits, target))


def value_errors(values, targets) -> tuple:
  """Mean squared error of value estimates (`mbalchemy.model.value`), overall and per trial.

  Args:
    values, targets: float[B, T]: estimates and `Trajectories.values` of the states after
      a_0..a_{T-1}.

  Returns:
    (mse [], mse_by_trial [10]): the mean over the batch and the masked steps (`value_mask`),
    and the same over the states of each trial (by the trial of s_{t+1}; a trial's first
    state, its fresh items, counts in that trial).
  """
  return _masked_mean(jnp.square(values - targets))
