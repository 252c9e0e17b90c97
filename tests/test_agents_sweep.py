"""Sweeps: resume after interruption equals an uninterrupted run; mismatched settings are refused."""

import json
import os

import numpy as np
import pytest

from mbalchemy import search
from mbalchemy.agents import evaluation, sweep


def _settings(seed=0):
  return evaluation.settings_for(
      evaluation_set=True, first=12, episodes=None, level="perceptual_mapping_randomized_with_random_bottleneck",
      seed=seed, batch=4, expansions=[], checkpoint=None, checkpoint_step=None,
      search_config=search.SearchConfig())


def test_resume_equals_uninterrupted_and_mismatch_is_an_error(tmp_path):
  rows = evaluation.baseline_rows()
  full = evaluation.run(str(tmp_path / "full"), _settings(), rows, progress=False)
  part = evaluation.run(str(tmp_path / "part"), _settings(), rows, progress=False, stop_after_chunks=2)
  assert len(part) == 0  # Killed inside the first row: 2 of its 3 chunks are on disk.
  chunks = sorted(os.listdir(tmp_path / "part" / "chunks" / "random_heuristic"))
  assert chunks == ["000000.json", "000004.json"]
  resumed = evaluation.run(str(tmp_path / "part"), _settings(), rows, progress=False)
  for name in full:
    np.testing.assert_array_equal(full[name]["trial_returns"], resumed[name]["trial_returns"])
    assert full[name]["n"] == 12
  # The exact oracle on these episodes equals DeepMind's search oracle.
  from mbalchemy.env import evaluation_set
  np.testing.assert_array_equal(full["oracle"]["trial_returns"], evaluation_set.load(12).search_oracle)
  results = json.loads((tmp_path / "full" / "results.json").read_text())
  assert set(results["rows"]) == {"random_heuristic", "oracle"}
  md = (tmp_path / "full" / "results.md").read_text()
  assert "145.7 ± 1.5" in md and "quoted" in md and "V-MPO (quoted only)" in md
  assert (tmp_path / "full" / "results.png").stat().st_size > 10_000
  with pytest.raises(ValueError, match="other settings"):
    evaluation.run(str(tmp_path / "full"), _settings(seed=1), rows, progress=False)


_SHARDED_SWEEP = r"""
import json, sys
sys.path.insert(0, {root!r})
import numpy as np, jax
from jax.sharding import Mesh
from mbalchemy import search
from mbalchemy.agents import planner, sweep
from mbalchemy.env import levels
from mbalchemy.model import testing
from mbalchemy import model as wm
assert jax.device_count() == 4, jax.devices()
net = wm.WorldModel(testing.tiny_config())
# Committed to one device, as restored checkpoints are.
params = jax.device_put(testing.random_params(net), jax.devices()[0])
env_params = levels.make_params()
rows = [sweep.Row("learned", planner.learned_planner(net, search.SearchConfig(max_depth=4), 6), params, {{}}),
        sweep.Row("oracle", planner.oracle_planner(env_params, search.SearchConfig(), 6), None, {{}})]
settings = dict(evaluation_set=True, first=8, episodes=None,
                level="perceptual_mapping_randomized_with_random_bottleneck", seed=3, batch=6)  # chunks of 6 and 2: padded to 8 on 4 devices
out = {{}}
for n in (1, 4):
  mesh = Mesh(np.asarray(jax.devices()[:n]), ("data",))
  res = sweep.run_rows({tmp!r} + f"/mesh{{n}}", settings, rows, progress=False, mesh=mesh)
  out[n] = {{k: v["trial_returns"].tolist() for k, v in res.items()}}
print(json.dumps(out))
"""


def test_sweep_on_four_devices_equals_one_device(tmp_path):
  """Episodes split over 4 fake CPU devices (shard_map; chunks padded to a multiple of 4)
  give the same returns as 1 device."""
  import subprocess
  import sys
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
  proc = subprocess.run([sys.executable, "-c", _SHARDED_SWEEP.format(root=root, tmp=str(tmp_path))],
                        capture_output=True, text=True, env=env, cwd=root)
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  for name in ("learned", "oracle"):
    np.testing.assert_array_equal(out["1"][name], out["4"][name])
  assert np.asarray(out["1"]["oracle"]).sum() != 0  # the planner collected something
