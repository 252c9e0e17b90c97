"""Multi-process training: two local processes joined by `jax.distributed` (CPU collectives over
gloo, one device each) train the same steps as one process with two devices, to float
tolerance; one writer of the run's files; the same checkpoint."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, assert_trained_params_close, fast_compile_env

_STEPS = ["--config=configs/world_model.py:smoke", "--config.train.num_steps=2",
          "--config.train.log_every=1", "--config.train.eval_every=1000",
          "--config.train.checkpoint_every=2"]


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _train(workdir, devices: int, *extra):
  env = fast_compile_env(num_devices=devices)
  return subprocess.Popen([sys.executable, os.path.join(ROOT, "experiments", "train_world_model.py"),
                           *_STEPS, f"--workdir={workdir}", *extra], cwd=ROOT, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _records(workdir):
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(l) for l in f if l.strip()]


@pytest.mark.slow
def test_two_processes_train_the_same_steps_as_one(tmp_path):
  port = _free_port()
  procs = [_train(tmp_path / "two", 1, "--distributed", f"--coordinator_address=127.0.0.1:{port}",
                  "--num_processes=2", f"--process_id={i}") for i in range(2)]
  procs.append(_train(tmp_path / "one", 2))
  errs = [p.communicate(timeout=900)[1] for p in procs]
  for p, err in zip(procs, errs):
    assert p.returncode == 0, err[-3000:]
  assert "process 0 of 2" in errs[0] and "process 1 of 2" in errs[1]
  one, two = _records(tmp_path / "one"), _records(tmp_path / "two")
  # One writer: each record once (train at steps 1 and 2, the final validation at step 2).
  keys = lambda rs: [(r["step"], r["split"]) for r in rs]
  assert keys(one) == keys(two) == [(1, "train"), (2, "train"), (2, "validation")]
  for a, b in zip(one, two):
    for key in ("total", "chemistry") + (("grad_norm",) if a["split"] == "train" else ()):
      np.testing.assert_allclose(b[key], a[key], rtol=1e-5, err_msg=f"{a['split']} {a['step']} {key}")
  from mbalchemy import train  # pylint: disable=import-outside-toplevel
  _, p_one, s_one = train.restore_params(str(tmp_path / "one"))
  _, p_two, s_two = train.restore_params(str(tmp_path / "two"))
  assert s_one == s_two == 2
  lr = float(json.loads((tmp_path / "one" / "config.json").read_text())["train"]["learning_rate"])
  assert_trained_params_close(p_one, p_two, lr, s_one, rtol=1e-4)


@pytest.mark.slow
def test_the_process_flags_go_together():
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "train_world_model.py"),
                         "--num_processes=2", "--workdir=/tmp/never"], capture_output=True,
                        text=True, cwd=ROOT, timeout=300)
  assert proc.returncode == 2 and "go together, with --distributed" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_importing_the_package_starts_no_jax_backend():
  """`jax.distributed.initialize` must come before any backend: no module may build a device
  array at import (a module-level `jnp.asarray` did, and broke `--distributed`)."""
  code = ("import jax._src.xla_bridge as xb\n"
          "import mbalchemy, mbalchemy.train, mbalchemy.agents, mbalchemy.search\n"
          "import mbalchemy.model, mbalchemy.data, mbalchemy.env\n"
          "assert not xb._backends, list(xb._backends)\n")
  proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                        timeout=300)
  assert proc.returncode == 0, proc.stderr[-2000:]
