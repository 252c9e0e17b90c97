"""World-model training: jitted data-parallel steps, checkpoints, metrics, resume.

Batches are a pure function of the step (`data.train_batch`) and dropout keys
are `fold_in(seed, step)`, so resuming from a checkpoint continues exactly as
an uninterrupted run would. The batch is generated on the devices, sharded
over the `data` mesh axis; parameters are replicated.
"""

from __future__ import annotations

import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import tqdm
from absl import logging
from flax import traverse_util

from mbalchemy import data
from mbalchemy import model as wm
from mbalchemy import sharding
from mbalchemy.train import losses
from mbalchemy.train import metrics as metrics_lib
from mbalchemy.train import run_config
from mbalchemy.train.run_config import CONFIG_FILE, upgrade_saved_config
from mbalchemy.train import state as state_lib
from mbalchemy.train.validation import evaluate

class NonFiniteLossError(RuntimeError):
  """Training produced a NaN/inf loss or gradient."""


def build(config: ml_collections.ConfigDict):
  """(model, optimizer, dataset spec) of a training config."""
  net = wm.WorldModel(wm.ModelConfig.from_dict(config.model))
  tx = state_lib.make_optimizer(config.train)
  spec = data.DatasetSpec(seed=config.data.seed, level=config.data.level,
                          num_episodes=config.data.num_episodes)
  return net, tx, spec


@functools.partial(jax.jit, static_argnums=(0, 1))
def init_state(net, tx, key, init_from=None) -> state_lib.TrainState:
  """The step-0 `TrainState`, as one compiled program (the optimiser's zeros included); with
  `init_from` (flat parameters from `_source_params`), those in place of the fresh ones."""
  params = wm.init_params(net, key)
  if init_from is not None:
    params = traverse_util.unflatten_dict({**traverse_util.flatten_dict(params), **init_from})
  return state_lib.TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))


def abstract_state(net, tx, mesh):
  """The `TrainState`'s shapes and dtypes, replicated on `mesh`: the target a checkpoint is
  restored onto, traced without running the initialisers."""
  rep = sharding.replicated(mesh)
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep),
                      jax.eval_shape(lambda: init_state(net, tx, jax.random.key(0))))


def loss_parts(net, params, batch: data.Trajectories, dropout_key=None, train_config=None):
  """The training loss and its parts.

  Without a value head: the validation entropy's `total`, and its parts in nats per predicted
  step (`losses.split_nll`). With `ModelConfig.value_head` / `belief_head`, the parts also hold
  `value_mse` (`losses.value_errors` against `batch.values`) / `belief_ce`
  (`losses.belief_errors` against `batch.chemistry`): the loss is `total + value_weight *
  (value_mse + belief_ce)`, or the heads' terms alone with `train.trainable="heads"` (the world
  model frozen; its entropy parts are then not computed).
  """
  c = net.config
  if not (c.value_head or c.belief_head):
    nll = wm.sequence_nll(net, params, batch.obs, batch.rewards, batch.actions,
                          dropout_key=dropout_key)
    parts = losses.split_nll(nll.obs, nll.reward)
    return parts["total"], parts
  if c.value_head and batch.values is None:
    raise ValueError("ModelConfig.value_head=True: the batch needs value targets "
                     "(data.generate(..., value_discount=))")
  if c.belief_head and batch.chemistry is None:
    raise ValueError("ModelConfig.belief_head=True: the batch needs its chemistries "
                     "(generated batches carry them)")
  tc = train_config if train_config is not None else ml_collections.ConfigDict()
  heads_only = tc.get("trainable", "all") == "heads"
  nll, heads = wm.sequence_nll_and_values(net, params, batch.obs, batch.rewards, batch.actions,
                                          dropout_key=dropout_key, detach_values=heads_only)
  extra = {}
  if c.value_head:
    extra["value_mse"] = losses.value_errors(heads["value"], batch.values)[0]
  if c.belief_head:
    extra["belief_ce"] = losses.belief_errors(heads["belief"], batch.chemistry,
                                              c.belief_frame)[0]
  head_loss = sum(extra.values())  # Separate parameters: each head gets only its own term.
  if heads_only:  # The logits are dead code: XLA drops the observation head.
    return head_loss, {"total": head_loss, **extra}
  parts = dict(losses.split_nll(nll.obs, nll.reward), **extra)
  return parts["total"] + tc.get("value_weight", 1.0) * head_loss, parts


# Largest micro-batch (episodes) of the automatic setting on CPU (BUILD.md: paper size, 25 x 10
# episodes vs 250 at once).
CPU_MICROBATCH = 25


