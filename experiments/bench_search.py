"""Benchmark of the tree search with the learned world model (tree KV cache) vs mctx, and of the
same search with the exact Bayesian model and the oracle model.

  python experiments/bench_search.py                       # B = 1, 16, 64; E = 100, 1250
  python experiments/bench_search.py --batch_sizes=1,16,64,250 --expansions=100,1250
  python experiments/bench_search.py --nomctx --batch_sizes=16 --expansions=100
  python experiments/bench_search.py --root_capacity=125    # the planner's 4 root buckets
  python experiments/bench_search.py --checkpoint=artifacts/cpu_world_model_icl --nomctx \
      --batch_sizes=64 --expansions=1250                   # a trained model beside the Bayes one
  python experiments/bench_search.py --checkpoint=artifacts/cpu_world_model_icl_belief --nomctx \
      --models=learned --batch_sizes=20 --expansions=250 --trace_ops=25   # its costliest ops

For each batch size B (searches in lockstep) and budget E (expansions per
search), with the paper-size Transformer (random weights; or a trained checkpoint with
--checkpoint, its outcome memory, heads and --search.leaf_value included, from the roots of real
validation histories), K = 3 and a root
history of --root_length tokens (cache padded to --root_capacity slots). The B
searches are split over the local devices (`--devices`; on CPU,
`cpu_devices` makes one device per core), ours and mctx alike:

* ours: `mbalchemy.search.sharded_search` with `learned_model` (each chance node
  stores its token's KV; attention over root cache + gathered ancestors);
* mctx: `mctx.stochastic_muzero_policy` with the same model and E simulations.
  mctx's recurrent functions only see a node's own embedding, so the embedding
  must carry the KVs of the whole path (D tokens) and every node stores it (twice:
  state and afterstate embeddings). Each mctx simulation runs the model once
  (its wrapper evaluates both recurrent functions at every simulation).

* bayes / oracle (`--models`): `search.models.bayes_model` (2,048 particles, `--bayes_capacity`) and
  `search.models.true_chemistry_model` on B fresh episodes of the default level (t = 0: the Bayes model's
  largest posterior), reported as a second table with their speed relative to ours.

Reports expansions (mctx: simulations) per second = B * E / wall, the time of one
expansion step of the batch (wall / E), the ratio of that time at the largest
vs the smallest E, and bytes per node. Compilation is excluded (ahead-of-time
`lower().compile()`); one timed run per cell (--repeats for more, best kept).
mctx runs at the budgets --mctx_expansions only (default 100: its time per
simulation grows with the size of its tree, so E = 1250 takes minutes), and
cells whose tree would exceed --mctx_max_gb are skipped.
"""

from __future__ import annotations

import cpu_devices  # noqa: F401  (first: one XLA CPU device per core)

import dataclasses
import functools
import os
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)
import op_profile  # a profiler trace read back as a table of ops
import search_flags  # --search=configs/search.py:<preset>
from jax.sharding import Mesh

from mbalchemy import model as wm
from mbalchemy import search as S
from mbalchemy.env import constants
from mbalchemy.model import testing
from mbalchemy.search.models import learned
from mbalchemy.search.models import learned_belief
from mbalchemy.search.models import learned_mctx
from mbalchemy.search import models as M

_BATCH_SIZES = flags.DEFINE_list("batch_sizes", ["1", "16", "64"], "Batch sizes B.")
_EXPANSIONS = flags.DEFINE_list("expansions", ["100", "1250"], "Expansions per search E.")
_ROOT_LENGTH = flags.DEFINE_integer("root_length", 100, "Tokens in the root history (< 200).",
                                    lower_bound=0, upper_bound=constants.EPISODE_LENGTH - 1)
_ROOT_CAPACITY = flags.DEFINE_integer(
    "root_capacity", constants.EPISODE_LENGTH, "Slots of the root context the attention reads "
    "(`search.models.truncate_root`); the planner's 4 root buckets read 125 on average over an "
    "episode, 1 bucket reads 200.", lower_bound=1, upper_bound=constants.EPISODE_LENGTH)
_MAX_DEPTH = flags.DEFINE_integer("max_depth", learned.DEFAULT_MAX_DEPTH, "Path length D.")
_MCTX = flags.DEFINE_bool("mctx", True, "Also run mctx.stochastic_muzero_policy.")
_MCTX_EXPANSIONS = flags.DEFINE_list(
    "mctx_expansions", ["100"], "Budgets at which mctx runs too (its time per simulation "
    "grows with the tree: E = 1250 takes minutes even at B = 1).")
