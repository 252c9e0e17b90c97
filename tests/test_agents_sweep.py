"""Sweeps: resume after interruption equals an uninterrupted run; mismatched settings are refused."""

import json
import os

import numpy as np
import pytest

from mbalchemy import search
from mbalchemy.agents import evaluation, sweep
from tests.conftest import ROOT, fast_compile_env


def _settings(seed=0):
  return evaluation.settings_for(
      evaluation_set=True, first=12, episodes=None, level="perceptual_mapping_randomized_with_random_bottleneck",
      seed=seed, batch=4, expansions=[], checkpoint=None, checkpoint_step=None,
      search_config=search.SearchConfig())


def _grown(first, **kw):
  return {**_settings(), "first": first, **kw}


def test_first_may_grow_only_over_full_chunks_of_the_evaluation_set(tmp_path):
  """`first` may grow when every saved chunk is full (8 of batch 4, to 12 or to all), not from
  a partial last chunk (6 of batch 4), not down, not with another batch, not off the
  evaluation set (its episodes depend on their count)."""
  for grown in (12, None):
    d = str(tmp_path / f"ok{grown}")
    sweep.check_settings(d, _grown(8))
    sweep.check_settings(d, _grown(grown))
    assert json.loads(open(os.path.join(d, sweep.SETTINGS_FILE)).read())["first"] == grown
  cases = {"partial": (_grown(6), _grown(12)), "down": (_grown(8), _grown(4)),
           "batch": (_grown(8), _grown(12, batch=2)),
           "seeded": (_grown(8, evaluation_set=False), _grown(12, evaluation_set=False))}
  for name, (saved, requested) in cases.items():
    d = str(tmp_path / name)
    sweep.check_settings(d, saved)
    with pytest.raises(ValueError, match="other settings"):
      sweep.check_settings(d, requested)


@pytest.mark.slow
def test_a_sweep_grown_to_more_episodes_equals_one_run_on_them(tmp_path):
  rows = evaluation.baseline_rows()
  whole = evaluation.run(str(tmp_path / "whole"), _settings(), rows, progress=False)
  evaluation.run(str(tmp_path / "grown"), _grown(8), rows, progress=False)
  grown = evaluation.run(str(tmp_path / "grown"), _settings(), rows, progress=False)
  for name in whole:
    np.testing.assert_array_equal(grown[name]["trial_returns"], whole[name]["trial_returns"])
    assert grown[name]["n"] == 12


@pytest.mark.slow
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
  # A chunk cut short is named with what to do, and nothing else is touched; deleting it
  # recomputes it.
  chunk = tmp_path / "part" / "chunks" / "random_heuristic" / "000004.json"
  good = chunk.read_text()
  chunk.write_text(good[:20])
  before = {p: p.read_bytes() for p in (tmp_path / "part").rglob("*.json") if p != chunk}
  with pytest.raises(ValueError, match=r"000004\.json: a result chunk is corrupt or truncated.*"
                                       r"delete it to recompute"):
    evaluation.run(str(tmp_path / "part"), _settings(), rows, progress=False)
  assert {p: p.read_bytes() for p in before} == before and chunk.read_text() == good[:20]
  chunk.unlink()
  again = evaluation.run(str(tmp_path / "part"), _settings(), rows, progress=False)
  np.testing.assert_array_equal(again["random_heuristic"]["trial_returns"],
                                full["random_heuristic"]["trial_returns"])
  (tmp_path / "part" / "settings.json").write_text("{")
  with pytest.raises(ValueError, match="settings.json: the sweep's settings is corrupt"):
    evaluation.run(str(tmp_path / "part"), _settings(), rows, progress=False)