def num_microbatches(train_config, num_devices: int = 1) -> int:
  """How many micro-batches a step runs, from `train.microbatch_size` (episodes per micro-batch):

  * 0 or >= batch_size: 1 (the whole batch at once);
  * > 0: batch_size / microbatch_size (it must divide the batch and split over the devices);
  * -1 (auto): on CPU, the largest size <= CPU_MICROBATCH that qualifies (or the whole batch
    if none does): it keeps the working set in cache; on accelerators, the whole batch.
  """
  batch, size = int(train_config.batch_size), int(train_config.get("microbatch_size", -1))
  if size < -1:
    raise ValueError(f"train.microbatch_size={size}: expected -1 (auto), 0 (off) or episodes")
  if size == -1:
    if jax.default_backend() != "cpu":
      return 1
    fits = [d for d in range(num_devices, CPU_MICROBATCH + 1, num_devices) if batch % d == 0]
    size = max(fits, default=0)
  if size == 0 or size >= batch:
    return 1
  if batch % size or size % num_devices:
    raise ValueError(f"train.microbatch_size={size} must divide train.batch_size={batch} and be "
                     f"divisible by the {num_devices} devices (or be 0 / -1)")
  return batch // size


def make_update(net, tx, num_microbatches: int = 1, train_config=None):
  """update(state, batch, key) -> (state, metrics): one Adam step on a batch.

  With `num_microbatches` = n > 1 the loss and its gradient are accumulated over n
  micro-batches of the batch (one after the other in a `lax.scan`), then averaged: the
  same step as on the whole batch (up to float rounding; dropout masks differ), with a
  working set n times smaller. Micro-batch j holds episodes j, j + n, j + 2n, ... so that
  every device keeps its share of the (batch-sharded) rows.
  """

  def grads_and_parts(params, batch, dropout_key):
    def loss_fn(params):
      return loss_parts(net, params, batch, dropout_key, train_config)

    (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    return grads, dict(parts, loss=loss)

  def update(state, batch, key):
    dropout_key = jax.random.fold_in(key, state.step)
    if num_microbatches == 1:
      grads, parts = grads_and_parts(state.params, batch, dropout_key)
    else:
      n = num_microbatches
      # [B, ...] -> [n, B / n, ...]: micro-batch j = episodes j, j + n, ... (the sharded axis
      # stays the episode axis, so no device exchanges rows).
      micro = jax.tree.map(lambda a: jnp.swapaxes(a.reshape((-1, n) + a.shape[1:]), 0, 1), batch)

      def body(acc, xs):
        j, mb = xs
        out = grads_and_parts(state.params, mb, jax.random.fold_in(dropout_key, j))
        return jax.tree.map(jnp.add, acc, out), None

      zeros = jax.tree.map(jnp.zeros_like, jax.eval_shape(grads_and_parts, state.params,
                                                          jax.tree.map(lambda a: a[0], micro),
                                                          dropout_key))
      total, _ = jax.lax.scan(body, zeros, (jnp.arange(n), micro))
      grads, parts = jax.tree.map(lambda a: a / n, total)
    loss = parts.pop("loss")
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p + u, state.params, updates)
    grad_norm = jnp.sqrt(sum(jnp.vdot(g, g) for g in jax.tree.leaves(grads)))
    metrics = dict(parts, grad_norm=grad_norm, finite=jnp.isfinite(loss) & jnp.isfinite(grad_norm))
    return state_lib.TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics

  return update


def make_train_step(net, tx, spec: data.DatasetSpec, batch_size: int, mesh,
                    num_microbatches: int = 1, train_config=None):
  """Jitted step(state, key) that generates its batch on the devices (see `make_update`);
  with a value head, the batch carries its value targets."""
  if batch_size % mesh.size:
    raise ValueError(f"batch_size={batch_size} must be divisible by the {mesh.size} devices")
  update = make_update(net, tx, num_microbatches, train_config)
  sharded = sharding.batch_sharded(mesh)
  value_discount = net.config.value_discount if net.config.value_head else None  # Targets.

  def step(state, key):
    indices = jax.lax.with_sharding_constraint(data.train_indices(spec, state.step, batch_size), sharded)
    batch = data.generate(spec.split_key(data.TRAIN), indices, spec.env_params, value_discount)
    batch = jax.lax.with_sharding_constraint(batch, sharded)
    return update(state, batch, key)

  rep = sharding.replicated(mesh)
  return jax.jit(step, in_shardings=(rep, rep), out_shardings=(rep, rep), donate_argnums=0)


def make_file_train_step(net, tx, mesh, num_microbatches: int = 1):
  """Jitted step(state, batch, key) for batches read from files."""
  rep, sharded = sharding.replicated(mesh), sharding.batch_sharded(mesh)
  return jax.jit(make_update(net, tx, num_microbatches), in_shardings=(rep, sharded, rep),
                 out_shardings=(rep, rep),
                 donate_argnums=0)