_MCTX_MAX_GB = flags.DEFINE_float("mctx_max_gb", 3.0, "Skip mctx cells whose tree is larger.")
_MODELS = flags.DEFINE_multi_enum("models", ["learned", "bayes", "oracle"],
                                  ["learned", "bayes", "oracle"], "Search models to time.")
_CAPACITY = flags.DEFINE_integer("bayes_capacity", 2048, "Particles of the Bayes model.",
                                 lower_bound=32)
_REPEATS = flags.DEFINE_integer("repeats", 1, "Timed runs per cell (best kept).", lower_bound=1)
_DTYPE = flags.DEFINE_enum("dtype", "float32", ["float32", "bfloat16"], "Model dtype.")
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "Time this trained world model (a training "
                                  "workdir) instead of the paper-size one with random weights.")
_SEARCH = search_flags.define()  # Every model's search (a value / belief head for the
# learned model's "learned" / "revealed" leaf values).
_PROFILE = flags.DEFINE_bool("profile", False, "Also time the parts of one learned expansion "
                              "(token step, sampler, children's memories, leaf values) for each B, "
                              "on one device.")
_TRACE_OPS = flags.DEFINE_integer(
    "trace_ops", 0, "After timing each learned cell, trace one more search with the profiler and "
    "print its N costliest ops by self time, with their JAX source (`op_profile`); 0: no trace.",
    lower_bound=0)
_DEVICES = flags.DEFINE_integer("devices", None, "Split the B searches over at most this many "
                                "local devices (default: all; the largest count dividing B).",
                                lower_bound=1)


def _root(net, params, batch, root_length, real=False):
  """Root of B random histories (`real`: validation episodes of the default level, as a
  trained model needs): RootContext (cache of 200), last (obs, reward), and the outcome memory
  after the last observation (None without the switch)."""
  if real:
    from mbalchemy import data  # pylint: disable=import-outside-toplevel
    b = data.validation_batch(data.DatasetSpec(), 0, batch)
    prefill = jax.jit(functools.partial(wm.prefill, net, max_len=constants.EPISODE_LENGTH))
    _, cache = prefill(params, b.obs[:, :root_length], b.rewards[:, :root_length],
                       b.actions[:, :root_length])
    root = learned.learned_root(cache, b.obs[:, root_length], b.rewards[:, root_length])
    return root.context, root.payload.obs, root.payload.reward, root.payload.memory
  obs, rew, act = testing.random_batch(0, batch, max(root_length, 1))
  if root_length == 0:
    context = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape),
                           learned.init_root_context(net))
  else:
    prefill = jax.jit(functools.partial(wm.prefill, net, max_len=constants.EPISODE_LENGTH))
    _, cache = prefill(params, obs[:, :root_length], rew[:, :root_length], act[:, :root_length])
    context = jax.jit(learned.root_context)(cache)
  return context, obs[:, root_length], rew[:, root_length], None


def _timed(compiled, args, repeats):
  best = float("inf")
  out = None
  for _ in range(repeats):
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    best = min(best, time.perf_counter() - start)
  return best, out


def _tree_bytes(tree, batch, num_nodes):
  return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree)) / (batch * num_nodes)


# ---------------------------------------------------------------------------- ours


def mesh_for(batch: int, max_devices: int) -> Mesh:
  """The first d local devices, d the largest divisor of `batch` that is <= max_devices."""
  count = max(d for d in range(1, min(max_devices, jax.local_device_count()) + 1) if batch % d == 0)
  return Mesh(np.asarray(jax.local_devices()[:count]), ("data",))


def bench_ours(net, params, context, obs, rew, config, num_expansions, repeats, mesh,
               memory=None, belief_particles=0):
  root = learned.learned_root(context, obs, rew, memory)
  leaf = config.leaf_value if config.leaf_value in ("learned", "revealed") else None
  if belief_particles:  # The root's particles, drawn once per search (untimed).
    root = jax.jit(learned_belief.with_belief_particles, static_argnums=(0, 4))(
        net, params, jax.random.key(2), root, belief_particles)
  model = learned.learned_model(net, distinct_only=False, leaf_values=leaf,  # All 40 actions.
                                belief_particles=belief_particles)
  fn = jax.jit(S.sharded_search, static_argnames=("model", "config", "num_expansions", "mesh"))
  args = (params, jax.random.key(0), root)
  compiled = fn.lower(*args, model=model, config=config, num_expansions=num_expansions,
                      mesh=mesh).compile()
  wall, out = _timed(lambda *a: compiled(*a), args, repeats)
  if _TRACE_OPS.value:
    with tempfile.TemporaryDirectory() as trace_dir:
      with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        jax.block_until_ready(compiled(*args))
      stats = op_profile.self_times(op_profile.read_events(trace_dir))
    print(f"# ops of one traced search, B={jnp.shape(obs)[0]} E={num_expansions}:\n"
          + op_profile.top_ops_table(stats, op_profile.op_names(compiled.as_text()),
                                     _TRACE_OPS.value) + "\n", flush=True)
  sizes = S.bytes_per_expansion(out.tree)
  depth = int(np.asarray(out.tree.decision_depth).max())
  return wall, sizes, depth


