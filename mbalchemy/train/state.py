"""Training state and optimiser (the mesh helpers are `mbalchemy.sharding`)."""

from __future__ import annotations

import jax
import optax
from flax import struct
from flax import traverse_util


@struct.dataclass
class TrainState:
  step: jax.Array    # int32[]: optimisation steps done.
  params: dict       # World-model parameters ({'params': ...}).
  opt_state: optax.OptState


def learning_rate_schedule(config) -> optax.Schedule:
  """Warmup-stable-decay: linear warmup from 0 over `warmup_steps`, constant `learning_rate`,
  then (if `decay_steps` > 0) linear decay to 0 over the last `decay_steps` of `num_steps`.

  With the defaults (no warmup, no decay) this is the paper's constant 1e-4. Because the decay
  is anchored at the end of the run, a run can be extended or given a cool-down on resume as
  long as the schedule of the steps already taken does not change (`train` checks this).
  It is a schedule even when constant, so the optimiser state (which then holds a step count)
  has one structure whatever the schedule, and a cool-down can be added to any run.
  """
  lr = config.learning_rate
  warmup = int(config.get("warmup_steps", 0))
  decay = int(config.get("decay_steps", 0))
  if decay < 0 or warmup < 0 or warmup + decay > config.num_steps:
    raise ValueError(f"train.warmup_steps={warmup} and train.decay_steps={decay}: expected "
                     f"non-negative values with warmup + decay <= num_steps={config.num_steps}; "
                     f"for a shorter run lower them too (e.g. --config.train.warmup_steps=0 "
                     f"--config.train.decay_steps={max(config.num_steps // 4, 0)})")
  pieces, boundaries = [], []
  if warmup:
    pieces.append(optax.linear_schedule(0.0, lr, warmup))
    boundaries.append(warmup)
  pieces.append(optax.constant_schedule(lr))
  if decay:
    boundaries.append(config.num_steps - decay)
    pieces.append(optax.linear_schedule(lr, 0.0, decay))
  return optax.join_schedules(pieces, boundaries) if boundaries else pieces[0]


def make_optimizer(config) -> optax.GradientTransformation:
  """Adam (paper: lr 1e-4) on `learning_rate_schedule`, optional global-norm clipping; with
  `trainable="heads"` only the value and belief heads' parameters move (the rest get zero updates)."""
  lr = learning_rate_schedule(config)
  parts = []
  if config.get("grad_clip", 0.0):
    parts.append(optax.clip_by_global_norm(config.grad_clip))
  parts.append(optax.adam(lr))
  tx = optax.chain(*parts)
  trainable = config.get("trainable", "all")
  if trainable == "all":
    return tx
  if trainable != "heads":
    raise ValueError(f"train.trainable={trainable!r}: expected 'all' or 'heads' (the value and "
                     "belief heads alone, the rest of the world model frozen)")
  labels = lambda params: traverse_util.path_aware_map(
      lambda path, _: "train" if {"value_head", "belief_head"} & set(path) else "frozen", params)
  return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
