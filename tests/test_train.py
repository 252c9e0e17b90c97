"""Training: loss split, resume == uninterrupted, NaN stop, config mismatch, 4 devices == 1."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from configs.world_model import get_config
from mbalchemy import data, train
from tests.conftest import ROOT, assert_trained_params_close, fast_compile_env


def smoke(num_steps=4, **train_overrides):
  c = get_config("smoke")
  c.train.update(num_steps=num_steps, checkpoint_every=2, log_every=1, eval_every=0, **train_overrides)
  return c


def test_split_parts_add_up_and_select_the_right_entries():
  obs = jnp.zeros((2, 200, 39)).at[:, 19, 0].set(1.0).at[:, 5, 3].set(2.0).at[:, 5, 4].set(4.0)
  reward = jnp.zeros((2, 200)).at[:, 7].set(8.0)
  parts = train.split_nll(obs, reward)
  # Step 19 predicts o_20 (a trial start); dim 3 is a stone indicator (chemistry), dim 4 a used flag.
  np.testing.assert_allclose(parts["trial_start"], 1.0 / 200)
  np.testing.assert_allclose(parts["chemistry"], 2.0 / 200)
  np.testing.assert_allclose(parts["rest"], 12.0 / 200)
  np.testing.assert_allclose(parts["total"], 15.0 / 200)
  assert train.trial_start_mask().sum() == 9 and not train.trial_start_mask()[199]


def test_split_by_trial_adds_up_to_the_split_and_places_each_step():
  obs = (jax.random.uniform(jax.random.key(0), (3, 200, 39))
         .at[:, 19, 0].set(5.0).at[:, 199, 3].set(7.0).at[:, 0, 2].set(11.0))
  reward = jax.random.uniform(jax.random.key(1), (3, 200))
  parts, by_trial = train.split_nll(obs, reward), train.split_by_trial(obs, reward)
  for k in parts:
    assert by_trial[k].shape == (10,)
    np.testing.assert_allclose(by_trial[k].sum(), parts[k], rtol=1e-5)
  assert float(by_trial["trial_start"][0]) == 0.0  # o_0 is not predicted
  # Hand-placed spikes: step 19 predicts trial 2's first observation (index 1), step 199 the
  # last observation of trial 10 (index 9), step 0 an observation of trial 1 (index 0).
  base = train.split_by_trial(obs.at[:, 19, 0].set(0.0).at[:, 199, 3].set(0.0).at[:, 0, 2].set(0.0),
                              reward)
  diff = {k: np.asarray(by_trial[k] - base[k]) * 200 for k in by_trial}
  np.testing.assert_allclose(diff["trial_start"], np.eye(10)[1] * 5.0, atol=1e-4)
  np.testing.assert_allclose(diff["chemistry"], np.eye(10)[9] * 7.0 + np.eye(10)[0] * 11.0, atol=1e-4)
  np.testing.assert_allclose(diff["rest"], 0.0, atol=1e-4)
  assert np.bincount(train.trial_of_prediction()).tolist() == [19] + [20] * 8 + [21]


def _params(state):
  return jax.tree.leaves(jax.device_get(state.params))


@pytest.mark.slow
def test_resume_equals_uninterrupted(tmp_path):
  full = train.train(smoke(), str(tmp_path / "a"), progress=False)
  train.train(smoke(), str(tmp_path / "b"), progress=False, stop_at=2)
  resumed = train.train(smoke(), str(tmp_path / "b"), progress=False)
  assert int(resumed.step) == int(full.step) == 4
  for x, y in zip(_params(full), _params(resumed)):
    np.testing.assert_array_equal(x, y)
  a, b = train.read_metrics(str(tmp_path / "a")), train.read_metrics(str(tmp_path / "b"))
  assert [r["step"] for r in a] == [r["step"] for r in b] == [1, 2, 3, 4]
  np.testing.assert_allclose([r["total"] for r in a], [r["total"] for r in b], rtol=0, atol=0)
  assert a[-1]["total"] < a[0]["total"]
  # Checkpoint restore for evaluation; a mismatched model config is refused with a clear error.
  net, params, step = train.restore_params(str(tmp_path / "a"))
  assert step == 4
  bad = smoke()
  bad.model.d_model = 48
  with pytest.raises(ValueError, match="incompatible config"):
    train.train(bad, str(tmp_path / "a"), progress=False)
  with pytest.raises(ValueError, match="saved by another model config"):
    train.restore_params(str(tmp_path / "a"), bad)
  with pytest.raises(FileNotFoundError, match="no checkpoints"):
    train.restore_params(str(tmp_path / "nothing"), bad)


def test_schedule_warmup_stable_decay_by_hand():
  c = smoke(num_steps=10, learning_rate=2.0, warmup_steps=4, decay_steps=4).train
  lr = train.learning_rate_schedule(c)
  np.testing.assert_allclose([float(lr(s)) for s in range(11)],
                             [0.0, 0.5, 1.0, 1.5, 2.0, 2.0, 2.0, 1.5, 1.0, 0.5, 0.0], rtol=1e-6)
  assert float(train.learning_rate_schedule(smoke(learning_rate=3e-4).train)(123)) == pytest.approx(3e-4)
  with pytest.raises(ValueError, match="decay_steps=8"):
    train.learning_rate_schedule(smoke(num_steps=10, warmup_steps=4, decay_steps=8).train)
  # A short run of a long preset says which flags to lower, with values that work.
  with pytest.raises(ValueError, match=r"lower them too \(e\.g\. --config\.train\.warmup_steps=0 "
                     r"--config\.train\.decay_steps=2\)"):
    train.learning_rate_schedule(smoke(num_steps=10, warmup_steps=4, decay_steps=8).train)
  assert train.learning_rate_schedule(smoke(num_steps=10, warmup_steps=0, decay_steps=2).train)(9) > 0


@pytest.mark.slow
def test_cool_down_added_on_resume_equals_a_run_planned_with_it(tmp_path):
  """A constant-rate run resumed with a cool-down ≡ a run configured with it from the start."""
  planned = train.train(smoke(num_steps=6, decay_steps=2), str(tmp_path / "a"), progress=False)
  train.train(smoke(num_steps=4), str(tmp_path / "b"), progress=False)
  resumed = train.train(smoke(num_steps=6, decay_steps=2), str(tmp_path / "b"), progress=False)
  # Equal to float rounding: the first 4 steps of the resumed run ran under the constant-rate
  # config's program, whose fusions XLA may choose differently. A step at a wrong rate moves the
  # parameters by the order of the rate (Adam's update is ~lr = 1e-3 per entry), three orders
  # above the tolerance.
  assert_trained_params_close(jax.device_get(planned.params), jax.device_get(resumed.params),
                              smoke().train.learning_rate, 6, rtol=1e-5)
  # A cool-down that would have started before the restored step is refused, config untouched.
  saved = open(tmp_path / "b" / "config.json").read()
  with pytest.raises(ValueError, match="changes the learning rate of step 5"):
    train.train(smoke(num_steps=8, decay_steps=4), str(tmp_path / "b"), progress=False)
  assert open(tmp_path / "b" / "config.json").read() == saved


@pytest.mark.slow
def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
  # Diverges within a few steps; metrics are fetched only at logging (every 3) and checkpoint
  # (every 2) steps, and checked before any checkpoint is written.
  c = smoke(num_steps=6, learning_rate=1e30)
  c.train.log_every = 3
  with pytest.raises(train.NonFiniteLossError, match="non-finite loss"):
    train.train(c, str(tmp_path / "nan"), progress=False)
  mngr = train.checkpoint_manager(str(tmp_path / "nan"))
  steps = mngr.all_steps()
  if steps:
    _, params, _ = train.restore_params(str(tmp_path / "nan"), c, max(steps))
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(params))


@pytest.mark.slow
def test_microbatched_step_equals_whole_batch_step():
  """Gradient accumulation over micro-batches ≡ one whole-batch step (no dropout in smoke)."""
  c = smoke()
  net, _, spec = train.build(c)
  tx = optax.sgd(1.0)  # params - gradient: compares gradients (Adam's first step is ~sign(g)).
  mesh = train.data_mesh()
  out = {}
  for n in (1, 4):  # (2 micro-batches: the 4-device test)
    step = train.make_train_step(net, tx, spec, 8, mesh, n)
    st, m = step(train.init_state(net, tx, jax.random.key(0)), jax.random.key(1))
    out[n] = (_params(st), {k: float(v) for k, v in m.items()})
  for x, y in zip(out[1][0], out[4][0]):
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
  for k in ("total", "trial_start", "chemistry", "rest", "grad_norm"):
    assert out[4][1][k] == pytest.approx(out[1][1][k], rel=1e-5), k


@pytest.mark.slow
def test_training_from_exported_files_resumes_exactly(tmp_path):
  """source="files" (with 2 micro-batches): an interrupted run resumes as if uninterrupted."""
  c = smoke(microbatch_size=4)
  _, _, spec = train.build(c)
  data.export(spec, str(tmp_path / "files"), num_episodes=20, shard_size=10, progress=False)
  c.data.update(source="files", files_dir=str(tmp_path / "files"))
  full = train.train(c, str(tmp_path / "a"), progress=False)
  train.train(c, str(tmp_path / "b"), progress=False, stop_at=2)
  resumed = train.train(c, str(tmp_path / "b"), progress=False)
  for x, y in zip(_params(full), _params(resumed)):
    np.testing.assert_array_equal(x, y)
  losses = [r["total"] for r in train.read_metrics(str(tmp_path / "a"))]
  assert len(losses) == 4 and np.isfinite(losses).all() and losses[-1] < losses[0]


def test_num_microbatches_resolution():
  t = lambda **kw: smoke(**kw).train  # noqa: E731
  # Auto on CPU: the largest size <= 25 that divides the batch and splits over the devices.
  assert train.num_microbatches(t(batch_size=250), 1) == 10      # 10 x 25
  assert train.num_microbatches(t(batch_size=250), 2) == 25      # 25 x 10 (5 per device)
  assert train.num_microbatches(t(batch_size=16), 2) == 1        # 16 <= 25: whole batch
  assert train.num_microbatches(t(batch_size=250, microbatch_size=0), 1) == 1
  assert train.num_microbatches(t(batch_size=8, microbatch_size=2), 2) == 4
  with pytest.raises(ValueError, match="microbatch_size=3 must divide"):
    train.num_microbatches(t(batch_size=8, microbatch_size=3), 1)
  with pytest.raises(ValueError, match="microbatch_size=2 must divide.*4 devices"):
    train.num_microbatches(t(batch_size=8, microbatch_size=2), 4)
  with pytest.raises(ValueError, match="microbatch_size=-2"):
    train.num_microbatches(t(microbatch_size=-2), 1)


_SHARDED = r"""
import sys, json, numpy as np, jax
sys.path.insert(0, {root!r})
from configs.world_model import get_config
from mbalchemy import data, train
from mbalchemy import sharding
assert len(jax.devices()) == 4, jax.devices()
c = get_config("smoke"); c.train.batch_size = 8
net, tx, spec = train.build(c)
params0 = train.init_state(net, tx, jax.random.key(0)).params
batch = data.train_batch(spec, 0, 8)
grad_fn = jax.jit(jax.grad(lambda p, b: train.loss_parts(net, p, b)[0]))
out = {{}}
for n, micro in ((1, 1), (4, 1), (4, 2)):  # devices, micro-batches (2 x 4 episodes, 1 per device)
  mesh = sharding.data_mesh(jax.devices()[:n])
  st = jax.device_put(train.init_state(net, tx, jax.random.key(0)), sharding.replicated(mesh))
  step = train.make_train_step(net, tx, spec, 8, mesh, micro)
  metrics = []
  for _ in range(3):
    st, m = step(st, jax.random.key(1)); metrics.append([float(m["total"]), float(m["grad_norm"])])
  g = grad_fn(jax.device_put(params0, sharding.replicated(mesh)), jax.device_put(batch, sharding.batch_sharded(mesh)))
  out[f"{{n}}x{{micro}}"] = (metrics, [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(g)])