_SHARDED_SWEEP = r"""
import json, sys
sys.path.insert(0, {root!r})
import numpy as np, jax
from jax.sharding import Mesh
from mbalchemy import search
from mbalchemy.agents import adapters, sweep
from mbalchemy.env import levels
from mbalchemy.model import testing
from mbalchemy import model as wm
assert jax.device_count() == 4, jax.devices()
net = wm.WorldModel(testing.tiny_config())
# Committed to one device, as restored checkpoints are.
params = jax.device_put(testing.random_params(net), jax.devices()[0])
env_params = levels.make_params()
rows = [sweep.Row("learned", adapters.learned_planner(net, search.SearchConfig(max_depth=4), 6), params),
        sweep.Row("oracle", adapters.oracle_planner(env_params, search.SearchConfig(), 6), None),
        # The batched step of `certain_plan` (every oracle root is certain: the plan, no search).
        sweep.Row("certain", adapters.oracle_planner(env_params, search.SearchConfig(
            certain_plan=True), 6), None)]
settings = dict(evaluation_set=True, first=6, episodes=None,
                level="perceptual_mapping_randomized_with_random_bottleneck", seed=3, batch=6)  # one chunk of 6: padded to 8 on 4 devices
out = {{}}
for n in (1, 4):
  mesh = Mesh(np.asarray(jax.devices()[:n]), ("data",))
  res = sweep.run_rows({tmp!r} + f"/mesh{{n}}", settings, rows, progress=False, mesh=mesh)
  out[n] = {{k: v["trial_returns"].tolist() for k, v in res.items()}}
  # evaluate_fixed on the mesh, in a batch of 6 as the sweep's.
  from mbalchemy import agents
  from mbalchemy.env import evaluation_set
  es = evaluation_set.load(first=6)
  fixed = agents.evaluate_fixed(rows[1].policy, jax.random.key(5), env_params, es.chemistry,
                                es.items, batch_size=6, mesh=mesh)
  out[n]["evaluate_fixed"] = np.asarray(fixed.trial_returns).tolist()
print(json.dumps(out))
"""


@pytest.mark.slow
def test_sweep_on_four_devices_equals_one_device(launch, tmp_path):
  """Episodes split over 4 fake CPU devices (shard_map; a chunk of 6 padded to 8) give the same
  returns as 1 device, in a sweep and in `evaluate_fixed`; so does the planners' batched step
  (`certain_plan`), whose oracle plays the released search oracle."""
  from mbalchemy.env import evaluation_set
  proc = launch(["-c", _SHARDED_SWEEP.format(root=ROOT, tmp=str(tmp_path))],
                env=fast_compile_env(num_devices=4))
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  for name in ("learned", "oracle", "certain", "evaluate_fixed"):
    np.testing.assert_array_equal(out["1"][name], out["4"][name])
  np.testing.assert_array_equal(out["4"]["certain"], evaluation_set.load(6).search_oracle)
  assert np.shape(out["4"]["evaluate_fixed"]) == (6, 10)
  assert np.asarray(out["1"]["oracle"]).sum() != 0  # the planner collected something


