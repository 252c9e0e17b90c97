"""A damaged file of a training run (metrics, config, checkpoint) is named in a one-line error
with what to do; a log line cut short by a kill is dropped on resume; nothing else is touched."""

import os

import pytest

from configs.world_model import get_config
from mbalchemy import train


def _smoke(**overrides):
  c = get_config("smoke")
  c.train.update(num_steps=4, log_every=1, eval_every=0, checkpoint_every=2, keep_checkpoints=2,
                 **overrides)
  return c


@pytest.fixture(scope="module")
def run(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("corrupt") / "run"
  train.train(_smoke(), str(workdir), progress=False)
  return workdir


@pytest.mark.slow
def test_a_cut_short_last_metrics_line_is_dropped_on_resume_and_a_bad_line_is_named(run, tmp_path):
  import shutil
  work = tmp_path / "run"
  shutil.copytree(run, work)
  metrics = work / "metrics.jsonl"
  good = metrics.read_text()
  metrics.write_text(good + '{"step": 5, "split": "tr')  # a kill in the middle of a write
  state = train.train(_smoke(), str(work), progress=False)  # resumes at its last step: 4
  assert int(state.step) == 4 and metrics.read_text() == good
  lines = good.splitlines()
  metrics.write_text("\n".join(lines[:1] + ["{not json"] + lines[1:]) + "\n")
  with pytest.raises(ValueError, match=r"metrics.jsonl, line 2: not a JSON record .*delete that line"):
    train.read_metrics(str(work))


@pytest.mark.slow
def test_a_truncated_config_is_named(run, tmp_path):
  import shutil
  work = tmp_path / "run"
  shutil.copytree(run, work)
  config = work / "config.json"
  config.write_text(config.read_text()[:100])
  with pytest.raises(ValueError, match=r"config.json: the run's config is corrupt or truncated"):
    train.restore_params(str(work))
  with pytest.raises(ValueError, match=r"config.json: the run's config is corrupt or truncated"):
    train.train(_smoke(), str(work), progress=False)


@pytest.mark.slow
def test_a_damaged_checkpoint_is_named_with_the_one_to_fall_back_on(run, tmp_path):
  import shutil
  work = tmp_path / "run"
  shutil.copytree(run, work)
  latest = work / "checkpoints" / "4"
  damaged = 0
  for root, _, files in os.walk(latest):
    for name in files:
      path = os.path.join(root, name)
      if os.path.getsize(path) > 64:
        with open(path, "r+b") as f:
          f.truncate(16)
        damaged += 1
  assert damaged
  with pytest.raises(ValueError, match=r"checkpoints/4 could not be restored.*delete .*checkpoints/4 "
                     r"and the run resumes from step 2"):
    train.restore_params(str(work))
  shutil.rmtree(latest)
  _, _, step = train.restore_params(str(work))
  assert step == 2
