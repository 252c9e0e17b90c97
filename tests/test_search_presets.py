"""Named search presets (configs/search.py): what each one sets, the label a sweep saves, and
that sweeps saved before the presets resume under the preset that names their settings."""

import dataclasses
import json
import os
import shutil

import pytest

from configs import search as presets
from mbalchemy.agents import evaluation, sweep
from mbalchemy.search import SearchConfig
from tests.conftest import ROOT


@pytest.mark.parametrize("name", presets.PRESETS)
def test_every_preset_is_a_valid_search(name):
  c = presets.get_config(name)
  config = presets.search_config(c)
  assert isinstance(config, SearchConfig) and c.preset == name
  assert set(c.keys()) == set(presets.SEARCH_FIELDS + presets.PLANNER_FIELDS) | {"preset"}


def test_the_presets_hold_the_measured_settings():
  paper = presets.search_config(presets.get_config("paper"))
  assert (paper.q_transform, paper.horizon, paper.leaf_value, paper.temperature, paper.c1,
          paper.c2, paper.num_samples, paper.discount) == ("none", "episode", "zero", 0.55, 0.57,
                                                           16.15, 3, 0.99)
  assert not presets.get_config("paper").distinct_actions
  assert presets.search_config(presets.get_config("default")) == SearchConfig()
  assert presets.get_config("default").distinct_actions
  bayes = presets.search_config(presets.get_config("best_bayes"))
  assert (bayes.horizon, bayes.leaf_value, bayes.temperature, bayes.c1, bayes.c2) == (
      "trial", "revealed", 0.0, 7.78, 7.07)
  v2 = presets.search_config(presets.get_config("best_bayes_v2"))
  assert v2 == dataclasses.replace(bayes, num_samples=6, max_backup_support=1)
  oracle = presets.search_config(presets.get_config("best_oracle"))
  assert ((oracle.horizon, oracle.leaf_value, oracle.backup, oracle.played_action)
          == ("trial", "revealed", "max", "value"))
  learned = presets.get_config("best_learned")
  assert (presets.search_config(learned), learned.belief_particles) == (bayes, 1024)
  learned_v2 = presets.get_config("best_learned_v2")
  assert (presets.search_config(learned_v2), learned_v2.belief_particles) == (
      dataclasses.replace(bayes, history_cut=True), 1024)
  learned_v3 = presets.get_config("best_learned_v3")
  assert (presets.search_config(learned_v3), learned_v3.belief_particles) == (
      dataclasses.replace(bayes, history_cut=True, certain_plan=True), 1024)
  job = presets.search_config(presets.get_config("main_job"))
  assert (job.horizon, job.leaf_value, job.temperature) == ("trial", "cash_in", 0.55)


def test_the_reference_rows_of_a_history_cut_search_run_without_it():
  """`best_learned_v2` cuts the learned root's particles by the history, which the Bayes- and
  oracle-model adapters refuse (their roots hold the exact posterior): a sweep's reference rows
  search with everything else of it and without the cut."""
  from mbalchemy import env as aenv
  config = presets.search_config(presets.get_config("best_learned_v2"))
  rows = evaluation.planner_rows([7], config, checkpoint=None, env_params=aenv.make_params(),
                                 bayes_planner=True)
  assert [r.name for r in rows] == ["bayes_planner_7", "oracle_planner_7"]
  assert all(r.info.kind in ("bayes_planner", "oracle_planner") for r in rows)


def test_label_names_the_preset_and_what_differs_from_the_default():
  assert presets.describe(presets.get_config("default")) == "default"
  c = presets.get_config("main_job")
  assert presets.describe(c) == "main_job (horizon=trial, leaf_value=cash_in)"
  c.c1 = 1.0
  assert presets.describe(c) == "main_job (c1=1.0, horizon=trial, leaf_value=cash_in)"


def test_bad_presets_and_fields_are_named():
  with pytest.raises(ValueError, match="unknown search preset 'nosuch'"):
    presets.get_config("nosuch")
  c = presets.get_config("default")
  c.horizon = "forever"
  with pytest.raises(ValueError, match="SearchConfig.horizon='forever'"):
    presets.search_config(c)


def _settings(search_name, **extra):
  c = presets.get_config(search_name)
  for k, v in extra.items():
    c[k] = v
  return evaluation.settings_for(
      evaluation_set=True, first=20, episodes=100, level="perceptual_mapping_randomized_with_random_bottleneck",
      seed=0, batch=20, expansions=[500], checkpoint="artifacts/cpu_world_model_icl_value",
      checkpoint_step=None, search_config=presets.search_config(c), distinct_only=c.distinct_actions,
      bayes_capacity=2048, search_preset=presets.describe(c), belief_particles=c.belief_particles)


def test_a_sweep_saved_before_the_presets_resumes_under_its_preset(tmp_path):
  """The committed sweep of the belief head's revealed values (saved without a preset label)
  resumes with `best_learned` and the overrides of its earlier setting (the head at every child,
  the paper's C1, C2) on the same episodes; the label is kept, never compared, and any other
  value, `best_learned` as it stands included, is refused."""
  earlier = {"c1": 0.57, "c2": 16.15, "belief_particles": 0}
  committed = os.path.join(ROOT, "docs", "sweeps", "learned_leaf_revealed", sweep.SETTINGS_FILE)
  out = tmp_path / "sweep"
  out.mkdir()
  shutil.copy(committed, out / sweep.SETTINGS_FILE)
  sweep.check_settings(str(out), _settings("best_learned", **earlier))
  saved = json.loads((out / sweep.SETTINGS_FILE).read_text())
  assert "search_preset" not in saved  # Unchanged: only the label differed.
  for other in ({**earlier, "c1": 1.0}, {}):
    with pytest.raises(ValueError, match="other settings"):
      sweep.check_settings(str(out), _settings("best_learned", **other))
  fresh = tmp_path / "fresh"
  sweep.check_settings(str(fresh), _settings("best_learned"))
  saved = json.loads((fresh / sweep.SETTINGS_FILE).read_text())
  assert saved["search_preset"] == ("best_learned (c1=7.78, c2=7.07, temperature=0.0, horizon=trial, "
                                    "leaf_value=revealed, belief_particles=1024)")
  assert saved["belief_particles"] == 1024
  assert saved["search"] == dataclasses.asdict(presets.search_config(presets.get_config("best_learned")))
  # Another preset with the same values is the same sweep (its label is not compared).
  same = _settings("best_learned")
  same["search_preset"] = "custom (the same values)"
  sweep.check_settings(str(fresh), same)
