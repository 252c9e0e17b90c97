"""Benchmark: simulator throughput (jit + vmap + scan, uniform random actions).

Prints env steps/s for batch sizes 1 ... 16384 in three modes, best of
--repeats runs (the machine is shared: compare ratios within one run):

* `step`: `vmap(step)` only, no resets (episodes run past their end as no-ops);
* `auto_reset`: `batched_auto_reset_step` (resets when an episode ends);
* `episodes`: the data-generation layout, reset + one 200-step scan per batch.

Then the wall time to roll out --episodes full episodes (default 10^6) in
`episodes` mode at the best batch size.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy import env as aenv
from mbalchemy.env import wrappers

_BATCHES = flags.DEFINE_list("batch_sizes", ["1", "16", "256", "1024", "4096", "16384"], "Batch sizes.")
_STEPS = flags.DEFINE_integer("steps", 400, "Scan length per measured call (step / auto_reset modes).")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed calls per setting; the best is reported.")
_EPISODES = flags.DEFINE_integer("episodes", 1_000_000, "Episodes for the full-rollout timing.")
_LEVEL = flags.DEFINE_string("level", aenv.DEFAULT_LEVEL, "Level name.")


def make_runner(mode: str, batch: int, steps: int, params):
  """A jitted function key -> checksum that runs `steps` steps of `batch` envs."""
  vstep = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))
  vreset = jax.vmap(aenv.reset, in_axes=(0, None))

  def actions(key, t):
    return jax.random.randint(jax.random.fold_in(key, t), (batch,), 0, params.num_actions)

  @jax.jit
  def run(key):
    k_reset, k_act, k_auto = jax.random.split(key, 3)
    _, states = vreset(jax.random.split(k_reset, batch), params)

    def body(carry, t):
      states, acc = carry
      a = actions(k_act, t)
      if mode == "auto_reset":
        obs, states, r, _, _ = wrappers.batched_auto_reset_step(
            jax.random.fold_in(k_auto, t), states, a, params)
      else:
        obs, states, r, _, _ = vstep(None, states, a, params)
      return (states, acc + r.sum() + obs[:, 0].sum()), None

    (_, acc), _ = jax.lax.scan(body, (states, 0.0), jnp.arange(steps))
    return acc

  return run


def make_episode_runner(batch: int, params):
  """Reset + one full episode for `batch` envs (data-generation layout)."""
  vstep = jax.vmap(aenv.step, in_axes=(None, 0, 0, None))
  vreset = jax.vmap(aenv.reset, in_axes=(0, None))

  @jax.jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    obs, states = vreset(jax.random.split(k_reset, batch), params)

    def body(carry, t):
      states, acc = carry
      a = jax.random.randint(jax.random.fold_in(k_act, t), (batch,), 0, params.num_actions)
      obs, states, r, _, _ = vstep(None, states, a, params)
      return (states, acc + r.sum() + obs[:, 0].sum()), None

    (_, acc), _ = jax.lax.scan(body, (states, 0.0), jnp.arange(aenv.EPISODE_LENGTH))
    return acc

  return run


def best_time(fn, repeats: int) -> float:
  fn(jax.random.key(0)).block_until_ready()  # Compile.
  times = []
  for i in range(repeats):
    start = time.perf_counter()
    fn(jax.random.key(i + 1)).block_until_ready()
    times.append(time.perf_counter() - start)
  return min(times)


def main(argv):
  del argv
  params = aenv.make_params(_LEVEL.value)
  print(f"jax {jax.__version__}, devices {jax.devices()}, level {params.level}")
  print("| batch | step (steps/s) | auto_reset (steps/s) | episodes (steps/s) |")
  print("|---:|---:|---:|---:|")
  best = (0.0, 1)
  for b in map(int, _BATCHES.value):
    steps = _STEPS.value if b >= 256 else max(_STEPS.value, 4000 // b)
    rates = []
    for mode in ("step", "auto_reset"):
      rates.append(b * steps / best_time(make_runner(mode, b, steps, params), _REPEATS.value))
    episode_rate = b * aenv.EPISODE_LENGTH / best_time(make_episode_runner(b, params), _REPEATS.value)
    rates.append(episode_rate)
    best = max(best, (episode_rate, b))
    print(f"| {b} | {rates[0]:,.0f} | {rates[1]:,.0f} | {rates[2]:,.0f} |", flush=True)

  b = best[1]
  run = make_episode_runner(b, params)
  run(jax.random.key(0)).block_until_ready()
  calls = -(-_EPISODES.value // b)
  start = time.perf_counter()
  for i in range(calls):
    out = run(jax.random.key(i))
  out.block_until_ready()
  wall = time.perf_counter() - start
  print(f"\n{calls * b:,} full episodes ({calls * b * aenv.EPISODE_LENGTH:,} steps) at batch {b}: "
        f"{wall:.1f} s wall ({calls * b * aenv.EPISODE_LENGTH / wall:,.0f} steps/s)")


if __name__ == "__main__":
  cli.run(main)
