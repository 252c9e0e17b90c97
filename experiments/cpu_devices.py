"""One XLA CPU device per core, for the planner binaries (import before jax).

XLA's CPU backend runs the tree search's many small ops on one thread, so a
search on one CPU device leaves the other cores idle. With one host device per
core, the binaries split their episodes or searches over the devices
(`jax.shard_map` in `mbalchemy.agents.rollout` / `mbalchemy.search.sharded_search`)
and every core works: 1.7x the expansions/s on this 2-core machine (BUILD.md).

Importing this module appends `--xla_force_host_platform_device_count=<cores>`
to `XLA_FLAGS` unless the flag is already there. It only affects the host (CPU)
platform: on a GPU or TPU machine the accelerator devices are used as before.
`MBALCHEMY_CPU_DEVICES=N` picks another count (1: a single CPU device). The default is the
number of CPUs the process may use (`os.sched_getaffinity`), so a job-array task on a shared
node makes one device per CPU of its allocation.
"""

import os
import sys

_FLAG = "--xla_force_host_platform_device_count"


def usable_cpus() -> int:
  """The CPUs this process may run on (its affinity mask: a SLURM or taskset allocation), not
  the whole node's count."""
  try:
    return max(len(os.sched_getaffinity(0)), 1)
  except AttributeError:  # Platforms without sched_getaffinity.
    return os.cpu_count() or 1


def configure() -> None:
  if "jax" in sys.modules:
    return  # Too late to change the device count; leave it as it is.
  flags = os.environ.get("XLA_FLAGS", "")
  if _FLAG in flags:
    return
  count = os.environ.get("MBALCHEMY_CPU_DEVICES") or str(usable_cpus())
  if not count.isdigit() or int(count) < 1:
    raise ValueError(f"MBALCHEMY_CPU_DEVICES={count!r}; expected a positive integer.")
  os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={count}".strip()


configure()
