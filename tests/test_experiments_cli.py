"""Experiment binaries: a missing optional extra is one line naming it, not a traceback."""

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT


def test_bench_search_names_the_missing_mctx_extra(monkeypatch, capsys):
  monkeypatch.syspath_prepend(os.path.join(ROOT, "experiments"))
  import bench_search  # pylint: disable=import-outside-toplevel
  monkeypatch.setitem(sys.modules, "mctx", None)  # `import mctx` now raises ImportError
  assert not bench_search.mctx_available()
  out = capsys.readouterr().out.strip().splitlines()
  assert len(out) == 1 and "mctx is not installed" in out[0] and ".[bench]" in out[0], out


@pytest.mark.parametrize("args,expected", [
    (["eval_world_model.py", "--workdir=/nonexistent/run"], "--workdir=/nonexistent/run: no config.json"),
    (["eval_world_model.py", "--episodes=abc"], "flag --episodes=abc"),
    (["architecture_table.py", "--rows=bogus", "--output_dir=/tmp/never"],
     "--rows: unknown ['bogus']"),
    (["train_world_model.py", "--config=configs/world_model.py:nosuch", "--workdir=/tmp/never"],
     "unknown preset 'nosuch'"),
    (["train_world_model.py", "--config=configs/world_model.py:smoke",
      "--config.model.obs_head=bad", "--workdir=/tmp/never"], "ModelConfig.obs_head='bad'"),
    (["evaluate_planner.py", "--checkpoint=/nonexistent/run", "--expansions=2", "--first=1",
      "--output_dir=/tmp/never"], "no checkpoints under /nonexistent/run"),
    (["evaluate_planner.py", "--expansions=0", "--output_dir=/tmp/never"], "--expansions must be"),
    (["evaluate_planner.py", "--queue", "--num_tasks=2", "--output_dir=/tmp/never"],
     "--queue with --num_tasks=2"),
    (["evaluate_planner.py", "--bayes_capacity=100", "--output_dir=/tmp/never"],
     "--bayes_capacity=100 must be a multiple of 32"),
    (["evaluate_planner.py", "--search=configs/search.py:nosuch", "--output_dir=/tmp/never"],
     "unknown search preset 'nosuch'"),
    (["evaluate_planner.py", "--search.bogus=1", "--output_dir=/tmp/never"],
     "--search.bogus: no such field"),
    (["train_world_model.py", "--config.model.bogus=1", "--workdir=/tmp/never"],
     "--config.model.bogus: no such field"),
    (["evaluate_planner.py", "--search.horizon=forever", "--output_dir=/tmp/never"],
     "SearchConfig.horizon='forever'"),
    (["evaluate_planner.py", "--search.first_trial_budget=0", "--output_dir=/tmp/never"],
     "SearchConfig.first_trial_budget=0: expected an int >= 1"),
    (["evaluate_planner.py", "--search.max_backup_support=-1", "--output_dir=/tmp/never"],
     "SearchConfig.max_backup_support=-1: expected an int >= 0"),
    (["evaluate_planner.py", "--search.belief_particles=48", "--output_dir=/tmp/never"],
     "--search.belief_particles=48: expected 0 or a positive multiple of 32"),
    (["tune_search.py", "--search.belief_particles=64", "--study_dir=/tmp/never"],
     "--search.belief_particles=0"),
    (["tune_search.py", "--search=configs/search.py:nosuch", "--study_dir=/tmp/never"],
     "unknown search preset 'nosuch'"),
    (["run_pipeline.py", "--search=configs/search.py:nosuch"], "unknown search preset 'nosuch'"),
    (["run_pipeline.py", "--model=artifacts/cpu_world_model_icl"],
     "--model=artifacts/cpu_world_model_icl has no belief head"),
    (["bench_search.py", "--search=configs/search.py:nosuch"], "unknown search preset 'nosuch'"),
    (["combine_sweeps.py", "--part=nodir", "--output_dir=/tmp/never"], "expected NAME=SWEEP_DIR"),
    (["compare_sweeps.py", "--baseline=a=/nonexistent"], "/nonexistent/results.json not found"),
    (["per_trial_report.py", "--row=nolabel"], "expected LABEL=SWEEP_DIR:ROW"),
    (["belief_support.py", "--particles=48"], "--particles=48: expected a positive multiple of 32"),
    (["profile_compiles.py"], "no command given"),
    (["profile_compiles.py", "--top=0", "--", "true"], "--top=0; expected an int >= 1"),
    (["per_trial_report.py", "--row=x=/nonexistent:planner_500"],
     "/nonexistent/chunks/planner_500: no such sweep row"),
])
@pytest.mark.slow
def test_binaries_report_bad_input_in_one_line_with_status_2(launch, args, expected):
  """A bad argument gives `<binary>: error: <message naming the value>` on stderr, no
  traceback, exit status 2 (experiments/cli.py)."""
  proc = launch([os.path.join(ROOT, "experiments", args[0]), *args[1:]])
  errors = [l for l in proc.stderr.splitlines() if ": error: " in l]
  assert proc.returncode == 2, proc.stderr[-2000:]
  assert len(errors) == 1 and expected in errors[0], proc.stderr[-2000:]
  assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("args", [
    ["eval_world_model.py", "--episodes=abc"],
    ["combine_sweeps.py", "--helpfull"],
])
def test_launcher_runs_a_binary_as_python_does(launch, args):
  """The launcher's fork of a binary prints and exits as `python <binary>` in a new process."""
  argv = [os.path.join(ROOT, "experiments", args[0]), *args[1:]]
  want = subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=ROOT,
                        timeout=300)
  got = launch(argv)
  assert (got.returncode, got.stdout, got.stderr) == (want.returncode, want.stdout, want.stderr)


def test_compare_sweeps_pairs_the_episodes(monkeypatch):
  """The paired difference by hand: returns (1, 2, 3) -> (2, 4, 3) differ by (1, 2, 0)."""
  monkeypatch.syspath_prepend(os.path.join(ROOT, "experiments"))
  import compare_sweeps  # pylint: disable=import-outside-toplevel
  mean, se = compare_sweeps.paired([1, 2, 3], [2, 4, 3])
  assert mean == pytest.approx(1.0) and se == pytest.approx(1.0 / 3 ** 0.5)


def test_compile_profile_tables_sum_by_test_and_by_program():
  """`profile_compiles.tables` on three hand-made events: totals per event, per test, per program."""
  sys.path.insert(0, os.path.join(ROOT, "experiments"))
  try:
    import profile_compiles  # pylint: disable=import-outside-toplevel
  finally:
    sys.path.pop(0)
  events = [
      {"event": "backend_compile_duration", "fun": "jit(step)", "s": 2.0, "test": "t.py::a"},
      {"event": "backend_compile_duration", "fun": "jit(step)", "s": 3.0, "test": "t.py::b"},
      {"event": "jaxpr_trace_duration", "fun": "step", "s": 0.5, "test": "t.py::b"},
  ]
  lines = profile_compiles.tables(events, top=5).splitlines()
  assert "| backend compile | 2 | 5.0 |" in lines and "| tracing | 1 | 0.5 |" in lines
  assert lines.index("| `t.py::b` | 0.5 | 0.0 | 3.0 |") < lines.index("| `t.py::a` | 0.0 | 0.0 | 2.0 |")
  assert "| `jit(step)` | 2 | 5.0 | 2 |" in lines
