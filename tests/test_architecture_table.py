"""The architecture table's rows (configs/architecture.py) and its report
(experiments/architecture_table.py), on hand-made evaluations."""

import json
import os

import numpy as np
import pytest

from configs import architecture, world_model
from mbalchemy import train
from mbalchemy.model import ModelConfig
from tests.conftest import ROOT


@pytest.fixture(name="table")
def _table(monkeypatch):
  monkeypatch.syspath_prepend(os.path.join(ROOT, "experiments"))
  import architecture_table  # pylint: disable=import-outside-toplevel
  return architecture_table


def test_each_row_is_cpu_icl_with_only_its_own_changes():
  base = world_model.get_config("cpu_icl")
  for name, row in architecture.ROWS.items():
    c = architecture.get_config(name, base.train.num_steps)
    ModelConfig(**c.model)  # A valid model.
    changed = {k for k in base.model if c.model[k] != base.model[k]}
    assert changed == {k for k, v in row.model.items() if base.model[k] != v}, name
    changed = {k for k in base.train if c.train[k] != base.train[k]}
    assert changed == set(row.train), name
  with pytest.raises(ValueError, match="unknown architecture row 'bogus'"):
    architecture.get_config("bogus", 100)


def test_fewer_steps_keep_the_schedule_shares():
  c = architecture.get_config("no_memory", 3000)
  assert (c.train.num_steps, c.train.warmup_steps, c.train.decay_steps) == (3000, 250, 1000)
  assert (c.train.eval_every, c.train.checkpoint_every) == (500, 250)


def test_the_cpu_icl_row_at_6000_steps_is_the_committed_run(table, monkeypatch):
  monkeypatch.chdir(ROOT)
  assert table.committed_run(architecture.get_config("cpu_icl", 6000)) == table.COMMITTED_CPU_ICL
  assert table.committed_run(architecture.get_config("cpu_icl", 3000)) is None
  assert table.committed_run(architecture.get_config("no_memory", 6000)) is None


def test_a_committed_row_is_finished_without_its_run_directory(table, monkeypatch):
  """The rows in docs/architecture are read back for their own config, steps and episodes (the
  run directories under runs/ are not committed), and only for those."""
  monkeypatch.chdir(ROOT)
  folder = os.path.join("docs", "architecture", "steps_6000")
  rows = [r for r in architecture.ROWS if os.path.isfile(os.path.join(folder, r, "eval.json"))]
  assert {"cpu_icl", "no_memory"} <= set(rows)
  for row in rows:
    config, out_dir = architecture.get_config(row, 6000), os.path.join(folder, row)
    result = table.finished_row(config, out_dir, 200)
    assert result is not None and result["row"] == row and result["step"] == 6000
    assert table.finished_row(config, out_dir, 100) is None  # other episodes
    assert table.finished_row(architecture.get_config(row, 3000), out_dir, 200) is None
  other = "no_memory" if rows[0] != "no_memory" else "cpu_icl"
  assert table.finished_row(architecture.get_config(other, 6000),
                            os.path.join(folder, rows[0]), 200) is None  # another row's config


def _evaluation(total, chemistry_by_trial):
  """An evaluation whose per-trial chemistry part (nats per predicted step) is given."""
  trial = train.trial_of_prediction()
  steps = np.bincount(trial, minlength=10)
  chem = np.asarray(chemistry_by_trial, float)
  return {"step": 6000, "total": total, "trial_start": 1.26, "rest": 0.001,
          "chemistry": float((chem * steps).sum() / len(trial)),
          "by_trial": {"chemistry": list(chem * steps / len(trial))}}


@pytest.mark.slow
def test_report_ranks_the_paper_ablations_and_reads_the_profiles(table, tmp_path):
  falling = np.geomspace(0.3, 0.02, 10)
  flat = np.full(10, 0.3)
  rows = {"cpu_icl": _evaluation(1.333, falling), "gru_backbone": _evaluation(1.40, falling),
          "linear_head": _evaluation(1.62, falling), "gru_head": _evaluation(1.90, falling),
          "no_memory": _evaluation(1.45, flat), "no_copy_edit": _evaluation(1.34, falling)}
  for name, r in rows.items():
    os.makedirs(tmp_path / name)
    (tmp_path / name / "eval.json").write_text(json.dumps(r))
  np.testing.assert_allclose(table.per_trial_chemistry(rows["cpu_icl"]), falling)
  assert table.profile_falls(rows["cpu_icl"]) and not table.profile_falls(rows["no_memory"])
  text = table.report(str(tmp_path))
  assert "rank as in the paper" in text and "gru_backbone 1.400 < linear_head 1.620" in text
  assert "needs (the profile stops falling without them): no_memory." in text
  for row in rows:
    assert architecture.ROWS[row].label in text
  assert "paper, quoted: no final linear layer | ~750k | 2.25" in text
  assert (tmp_path / "table.md").read_text() == text
  assert (tmp_path / "by_trial.png").stat().st_size > 0 and (tmp_path / "curves.png").exists()
  rows["gru_head"]["total"] = 1.5  # Now below the linear head: the order differs.
  (tmp_path / "gru_head" / "eval.json").write_text(json.dumps(rows["gru_head"]))
  assert "rank differently from the paper" in table.report(str(tmp_path))