# A run trained on the 4 devices, checkpointed, for the parent process to restore on one.
c.train.update(num_steps=2, checkpoint_every=2, eval_every=0)
state = train.train(c, {workdir!r}, progress=False)
out["trained"] = float(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(state.params)))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_four_devices_equal_one_device_and_their_checkpoint_restores_on_one(launch, tmp_path):
  """Data parallelism over 4 fake CPU devices (also with 2 micro-batches) gives the same losses
  and gradients as 1 device; a run trained on the 4 devices restores its params in a 1-device
  process (no topology error). One subprocess for both: each start and compile costs."""
  workdir = str(tmp_path / "run4")
  proc = launch(["-c", _SHARDED.format(root=ROOT, workdir=workdir)],
                env=fast_compile_env(num_devices=4))
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  for run in ("4x1", "4x2"):
    np.testing.assert_allclose(out["1x1"][0], out[run][0], rtol=1e-4)
    for a, b in zip(out["1x1"][1], out[run][1]):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
  assert jax.device_count() == 1
  _, params, step = train.restore_params(workdir)
  assert step == 2
  np.testing.assert_allclose(sum(np.abs(np.asarray(x)).sum() for x in jax.tree.leaves(params)),
                             out["trained"], rtol=1e-6)


def test_committed_cpu_artifact_is_the_cpu_preset_run():
  """artifacts/cpu_world_model_v3 was trained with the current `cpu` preset to its last step, and
  its evaluation JSON is the one documented (BUILD.md: 2.2414 nats per predicted step)."""
  workdir = os.path.join(ROOT, "artifacts", "cpu_world_model_v3")
  with open(os.path.join(workdir, "config.json")) as f:
    assert train.upgrade_saved_config(json.load(f)) == json.loads(get_config("cpu").to_json_best_effort())
  _, params, step = train.restore_params(workdir)
  assert step == get_config("cpu").train.num_steps
  assert all(np.isfinite(x).all() for x in jax.tree.leaves(params))
  with open(os.path.join(workdir, "eval_6000.json")) as f:
    result = json.load(f)
  assert result["step"] == step and abs(result["total"] - 2.2414) < 5e-5