def bench_simulator_models(name, batch, num_expansions, repeats, mesh, capacity):
  """Times `sharded_search` with the Bayes or the oracle model from B fresh episodes."""
  from mbalchemy import env as aenv  # pylint: disable=import-outside-toplevel
  env_params = aenv.make_params()
  obs, states = jax.vmap(aenv.reset, in_axes=(0, None))(
      jax.random.split(jax.random.key(0), batch), env_params)
  config = search_flags.read(_SEARCH).config
  if config.leaf_value == "learned":  # The simulator models' own values in its place.
    config = dataclasses.replace(config, leaf_value="revealed")
  discount = S.values.model_value_discount(config)
  if name == "bayes":
    params = M.bayes_params(env_params)
    masks = jax.vmap(lambda o: M.posterior.prior_mask(params, o))(obs)
    root = M.bayes_root(params, jax.random.key(1), masks, obs, jnp.zeros((batch,), jnp.int32),
                        capacity)
    model = M.bayes_model(env_params, True, discount)
  else:
    params, root = (), M.true_chemistry_root(states)
    model = M.true_chemistry_model(env_params, True, discount)
  fn = jax.jit(S.sharded_search, static_argnames=("model", "config", "num_expansions", "mesh"))
  args = (params, jax.random.key(0), root)
  compiled = fn.lower(*args, model=model, config=config, num_expansions=num_expansions,
                      mesh=mesh).compile()
  jax.block_until_ready(compiled(*args))  # Untimed: the first run also allocates.
  wall, out = _timed(lambda *a: compiled(*a), args, repeats)
  return wall, S.bytes_per_expansion(out.tree)["per_expansion"]


def profile_expansion(net, params, context, obs, rew, memory, config, repeats):
  """ms per lockstep expansion of B searches (one device) for each part of a learned expansion
  at the root, each jitted and timed on its own: the token step (attention over the root
  context), the sampler (the observation head's 39-step loop, K draws), the K children's
  outcome memories, and the leaf values (`config.leaf_value`)."""
  from mbalchemy.model import memory as memory_lib  # pylint: disable=import-outside-toplevel
  from mbalchemy.model.world_model import WorldModel  # pylint: disable=import-outside-toplevel
  batch, k = obs.shape[0], config.num_samples
  root = learned.learned_root(context, obs, rew, memory)
  action = jnp.full((batch,), 20, jnp.int32)  # Stone 1 into potion 5: legal at most roots.
  anc = jnp.zeros((batch, config.path_length) + net.config.token_kv_shape,
                  jnp.dtype(net.config.dtype))
  mask = jnp.zeros((batch, config.path_length), bool)
  table = (None if memory is None else jax.vmap(memory_lib.unpack)(root.payload.memory))
  tok = root.payload

  def step(p):
    return jax.vmap(lambda c, o, r, a, an, m, t: learned.tree_step(
        net, p, o, r, a, c, an, m, jnp.int32(0), t))(
            root.context, tok.obs, tok.reward, action, anc, mask, table)

  e, _ = jax.jit(step)(params)
  keys = jax.random.split(jax.random.key(0), batch)
  sample = lambda p: jax.vmap(lambda kk, ee, o, a, t: wm.sample_next(
      net, p, kk, ee, k, obs=o, action=a, memory=t))(keys, e, tok.obs, action, table)
  child_obs, _ = jax.jit(sample)(params)
  parts = {"token step": (step, (params,)), "sampler (K draws)": (sample, (params,))}
  if memory is not None:
    parts["children's memories"] = (lambda w, o: jax.vmap(lambda ww, oo, a, co, t: memory_lib.pack(
        memory_lib.update_ids(ww, oo, a, co, t)))(w, o, action, child_obs, root.step + 1),
                                    (tok.memory, tok.obs))
  if config.leaf_value == "learned":
    parts["value head"] = (lambda p: net.apply(
        p, jnp.broadcast_to(e[:, None], (batch, k) + e.shape[1:]), child_obs,
        jnp.zeros(child_obs.shape[:2] + (memory_lib.MEMORY_SIZE,)), (root.step + 1)[:, None],
        method=WorldModel.value), (params,))
  if config.leaf_value == "revealed":  # One belief draw per child, priced by the optimum.
    from mbalchemy.env import optimum  # pylint: disable=import-outside-toplevel
    from mbalchemy.model import belief  # pylint: disable=import-outside-toplevel

    def revealed(p):
      logits = net.apply(p, jnp.broadcast_to(e[:, None], (batch, k) + e.shape[1:]), child_obs,
                         jnp.zeros(child_obs.shape[:2] + (memory_lib.MEMORY_SIZE,)),
                         (root.step + 1)[:, None], method=WorldModel.belief)
      draw = lambda lg, kk, o, t: optimum.trial_value(belief.state_showing(
          belief.draw(lg, kk, net.config.belief_frame), kk, wm.decode_obs(o), t), 0.99)
      return jax.vmap(jax.vmap(draw, in_axes=(0, 0, 0, None)))(
          logits, jax.random.split(jax.random.key(1), (batch, k)), child_obs, root.step + 1)

    parts["belief draws + trial optimum"] = (revealed, (params,))
  out = {}
  for name, (fn, args) in parts.items():
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    out[name] = 1e3 * _timed(lambda *a: compiled(*a), args, max(repeats, 3))[0]
  return out