# ------------------------------------------------------------------ the training loop


@functools.lru_cache(maxsize=8)
def _compiled_step(config_json: str, mesh):
  """The jitted step of a config, cached so that a resumed run in the same process reuses it."""
  config = ml_collections.ConfigDict(json.loads(config_json))
  net, tx, spec = build(config)
  n = num_microbatches(config.train, mesh.size)
  if config.data.source == "generate":
    return make_train_step(net, tx, spec, config.train.batch_size, mesh, n, config.train)
  if config.data.source == "files":
    if net.config.value_head or net.config.belief_head:
      raise ValueError("model.value_head / belief_head need data.source='generate' (their "
                       "targets come from the simulator's states, which files do not hold)")
    return make_file_train_step(net, tx, mesh, n)
  raise ValueError(f"config.data.source={config.data.source!r}: expected 'generate' or 'files'")


def checkpoint_manager(workdir: str, config=None) -> ocp.CheckpointManager:
  keep = config.train.keep_checkpoints if config is not None else None
  options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
  return ocp.CheckpointManager(os.path.join(os.path.abspath(workdir), "checkpoints"), options=options)


def restore_params(workdir: str, config=None, step: int | None = None):
  """(net, params, step) of a run's checkpoint (latest by default): the `WorldModel` of its
  saved config, its parameters and the checkpoint's step; clear errors if missing."""
  ckpt_dir = os.path.join(os.path.abspath(workdir), "checkpoints")
  if not os.path.isdir(ckpt_dir):
    raise FileNotFoundError(f"no checkpoints under {workdir} (expected {ckpt_dir})")
  if config is None:
    config = ml_collections.ConfigDict(saved_config(workdir))
  net, tx, _ = build(config)
  mngr = checkpoint_manager(workdir)
  step = mngr.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f"{ckpt_dir} holds no checkpoint")
  # Restore onto this process's devices (replicated), whatever device count saved it: a run
  # trained on 2 devices is evaluated on 1 (without a target sharding orbax refuses the
  # "topology mismatch").
  restored = restore_checkpoint(mngr, step, abstract_state(net, tx, sharding.data_mesh()),
                                config)
  return net, restored.params, step


def saved_config(workdir: str) -> dict:
  """The config a run was trained with (its config.json), upgraded to today's fields."""
  return upgrade_saved_config(read_json_file(os.path.join(workdir, CONFIG_FILE), "the run's config"))


def read_json_file(path: str, what: str):
  """A JSON file of a run; a corrupt one is a ValueError naming it and what to do."""
  try:
    with open(path) as f:
      return json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ValueError(f"{path}: {what} is corrupt or truncated ({e}); restore it (e.g. from git "
                     "or a copy of the run)") from e


def restore_checkpoint(mngr, step: int, target, config):
  """`mngr.restore(step)` onto `target`'s structure; an error names the checkpoint and what to
  do (another config: use the run's own; damaged: delete it to fall back on the one before)."""
  try:
    return mngr.restore(step, args=ocp.args.StandardRestore(target))
  except Exception as e:  # Orbax raises several types for mismatches and damaged files.
    others = [s for s in mngr.all_steps() if s != step]
    fallback = (f"if it is damaged (a run killed while saving, a truncated copy), delete "
                f"{mngr.directory}/{step} and the run resumes from step {max(others)}"
                if others else "it is the run's only checkpoint: restore it from a copy")
    model = config.model.to_dict() if hasattr(config.model, "to_dict") else config.model
    raise ValueError(f"checkpoint {mngr.directory}/{step} could not be restored: either it was "
                     f"saved by another model config (this one: {model}) or it is damaged; "
                     f"{fallback} ({type(e).__name__}: {str(e)[:300]})") from e


def _source_params(abstract_params, source: str):
  """Run `source`'s latest parameters, checked against this model's (`abstract_params`, shapes
  only, so that a mismatch is refused before anything compiles): the same names and shapes
  wherever `source` has them (e.g. a trained world model, under a new value head)."""
  _, loaded, step = restore_params(source)
  flat, src = traverse_util.flatten_dict(abstract_params), traverse_util.flatten_dict(loaded)
  missing = sorted("/".join(k) for k in src if k not in flat)
  wrong = sorted("/".join(k) for k in src if k in flat and flat[k].shape != src[k].shape)
  if missing or wrong:
    raise ValueError(f"train.init_from={source!r}: its parameters {missing or wrong} are not in "
                     "this model or have other shapes; expected the same architecture (plus new "
                     "heads)")
  logging.info("initialising %d of %d parameter arrays from %s (step %d)", len(src), len(flat),
               source, step)
  return src