@pytest.mark.slow
def test_two_processes_of_a_job_array_equal_one_process(tmp_path):
  """`evaluate_planner.py --task_index=i --num_tasks=2` run as two concurrent processes into one
  directory computes each chunk once (task i: chunks i, i + 2, ...) and the table equals one
  process's; a task that still misses the other's chunks writes no table."""
  import subprocess
  import sys
  binary = os.path.join(ROOT, "experiments", "evaluate_planner.py")
  common = ["--nooracle_planner", "--evaluation_set", "--first=6", "--batch=2", "--seed=3",
            "--search=configs/search.py:main_job"]

  def launch(out, *extra):
    return subprocess.Popen([sys.executable, binary, *common, f"--output_dir={out}", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env=fast_compile_env())

  # The one-process run first: the two tasks then find its programs in the suite's compilation
  # cache (tests/conftest.py) and spend their time on running concurrently, not on compiling.
  def finish(*procs):
    for proc in procs:
      _, err = proc.communicate(timeout=600)
      assert proc.returncode == 0, err[-3000:]

  finish(launch(tmp_path / "one"))
  finish(*[launch(tmp_path / "split", f"--task_index={i}", "--num_tasks=2") for i in range(2)])
  if not (tmp_path / "split" / "results.json").exists():  # both finished before the other
    final = launch(tmp_path / "split")
    assert final.wait(timeout=600) == 0
  rows = lambda d: json.loads((tmp_path / d / "results.json").read_text())["rows"]
  a, b = rows("one"), rows("split")
  saved = json.loads((tmp_path / "one" / sweep.SETTINGS_FILE).read_text())  # The preset's values.
  assert saved["search_preset"] == "main_job (horizon=trial, leaf_value=cash_in)"
  assert (saved["search"]["horizon"], saved["search"]["leaf_value"]) == ("trial", "cash_in")
  assert set(a) == set(b) == {"random_heuristic", "oracle"}
  for name in a:
    np.testing.assert_array_equal(a[name]["trial_returns"], b[name]["trial_returns"])
  # In-process: task 1 of 2 alone computes its chunks only and returns no complete row.
  part = sweep.run_rows(str(tmp_path / "alone"), _settings(), evaluation.baseline_rows(),
                        progress=False, task_index=1, num_tasks=2)
  assert part == {}
  assert sorted(os.listdir(tmp_path / "alone" / "chunks" / "random_heuristic")) == ["000004.json"]
  assert sorted(os.listdir(tmp_path / "alone" / "chunks" / "oracle")) == ["000000.json",
                                                                          "000008.json"]
  with pytest.raises(ValueError, match="task_index=2, num_tasks=2"):
    sweep.run_rows(str(tmp_path / "alone"), _settings(), [], progress=False, task_index=2,
                   num_tasks=2)


def test_settings_saved_before_a_search_field_existed_still_resume(tmp_path):
  """A settings.json whose "search" lacks a field added later (here `horizon`) matches the
  same settings with that field at the value the search had before it existed ("episode"),
  and no other value of it."""
  import dataclasses
  from mbalchemy.search import SearchConfig
  settings = {"seed": 0, "batch": 2, "search": dataclasses.asdict(SearchConfig())}
  old = dict(settings, search={k: v for k, v in settings["search"].items() if k != "horizon"})
  (tmp_path / sweep.SETTINGS_FILE).write_text(json.dumps(old))
  sweep.check_settings(str(tmp_path), settings)
  other = dict(settings, search=dataclasses.asdict(SearchConfig(horizon="trial")))
  with pytest.raises(ValueError, match="other settings"):
    sweep.check_settings(str(tmp_path), other)


def test_settings_carry_their_format_version_and_version_1_is_upgraded(tmp_path):
  """A new settings.json holds the current format version and reads back as the settings; the
  version-1 defaults fill only an unversioned file (a current file lacking a field is another
  sweep); a version from the future is refused naming the file."""
  import dataclasses
  from mbalchemy.search import SearchConfig
  settings = {"seed": 0, "batch": 2, "search": dataclasses.asdict(SearchConfig())}
  sweep.check_settings(str(tmp_path / "new"), settings)
  saved = json.loads((tmp_path / "new" / sweep.SETTINGS_FILE).read_text())
  assert saved[sweep.FORMAT_KEY] == sweep.FORMAT_VERSION == 28
  assert sweep.upgrade_settings(saved) == settings
  sweep.check_settings(str(tmp_path / "new"), settings)  # Resumes.
  lacking = dict(saved, search={k: v for k, v in saved["search"].items() if k != "backup"})
  (tmp_path / "v2").mkdir()
  (tmp_path / "v2" / sweep.SETTINGS_FILE).write_text(json.dumps(lacking))
  with pytest.raises(ValueError, match="other settings"):
    sweep.check_settings(str(tmp_path / "v2"), settings)
  (tmp_path / "v2" / sweep.SETTINGS_FILE).write_text(json.dumps({**lacking, sweep.FORMAT_KEY: 1}))
  sweep.check_settings(str(tmp_path / "v2"), settings)  # Version 1: backup was "mean".
  # Version 1 played the action of highest Q exactly under the Bellman backup.
  bellman = dataclasses.asdict(SearchConfig(backup="max", played_action="value"))
  v1 = {k: v for k, v in bellman.items() if k != "played_action"}
  (tmp_path / "max").mkdir()
  (tmp_path / "max" / sweep.SETTINGS_FILE).write_text(json.dumps(dict(settings, search=v1)))
  sweep.check_settings(str(tmp_path / "max"), dict(settings, search=bellman))
  with pytest.raises(ValueError, match="other settings"):
    sweep.check_settings(str(tmp_path / "max"), dict(settings, search=dict(
        bellman, played_action="visits")))
  (tmp_path / "v29").mkdir()
  (tmp_path / "v29" / sweep.SETTINGS_FILE).write_text(json.dumps({**saved, sweep.FORMAT_KEY: 29}))
  with pytest.raises(ValueError,
                     match=r"v29/settings.json has format_version=29.*versions 1 to 28"):
    sweep.check_settings(str(tmp_path / "v29"), settings)


# Version v lacked one search field: its sweeps resume with the value it ran with, and only so.
# (version, the field, the base settings, a setting of the field that version never ran)
_FIELD_ADDED = [
    (2, "first_trial_budget", {}, {"first_trial_budget": 4}),  # One budget at every step.
    (4, "max_backup_support", {}, {"max_backup_support": 1}),  # Every search backed up alike.
    (14, "history_cut", {}, {"history_cut": True}),  # The particles the head gave.
    (15, "certain_plan", {}, {"certain_plan": True}),  # The search's action at every step.
]


@pytest.mark.parametrize("version,field,base,never", _FIELD_ADDED,
                         ids=[f"v{row[0]}" for row in _FIELD_ADDED])
def test_older_settings_resume_with_the_value_they_ran_with(tmp_path, version, field, base, never):
  import dataclasses
  from mbalchemy.search import SearchConfig
  settings = {"seed": 0, "batch": 2, "search": dataclasses.asdict(SearchConfig(**base))}
  old = {k: v for k, v in settings["search"].items() if k != field}
  (tmp_path / sweep.SETTINGS_FILE).write_text(json.dumps(
      dict(settings, search=old, **{sweep.FORMAT_KEY: version})))
  sweep.check_settings(str(tmp_path), settings)
  with pytest.raises(ValueError, match=field):
    sweep.check_settings(str(tmp_path), dict(settings, search=dataclasses.asdict(
        SearchConfig(**never))))


# (the version that last held a retired switch, the switch, its value when off, a value on)
_RETIRED = [(6, "pool_merged_values", False, True), (7, "open_loop_weight", 0.0, 0.5),
            (9, "noop_ends_trial", False, True), (8, "leaf_value", "zero", "guess"),
            (11, "leaf_draws", 1, 4), (13, "support_share", 0.0, 0.1),
            (17, "particle_weights", "uniform", "posterior"),
            (19, "reject_unexplained", False, True), (21, "root_prior", 0.0, 0.5),
            (23, "info_prior", 0.0, 0.5), (25, "cash_top", False, True),
            (27, "enumerate_outcomes", False, True)]


@pytest.mark.parametrize("version,field,off,on", _RETIRED, ids=[r[1] for r in _RETIRED])
def test_a_retired_switch_resumes_only_where_it_was_off(tmp_path, version, field, off, on):
  """A sweep that ran a since-retired switch off resumes as today's settings; one that ran it
  on is refused, naming the switch; one from before the switch existed resumes too."""
  import dataclasses
  from mbalchemy.search import SearchConfig
  settings = {"seed": 0, "batch": 2, "search": dataclasses.asdict(SearchConfig())}
  for name, saved in (("off", dict(settings["search"], **{field: off})),
                       ("on", dict(settings["search"], **{field: on})),
                       ("before", settings["search"])):
    (tmp_path / name).mkdir()
    (tmp_path / name / sweep.SETTINGS_FILE).write_text(json.dumps(dict(
        settings, search=saved, **{sweep.FORMAT_KEY: version if name != "before" else 2})))
  sweep.check_settings(str(tmp_path / "off"), settings)
  sweep.check_settings(str(tmp_path / "before"), settings)
  with pytest.raises(ValueError, match=f"{field}={on!r}, a switch retired"):
    sweep.check_settings(str(tmp_path / "on"), settings)


def test_a_sweep_grows_by_budgets_and_nothing_else(tmp_path):
  """More budgets on the same episodes add rows: the saved budgets must be among the requested
  ones, which are then saved; any other difference is still refused."""
  settings = {"seed": 0, "batch": 2, "expansions": [100, 500]}
  assert sweep.saved_expansions(str(tmp_path)) == []
  sweep.check_settings(str(tmp_path), settings)
  sweep.check_settings(str(tmp_path), dict(settings, expansions=[100, 500, 2500]))
  assert sweep.saved_expansions(str(tmp_path)) == [100, 500, 2500]
  with pytest.raises(ValueError, match=r"'expansions': \(\[100, 500, 2500\], \[5000\]\)"):
    sweep.check_settings(str(tmp_path), dict(settings, expansions=[5000]))
  with pytest.raises(ValueError, match="'seed'") as error:
    sweep.check_settings(str(tmp_path), dict(settings, seed=1, expansions=[100, 500, 2500, 5000]))
  assert "expansions" not in str(error.value)
  assert sweep.saved_expansions(str(tmp_path)) == [100, 500, 2500]


def test_combined_table_names_each_sweeps_rows_and_keeps_one_baseline(tmp_path):
  """Finished sweeps of one planner under two names: the rows are prefixed with their sweep's
  name, planners come first (by curve, then budget: a curve may join two sweeps), and the
  baseline they all hold appears once (the first's)."""
  def fake(path, mean, e=100):
    row = lambda kind, label, e=None: {"kind": kind, "label": label, "expansions": e,
                                       "mean": mean, "se": 1.0, "n": 4, "wall_s": 1.0,
                                       "series": "Bayes-model planner" if e else None}
    os.makedirs(path)
    with open(os.path.join(path, "results.json"), "w") as f:
      json.dump({"settings": {"seed": 0}, "rows": {
          f"bayes_planner_{e}": row("bayes_planner", f"Bayes-model planner (# expansions {e})", e),
          "random_heuristic": row("baseline", "Random heuristic")}}, f)
  fake(str(tmp_path / "a"), 10.0)
  fake(str(tmp_path / "b"), 20.0)
  fake(str(tmp_path / "c"), 30.0, e=50)
  rows = evaluation.write_combined(str(tmp_path / "out"), {"a/": str(tmp_path / "a"),
                                                            "b/": str(tmp_path / "b"),
                                                            "c/": str(tmp_path / "c")},
                                   "caption", {"a/": "as printed", "b/": "ours", "c/": "ours"})
  assert list(rows) == ["a/bayes_planner_100", "c/bayes_planner_50", "b/bayes_planner_100",
                        "a/random_heuristic"]
  assert rows["b/bayes_planner_100"]["label"] == "ours: Bayes-model planner (# expansions 100)"
  assert rows["a/random_heuristic"]["mean"] == 10.0
  md = (tmp_path / "out" / "results.md").read_text()
  assert "as printed: Bayes-model planner" in md and md.count("Random heuristic") == 1
  assert (tmp_path / "out" / "results.png").exists()


def test_checkpoint_paths_are_portable_and_old_absolute_ones_resume(tmp_path):
  """Sweep settings name a checkpoint inside the repository relative to its root, so a committed
  sweep resumes in any clone; one saved as an absolute path in another clone still resumes."""
  assert evaluation.portable_path("artifacts/cpu_world_model_icl") == "artifacts/cpu_world_model_icl"
  assert os.path.isabs(evaluation.portable_path(str(tmp_path / "run")))
  settings = dict(_settings(), checkpoint="artifacts/cpu_world_model_icl")
  out = tmp_path / "sweep"
  out.mkdir()
  old = dict(settings, checkpoint="/elsewhere/clone/artifacts/cpu_world_model_icl")
  (out / "settings.json").write_text(json.dumps(old))
  sweep.check_settings(str(out), settings)  # Accepted; the saved file is left as it was.
  assert json.loads((out / "settings.json").read_text()) == old
  with pytest.raises(ValueError, match="other settings"):
    sweep.check_settings(str(out), dict(settings, checkpoint="artifacts/cpu_world_model_v3"))


def test_row_info_is_typed_and_saves_only_what_it_says():
  """A row's description is a `RowInfo`: an unknown kind is refused, and results keep only the
  fields that say something (a baseline has no budget, series or checkpoint)."""
  info = sweep.RowInfo(label="Bayes-model planner (# expansions 500)", kind="bayes_planner",
                       expansions=500, series="Bayes-model planner", paper_row=True,
                       capacity=2048)
  assert info.as_dict() == {"label": "Bayes-model planner (# expansions 500)",
                            "kind": "bayes_planner", "expansions": 500,
                            "series": "Bayes-model planner", "paper_row": True, "capacity": 2048}
  assert sweep.RowInfo(label="Random heuristic", quoted_key="random heuristic").as_dict() == {
      "label": "Random heuristic", "kind": "baseline", "quoted_key": "random heuristic"}
  with pytest.raises(ValueError, match="RowInfo.kind='bayes'"):
    sweep.RowInfo(label="x", kind="bayes")