def test_saved_configs_with_retired_switches_load_or_name_the_commit():
  """A config.json written before the experimental switches were retired (they sit at their
  neutral values) upgrades to the current preset; one that used a retired switch is refused
  with a message naming the switch and the commit that has it."""
  from mbalchemy.train import run_config
  current = json.loads(get_config("cpu").to_json_best_effort())
  old = json.loads(json.dumps(current))
  old["model"].update(token_shift=False, positions="sinusoidal", chemistry_probe=False,
                      transition_features=False, trial_clock=False, scale_embeddings=False)
  old["train"]["probe_weight"] = 0.0
  del old["model"]["outcome_memory"]  # saved before the field existed
  assert train.upgrade_saved_config(old) == current
  old["model"]["trial_clock"] = True
  with pytest.raises(ValueError, match=f"model.trial_clock=True.*{run_config.RETIRED_AT}"):
    train.upgrade_saved_config(old)


def test_config_files_carry_their_format_version_and_newer_ones_are_refused(tmp_path):
  """`write_config` writes the current format version; it reads back as the config itself, and an
  explicit version 1 upgrades like an unversioned file; a version from the future is refused."""
  from mbalchemy.train import run_config
  config = get_config("smoke")
  run_config.write_config(str(tmp_path), config)
  with open(tmp_path / "config.json") as f:
    saved = json.load(f)
  assert saved[run_config.FORMAT_KEY] == run_config.FORMAT_VERSION == 2
  current = json.loads(config.to_json_best_effort())
  assert train.upgrade_saved_config(saved) == current
  assert run_config.check_resumable(str(tmp_path), config) == current
  unversioned = {k: v for k, v in saved.items() if k != run_config.FORMAT_KEY}
  del unversioned["model"]["belief_head"]  # saved before the field existed
  assert train.upgrade_saved_config({**unversioned, run_config.FORMAT_KEY: 1}) == current
  assert train.upgrade_saved_config(unversioned) == current
  with pytest.raises(ValueError, match="format_version=3.*versions 1 to 2"):
    train.upgrade_saved_config({**saved, run_config.FORMAT_KEY: 3})


