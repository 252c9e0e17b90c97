"""The hyperparameter study: tuning episodes disjoint from the evaluation set; a resumable,
pinned optuna study whose first trial is the paper's settings."""

import json
import os

import pytest

from mbalchemy.agents import tuning
from mbalchemy.env import evaluation_set
from tests.conftest import ROOT, fast_compile_env


@pytest.mark.slow
def test_tuning_episodes_avoid_the_evaluation_chemistries():
  params, chem, items = tuning.tuning_episodes(seed=3, num=300)
  keys = tuning.chemistry_keys(chem)
  assert len(keys) == 300 and items.stones.shape == (300, 10, 3)
  assert not set(keys) & set(tuning.chemistry_keys(evaluation_set.load().chemistry))
  assert len(set(keys)) > 290  # Distinct draws (41,856 chemistries).
  again = tuning.tuning_episodes(seed=3, num=300)[1]
  assert tuning.chemistry_keys(again) == keys  # A pure function of the seed.


@pytest.mark.slow
def test_study_resumes_and_pins_its_settings(launch, tmp_path):
  study = tmp_path / "study"
  base = [os.path.join(ROOT, "experiments", "tune_search.py"),
          f"--study_dir={study}", "--model=oracle", "--expansions=2", "--episodes=2", "--batch=2",
          "--search=configs/search.py:main_job", "--search.backup=max"]
  first = launch(base + ["--trials=2"], env=fast_compile_env())
  assert first.returncode == 0, first.stderr[-3000:]
  rows = [l for l in (study / "trials.md").read_text().splitlines()[2:] if l.startswith("|")]
  assert len(rows) == 2 and (study / "history.png").exists()
  best = json.loads((study / "best.json").read_text())
  assert best["settings"]["expansions"] == 2 and set(best["params"]) == {"c1", "c2", "temperature"}
  assert "python experiments/evaluate_planner.py --oracle_planner" in first.stdout
  # The preset and the overridden base fields that are not tuned are printed too.
  assert "--search=configs/search.py:main_job --search.backup=max --search.c1=" in first.stdout
  assert json.loads((study / "best.json").read_text())["settings"]["horizon"] == "trial"
  # Trial 0 is the paper's settings.
  paper = [l for l in rows if l.startswith("| 0 |")][0]
  assert "0.57" in paper and "16.1" in paper and "0.55" in paper
  resumed = launch(base + ["--trials=0"])
  assert resumed.returncode == 0, resumed.stderr[-3000:]
  assert resumed.stdout.count("\n| ") >= 2  # The two trials are still there.
  other = launch(base[:4] + ["--expansions=3", "--episodes=2", "--batch=2", "--trials=0"])
  assert other.returncode == 2 and "other settings" in other.stderr
  # The same study under another base backup is another objective.
  backup = launch(base[:-1] + ["--trials=0"])
  assert backup.returncode == 2 and "'backup'" in backup.stderr
