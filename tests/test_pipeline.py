"""A tiny end-to-end run of the main job (smoke model, 2 episodes, 4 expansions); the
validation-entropy CLI."""

import json
import os

import pytest

from tests.conftest import ROOT, fast_compile_env


@pytest.mark.slow
def test_tiny_pipeline_end_to_end(launch, tmp_path):
  """data -> 2 training steps -> the planner with that model and with the committed belief-head
  model, the Bayes- and oracle-model planners and the baselines on 2 episodes; one labelled
  table; a rerun resumes and gives the same table."""
  workdir = tmp_path / "pipe"
  cmd = [os.path.join(ROOT, "experiments", "run_pipeline.py"),
         f"--workdir={workdir}", "--config.train.num_steps=2", "--config.train.eval_episodes=4",
         "--config.train.eval_batch_size=4", "--expansions=4", "--model_expansions=3",
         "--first=2", "--batch=2"]
  proc = launch(cmd, env=fast_compile_env())
  assert proc.returncode == 0, proc.stderr[-4000:]
  assert "| method | paper / quoted | ours |" in proc.stdout
  results = json.loads((workdir / "evaluation" / "results.json").read_text())
  rows = results["rows"]
  assert set(rows) == {"trained_here/planner_4", "planner_3", "bayes_planner_3",
                       "oracle_planner_3", "random_heuristic", "oracle"}
  for row in rows.values():
    assert row["n"] == 2 and len(row["per_trial"]) == 10
  assert rows["trained_here/planner_4"]["checkpoint"].endswith("@2")
  assert rows["planner_3"]["checkpoint"].endswith("cpu_world_model_icl_belief@2500")
  md = (workdir / "evaluation" / "results.md").read_text()
  assert "Model trained here (smoke, 2 steps) (# expansions 4)" in md
  assert "Committed model cpu_world_model_icl_belief (step 2500) (# expansions 3)" in md
  # Each stage's search: the model trained here (no belief head) with `main_job`, the committed
  # model and the reference planners with `best_learned_v3` (its belief particles, cut by the
  # history, for the former; the reference rows drop the cut; all play a certain root's plan).
  trained = json.loads((workdir / "evaluation" / "trained_here" / "settings.json").read_text())
  committed = json.loads((workdir / "evaluation" / "committed" / "settings.json").read_text())
  assert (trained["search"]["leaf_value"], trained.get("belief_particles")) == ("cash_in", None)
  assert (committed["search"]["leaf_value"], committed["search"]["c1"],
          committed["search"]["history_cut"], committed["search"]["certain_plan"],
          committed["belief_particles"]) == ("revealed", 7.78, True, True, 1024)
  assert "best_learned_v3 (c1=7.78" in md and "main_job (horizon=trial" in md
  assert "Bayes-model planner (# expansions 3)" in md
  assert rows["bayes_planner_3"]["capacity"] == 2048
  assert (workdir / "evaluation" / "results.png").exists()
  validation = json.loads((workdir / "model" / "validation.json").read_text())
  assert validation["key"]["step"] == 2 and set(validation["entropy"]) >= {"total", "chemistry"}
  # Rerunning resumes (nothing recomputed, the validation entropy included) and gives the same
  # table.
  (workdir / "model" / "validation.json").write_text(json.dumps(
      {**validation, "entropy": {**validation["entropy"], "total": 12.345}}))
  again = launch(cmd, env=fast_compile_env())
  assert again.returncode == 0, again.stderr[-4000:]
  assert "total 12.345" in again.stdout  # read back, not recomputed
  assert json.loads((workdir / "evaluation" / "results.json").read_text())["rows"] == rows


@pytest.mark.slow
def test_eval_world_model_cli_per_trial_table_json_and_plot(launch, tmp_path):
  """The validation-entropy CLI on the committed `cpu` model: table per trial, JSON, plot."""
  out, png = tmp_path / "eval.json", tmp_path / "by_trial.png"
  ev = launch([os.path.join(ROOT, "experiments", "eval_world_model.py"),
              f"--workdir={os.path.join(ROOT, 'artifacts', 'cpu_world_model_v3')}",
              "--episodes=2", "--batch=2", f"--output={out}", f"--plot={png}"])
  assert ev.returncode == 0, ev.stderr[-4000:]
  assert "| 10 |" in ev.stdout and png.exists()
  result = json.loads(out.read_text())
  assert result["step"] == 6000 and result["episodes"] == 2
  for part in ("total", "trial_start", "chemistry", "rest"):
    assert abs(sum(result["by_trial"][part]) - result[part]) < 1e-4 * abs(result[part]) + 1e-6
  # Neither a checkpoint nor --bayes: a usage error naming both.
  bad = launch([os.path.join(ROOT, "experiments", "eval_world_model.py")])
  assert bad.returncode != 0 and "--workdir=DIR or --bayes" in bad.stderr + bad.stdout
