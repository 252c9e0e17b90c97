"""Benchmark: world-model train-step throughput and achieved FLOP/s.

For each preset (default paper and cpu): train-step time (best of --repeats), tokens/s, the
model FLOPs per step from XLA's cost analysis of the compiled step, achieved FLOP/s as a
fraction of a `jnp.dot` peak measured in the same run, and the share of the step spent on
generating the batch on the device; one row per `--microbatch_size` setting (gradient
accumulation, `train.num_microbatches`). XLA counts a loop body once, so the FLOPs are those of
the whole-batch step and a lower bound (the GRU head's 39-step loop is counted as one step).

  python experiments/bench_train.py --presets=paper,cpu --microbatch_size=0,-1
"""

from __future__ import annotations

import os
import sys
import time

import jax
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # For configs/.
from configs.world_model import get_config  # noqa: E402
from mbalchemy import sharding
from mbalchemy import data, train

_PRESETS = flags.DEFINE_list("presets", ["paper", "cpu"], "Config presets to measure.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed steps per preset (best reported).")
_BATCH = flags.DEFINE_integer("batch_size", None, "Override the preset's batch size.")
_MICRO = flags.DEFINE_list(
    "microbatch_size", ["-1"], "train.microbatch_size values to time (-1 auto, 0 whole batch).")


def best_of(fn, repeats):
  out = fn()
  jax.block_until_ready(out)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - start)
  return min(times)


def dot_peak(n=2048, repeats=5) -> float:
  """FLOP/s of a square float32 matmul (the machine's practical peak)."""
  a = jax.random.normal(jax.random.key(0), (n, n))
  f = jax.jit(lambda x: x @ x)
  return 2 * n**3 / best_of(lambda: f(a), repeats)


def flops_of(compiled) -> float:
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost.get("flops", float("nan")))


def main(argv):
  del argv
  peak = dot_peak()
  print(f"jax {jax.__version__} on {jax.devices()}; jnp.dot peak {peak / 1e9:.1f} GFLOP/s")
  print("| preset | batch | micro-batches | step (s) | tokens/s | model GFLOP/step | achieved GFLOP/s "
        "| fraction of dot peak | data gen share |")
  print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
  for preset in _PRESETS.value:
    config = get_config(preset)
    if _BATCH.value:
      config.train.batch_size = _BATCH.value
    b = config.train.batch_size
    net, tx, spec = train.build(config)
    mesh = sharding.data_mesh()
    state = jax.device_put(train.init_state(net, tx, jax.random.key(0)), sharding.replicated(mesh))
    key = jax.random.key(1)
    gen = jax.jit(lambda s: data.train_batch(spec, s, b).obs.sum())
    # Model FLOPs: cost analysis of the whole-batch step minus the data generation (XLA counts
    # a loop body once, so a micro-batched step's own count would be too small).
    # The step donates its state: lower against shapes, carry the live state across variants.
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),
                          state)
    holder = {"s": state}
    compiled_steps = {}  # micro-batch count -> compiled step (each compiled once)

    def compiled_step(n):
      if n not in compiled_steps:
        step = train.make_train_step(net, tx, spec, b, mesh, n)
        compiled_steps[n] = step.lower(shapes, key).compile()
      return compiled_steps[n]

    flops = flops_of(compiled_step(1)) - flops_of(gen.lower(0).compile())
    t_gen = best_of(lambda: gen(0), _REPEATS.value)
    for value in _MICRO.value:
      config.train.microbatch_size = int(value)
      n = train.num_microbatches(config.train, mesh.size)
      compiled = compiled_step(n)

      def run():
        holder["s"], m = compiled(holder["s"], key)
        return m

      t_step = best_of(run, _REPEATS.value)
      tokens = b * 200
      print(f"| {preset} | {b} | {n} x {b // n} | {t_step:.3f} | {tokens / t_step:,.0f} | "
            f"{flops / 1e9:.1f} | "
            f"{flops / t_step / 1e9:.1f} | {flops / t_step / peak:.3f} | {t_gen / t_step:.1%} |",
            flush=True)


if __name__ == "__main__":
  cli.run(main)
