"""A tiny end-to-end run of the main job: smoke model, 2 episodes, 4 expansions."""

import json
import os
import subprocess
import sys

from tests.conftest import ROOT


def test_tiny_pipeline_end_to_end(tmp_path):
  workdir = tmp_path / "pipe"
  cmd = [sys.executable, os.path.join(ROOT, "experiments", "run_pipeline.py"),
         f"--workdir={workdir}", "--config.train.num_steps=2", "--config.train.eval_episodes=4",
         "--config.train.eval_batch_size=4", "--expansions=4", "--first=2", "--batch=2"]
  proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-4000:]
  assert "| method | paper / quoted | ours |" in proc.stdout
  results = json.loads((workdir / "evaluation" / "results.json").read_text())
  rows = results["rows"]
  assert {"planner_4", "oracle_planner_4", "random_heuristic", "oracle"} <= set(rows)
  for row in rows.values():
    assert row["n"] == 2 and len(row["per_trial"]) == 10
  assert rows["planner_4"]["checkpoint"].endswith("@2")
  assert (workdir / "evaluation" / "results.png").exists()
  # Rerunning resumes (nothing recomputed) and gives the same table.
  again = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
  assert again.returncode == 0, again.stderr[-4000:]
  assert json.loads((workdir / "evaluation" / "results.json").read_text())["rows"] == rows
