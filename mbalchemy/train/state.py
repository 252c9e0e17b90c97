"""Training state, optimiser and sharding helpers."""

from __future__ import annotations

import jax
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


@struct.dataclass
class TrainState:
  step: jax.Array    # int32[]: optimisation steps done.
  params: dict       # World-model parameters ({'params': ...}).
  opt_state: optax.OptState


def make_optimizer(config) -> optax.GradientTransformation:
  """Adam (paper: lr 1e-4), optional global-norm clipping and linear warmup."""
  lr = config.learning_rate
  if config.get("warmup_steps", 0):
    lr = optax.linear_schedule(0.0, config.learning_rate, config.warmup_steps)
  parts = []
  if config.get("grad_clip", 0.0):
    parts.append(optax.clip_by_global_norm(config.grad_clip))
  parts.append(optax.adam(lr))
  return optax.chain(*parts)


def data_mesh(devices=None) -> Mesh:
  """A 1-D mesh over all (local) devices for data parallelism."""
  devices = np.asarray(jax.devices() if devices is None else devices)
  return Mesh(devices.reshape(-1), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(DATA_AXIS))