# ---------------------------------------------------------------------------- mctx


def bench_mctx(net, params, context, obs, rew, config, num_expansions, repeats, mesh):
  batch = obs.shape[0]
  policy = learned_mctx.policy_fn(net, config)
  if mesh.size > 1:  # Split like ours: each device runs its share of the searches.
    policy = learned_mctx.sharded_policy_fn(policy, mesh)
  root_state = learned_mctx.root_state(net, config, obs, rew)
  fn = jax.jit(policy, static_argnames="num_simulations")
  args = ((params, context), jax.random.key(0), root_state)
  compiled = fn.lower(*args, num_simulations=num_expansions).compile()
  wall, out = _timed(lambda *a: compiled(*a), args, repeats)
  node_bytes = _tree_bytes(out.search_tree, batch, num_expansions + 1)
  return wall, node_bytes


# ---------------------------------------------------------------------------- main


def mctx_available() -> bool:
  """Whether the optional mctx baseline can run; prints one line naming the extra if not."""
  if not learned_mctx.available():
    print(f"# {learned_mctx.MISSING}", flush=True)
    return False
  return True


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  use_mctx = _MCTX.value and mctx_available()
  if _ROOT_LENGTH.value > _ROOT_CAPACITY.value:
    raise app.UsageError(f"--root_length={_ROOT_LENGTH.value} exceeds --root_capacity="
                         f"{_ROOT_CAPACITY.value}")
  batch_sizes = [int(b) for b in _BATCH_SIZES.value]
  budgets = sorted(int(e) for e in _EXPANSIONS.value)
  if _CHECKPOINT.value:
    from mbalchemy import train  # pylint: disable=import-outside-toplevel
    net, params, step = train.restore_params(_CHECKPOINT.value)
    what = f"checkpoint {_CHECKPOINT.value} (step {step})"
  else:
    net = wm.WorldModel(wm.ModelConfig(dtype=_DTYPE.value))
    params = testing.random_params(net)
    what = "paper-size model (random weights)"
  setup = search_flags.read(_SEARCH)
  config = dataclasses.replace(setup.config, max_depth=_MAX_DEPTH.value)
  if use_mctx and (net.config.outcome_memory or net.config.copy_edit_head):
    print("# mctx skipped: its wrapper carries no outcome memory", flush=True)
    use_mctx = False
  print(f"# bench_search: {what} ({net.config.num_layers} layers, d={net.config.d_model},"
        f" token KV {net.config.token_kv_bytes()} B), K={config.num_samples},"
        f" D={config.path_length}, leaf value {config.leaf_value}"
        + (f" ({setup.belief_particles} belief particles)" if setup.belief_particles else "") + ","
        f" root length {_ROOT_LENGTH.value} (capacity {_ROOT_CAPACITY.value}), {os.cpu_count()} CPUs, "
        f"{jax.local_device_count()} {jax.default_backend()} devices, load average "
        f"{os.getloadavg()[0]:.1f} at start", flush=True)
  rows, other_rows = [], []
  for batch in batch_sizes:
    mesh = mesh_for(batch, _DEVICES.value or jax.local_device_count())
    for name in [m for m in ("bayes", "oracle") if m in _MODELS.value]:
      for num in budgets:
        wall, nbytes = bench_simulator_models(name, batch, num, _REPEATS.value, mesh,
                                              _CAPACITY.value)
        other_rows.append({"model": name, "B": batch, "E": num, "rate": batch * num / wall,
                           "step_ms": 1e3 * wall / num, "bytes": nbytes})
        print(f"{name}  B={batch} E={num}: {batch * num / wall:.0f} exp/s", flush=True)
    if "learned" not in _MODELS.value:
      continue
    context, obs, rew, memory = _root(net, params, batch, _ROOT_LENGTH.value,
                                      real=bool(_CHECKPOINT.value))
    context = learned.truncate_root(context, _ROOT_CAPACITY.value)  # ours and mctx alike
    if _PROFILE.value:
      parts = profile_expansion(net, params, context, obs, rew, memory, config, _REPEATS.value)
      total = sum(parts.values())
      print(f"profile B={batch} (one device, ms per lockstep expansion): " + ", ".join(
          f"{k} {v:.2f} ({v / total:.0%})" for k, v in parts.items()), flush=True)
    for num in budgets:
      wall, sizes, depth = bench_ours(net, params, context, obs, rew, config, num, _REPEATS.value,
                                      mesh, memory, setup.belief_particles)
      row = {"B": batch, "E": num, "devices": mesh.size, "ours_s": wall,
             "ours_rate": batch * num / wall,
             "ours_step_ms": 1e3 * wall / num, "ours_bytes": sizes["per_expansion"],
             "depth": depth}
      print(f"ours  B={batch} E={num}: {row['ours_rate']:.0f} exp/s "
            f"({row['ours_step_ms']:.2f} ms per expansion step), max depth {depth}", flush=True)
      mctx_gb = batch * (num + 1) * learned_mctx.node_bytes(net, config) / 2**30
      mctx_budgets = [int(e) for e in _MCTX_EXPANSIONS.value]
      if use_mctx and num in mctx_budgets and mctx_gb <= _MCTX_MAX_GB.value:
        mwall, mbytes = bench_mctx(net, params, context, obs, rew, config, num, _REPEATS.value,
                                   mesh)
        row.update(mctx_rate=batch * num / mwall, mctx_step_ms=1e3 * mwall / num,
                   mctx_bytes=mbytes)
        print(f"mctx  B={batch} E={num}: {row['mctx_rate']:.0f} sims/s", flush=True)
      elif use_mctx and num in mctx_budgets:
        row["mctx_skip"] = f"skipped ({mctx_gb:.1f} GB tree)"
      rows.append(row)
  print(f"# load average {os.getloadavg()[0]:.1f} at end\n")
  if rows:
    print(markdown_table(rows, budgets))
  if other_rows:
    print("\n" + models_table(other_rows, rows))


