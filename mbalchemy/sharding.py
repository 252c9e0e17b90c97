"""The one device mesh of the project: every device on a single data-parallel axis.

Training splits the batch over it (parameters replicated), rollouts and sweeps split the episodes
over it, and `search.sharded_search` splits the roots over whatever mesh it is given. On CPU,
`XLA_FLAGS=--xla_force_host_platform_device_count=N` gives N devices; on several hosts the mesh
holds every process's devices (`jax.devices()`).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def data_mesh(devices=None) -> Mesh:
  """A 1-D mesh over `devices` (default: all devices) on the `DATA_AXIS`."""
  devices = np.asarray(jax.devices() if devices is None else devices)
  return Mesh(devices.reshape(-1), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  """Every device holds the whole array (parameters, optimiser state)."""
  return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  """The leading axis split over the mesh (a batch of episodes or of training sequences)."""
  return NamedSharding(mesh, P(DATA_AXIS))