def train(config: ml_collections.ConfigDict, workdir: str, *, mesh=None, progress: bool = True,
          stop_at: int | None = None) -> state_lib.TrainState:
  """Trains (or resumes) a world model in `workdir`.

  Args:
    config: a training config (see `configs/world_model.py`).
    workdir: run directory (config.json, metrics.jsonl, checkpoints/).
    mesh: device mesh (default: all devices on one `data` axis).
    progress: show a progress bar.
    stop_at: stop after this step (simulates an interruption in tests).

  Returns:
    The final TrainState.

  Raises:
    NonFiniteLossError: on a NaN/inf loss; the last good checkpoint is kept.
  """
  os.makedirs(workdir, exist_ok=True)
  saved_config = run_config.check_resumable(workdir, config)
  mesh = mesh or sharding.data_mesh()
  net, tx, spec = build(config)
  tc = config.train
  key = jax.random.key(tc.seed)
  k_init, k_train = jax.random.split(key)
  mngr = checkpoint_manager(workdir, config)
  if mngr.latest_step() is not None:  # Resumed: the initialisers need not run.
    state = restore_checkpoint(mngr, mngr.latest_step(), abstract_state(net, tx, mesh), config)
    logging.info("resumed from step %d", int(state.step))
  else:
    src = (_source_params(abstract_state(net, tx, mesh).params, tc.init_from)
           if tc.get("init_from", "") else None)
    state = jax.device_put(init_state(net, tx, k_init, src), sharding.replicated(mesh))
  start = int(state.step)
  if saved_config is not None:
    run_config.check_schedule_history(saved_config, config, start)
  run_config.write_config(workdir, config)
  metrics_lib.truncate(workdir, start)

  step_fn = _compiled_step(config.to_json_best_effort(), mesh)
  if config.data.source == "generate":
    next_step = lambda s: step_fn(s, k_train)
  else:
    files = data.FileDataset(config.data.files_dir)
    next_step = lambda s: step_fn(s, files.train_batch(int(s.step), tc.batch_size), k_train)

  end = tc.num_steps if stop_at is None else min(stop_at, tc.num_steps)
  bar = tqdm.tqdm(total=tc.num_steps, initial=start, desc="train", unit="step", disable=not progress,
                  dynamic_ncols=True)
  # Metrics stay on the devices until a step that logs, evaluates or checkpoints (a fetch per
  # step would stall an accelerator's queue); they are checked for NaN there, before any
  # checkpoint is written, so the last checkpoint is always a good one.
  window, pending, t0 = [], [], time.perf_counter()
  for step in range(start, end):
    state, metrics = next_step(state)
    pending.append(metrics)
    done = step + 1
    logs = done % tc.log_every == 0 or done == end
    evaluates = tc.eval_every and (done % tc.eval_every == 0 or done == tc.num_steps)
    if logs or evaluates or done % tc.checkpoint_every == 0:
      for i, m in enumerate(jax.device_get(pending)):
        if not m["finite"]:
          bar.close()
          mngr.wait_until_finished()
          raise NonFiniteLossError(
              f"non-finite loss/gradient at step {done - len(pending) + i + 1} (loss "
              f"{m['total']}, grad norm {m['grad_norm']}); stopped. Last good checkpoint: step "
              f"{mngr.latest_step()} in {workdir}/checkpoints. Out-of-vocabulary inputs also "
              "give NaN.")
        window.append(m)
      pending = []
    if logs:
      dt = time.perf_counter() - t0
      record = {"step": done, "split": "train", "steps_per_s": len(window) / dt,
                **{k: float(np.mean([m[k] for m in window])) for k in metrics_lib.LOGGED if k in window[0]}}
      metrics_lib.append(workdir, record)
      bar.set_postfix({k: f"{record[k]:.3f}" for k in ("total", "chemistry", "value_mse", "belief_ce")
                       if k in record})
      window, t0 = [], time.perf_counter()
    if evaluates:
      ev = evaluate(net, state.params, spec, tc.eval_episodes, tc.eval_batch_size)
      metrics_lib.append(workdir, {"step": done, "split": "validation", **ev})
      logging.info("step %d validation %s (chemistry by trial %s)", done,
                   {k: round(v, 4) for k, v in ev.items() if k != "by_trial"},
                   np.round(ev["by_trial"]["chemistry"], 4).tolist())
    if done % tc.checkpoint_every == 0 or done == end:
      mngr.save(done, args=ocp.args.StandardSave(state))
    bar.update(1)
  bar.close()
  mngr.wait_until_finished()
  return state