def models_table(other_rows, learned_rows) -> str:
  """The Bayes and oracle rows, with their rate relative to the learned model's cell."""
  learned_rate = {(r["B"], r["E"]): r["ours_rate"] for r in learned_rows}
  lines = ["| model | B | E | exp/s | ms/exp step | bytes/expansion | × learned model |",
           "|---|---:|---:|---:|---:|---:|---:|"]
  for r in other_rows:
    ref = learned_rate.get((r["B"], r["E"]))
    ratio = f"{r['rate'] / ref:.1f}×" if ref else "–"
    lines.append(f"| {r['model']} | {r['B']} | {r['E']} | {r['rate']:.0f} | {r['step_ms']:.2f} | "
                 f"{r['bytes']} | {ratio} |")
  return "\n".join(lines)


def markdown_table(rows, budgets) -> str:
  base = {r["B"]: r["ours_step_ms"] for r in rows if r["E"] == budgets[0]}
  lines = ["| B | E | devices | ours exp/s | ours ms/exp step | × step time vs E=" + str(budgets[0])
           + " | bytes/expansion (ours) | mctx sims/s | mctx bytes/node | ours / mctx |",
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
  for r in rows:
    ratio = r["ours_step_ms"] / base[r["B"]] if r["B"] in base else float("nan")
    if "mctx_rate" in r:
      mctx_cols = (f"{r['mctx_rate']:.0f} | {r['mctx_bytes'] / 1024:.0f} KiB | "
                   f"{r['ours_rate'] / r['mctx_rate']:.1f}×")
    else:
      mctx_cols = f"{r.get('mctx_skip', '–')} | – | –"
    lines.append(f"| {r['B']} | {r['E']} | {r['devices']} | {r['ours_rate']:.0f} | {r['ours_step_ms']:.2f} | "
                 f"{ratio:.2f} | {r['ours_bytes']} | {mctx_cols} |")
  return "\n".join(lines)


if __name__ == "__main__":
  cli.run(main)