@pytest.mark.slow
def test_committed_icl_artifact_is_the_cpu_icl_run_and_infers_the_chemistry():
  """artifacts/cpu_world_model_icl is the `cpu_icl` preset's run to its last step, its evaluation
  JSON is the documented one, and on 25 held-out episodes (other than the 200 it was evaluated
  on) its chemistry part falls over the trials: trial 10 below a third of trial 1."""
  from mbalchemy import model as wm  # pylint: disable=import-outside-toplevel
  workdir = os.path.join(ROOT, "artifacts", "cpu_world_model_icl")
  preset = get_config("cpu_icl")
  with open(os.path.join(workdir, "config.json")) as f:
    assert train.upgrade_saved_config(json.load(f)) == json.loads(preset.to_json_best_effort())
  net, params, step = train.restore_params(workdir)
  assert step == preset.train.num_steps and net.config.outcome_memory
  with open(os.path.join(workdir, f"eval_{step}.json")) as f:
    result = json.load(f)
  assert result["step"] == step and result["total"] < 1.60
  batch = data.validation_batch(data.DatasetSpec(), 200, 25)
  nll = jax.jit(lambda p, b: wm.sequence_nll(net, p, b.obs, b.rewards, b.actions))(params, batch)
  profile = np.asarray(train.split_by_trial(nll.obs, nll.reward)["chemistry"])
  assert profile[-1] < profile[0] / 3, profile
