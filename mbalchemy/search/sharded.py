"""`search` with the B roots split over devices: each device runs its share on its own."""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp

from mbalchemy.search import config as config_lib
from mbalchemy.search import protocol
from mbalchemy.search.search import SearchOutput
from mbalchemy.search.search import _batch_keys  # pylint: disable=protected-access
from mbalchemy.search.search import search


def sharded_search(params: Any, key: chex.PRNGKey, root: protocol.Root,
                   model: protocol.SearchModel, config: config_lib.SearchConfig,
                   num_expansions: int, mesh: jax.sharding.Mesh) -> SearchOutput:
  """`search` with the B roots split over the devices of `mesh` (`jax.shard_map`).

  Each device runs its share of the searches on its own, with no
  communication (a plain jit of `search` on sharded roots would synchronise
  the devices at every iteration of the selection loop). Equal to `search`
  with the same key. Jit it like `search`, with `mesh` static too.

  Args:
    params, key, root, model, config, num_expansions: as in `search`.
    mesh: the devices; B must be divisible by its size.
  """
  batch_size = jnp.shape(root.step)[0]
  if batch_size % mesh.size:
    raise ValueError(f"sharded_search: {batch_size} roots are not divisible by the "
                     f"{mesh.size} devices of the mesh.")
  keys = _batch_keys(key, batch_size)
  roots = jax.sharding.PartitionSpec(mesh.axis_names)
  one_device = lambda p, k, r: search(p, k, r, model, config, num_expansions)
  return jax.shard_map(one_device, mesh=mesh, in_specs=(jax.sharding.PartitionSpec(), roots, roots),
                       out_specs=roots, check_vma=False)(params, keys, root)
