"""A sweep's settings: pinned in `<output_dir>/settings.json`, versioned, upgraded on resume.

A rerun with other settings is an error, never a silent mix. Only the planner budgets
(`GROWING`) and, on the evaluation set, the number of first episodes (`first_grows`) may grow.
Each change to what saved settings mean (a search switch added, renamed or retired) bumps
`FORMAT_VERSION` with one upgrade step from the version before, so that every committed sweep
resumes with the values it ran with, and a sweep that ran a retired switch is refused by name.
"""

from __future__ import annotations

import json
import os

from mbalchemy import formats

SETTINGS_FILE = "settings.json"


# Settings a sweep may grow: more planner budgets are more rows on the same episodes.
GROWING = ("expansions",)


def first_grows(saved: dict, settings: dict) -> bool:
  """Whether `settings` continue `saved` on more of the evaluation set's first episodes: the
  saved chunks are then the new sweep's first ones, which holds when every saved chunk is full
  (the saved count a multiple of the batch; the batch itself must not change). None is all
  1,000 episodes."""
  old, new, batch = saved.get("first"), settings.get("first"), settings.get("batch")
  if not (saved.get("evaluation_set") and settings.get("evaluation_set")):
    return False
  if not isinstance(old, int) or not isinstance(batch, int) or saved.get("batch") != batch:
    return False
  return old % batch == 0 and (new is None or (isinstance(new, int) and new > old))
# Labels saved beside the settings that do not define the results (the search preset's name:
# two presets with the same values are the same sweep); the first run's label is kept.
LABELS = ("search_preset",)


def saved_expansions(output_dir: str) -> list[int]:
  """The budgets of the sweep saved in output_dir ([] if none): a rerun that asks for other
  budgets adds rows beside them (`check_settings`)."""
  path = os.path.join(output_dir, SETTINGS_FILE)
  if not os.path.exists(path):
    return []
  return list(read_json(path, "the sweep's settings").get("expansions") or [])


def read_json(path: str, what: str):
  """A JSON file of a sweep; a truncated or corrupt one raises ValueError naming it and what to
  do (nothing else in the directory is touched)."""
  try:
    with open(path) as f:
      return json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    fix = ("delete it to recompute that chunk (the other chunks are kept)" if "chunk" in what
           else "restore it (e.g. from git) or use another --output_dir")
    raise ValueError(f"{path}: {what} is corrupt or truncated ({e}); {fix}") from e


def write_json(path: str, obj, **dump_kwargs) -> None:
  """Writes a JSON file atomically (a temporary file of this process, then `os.replace`), so
  concurrent readers and writers see the whole of one version or none."""
  tmp = f"{path}.{os.getpid()}.tmp"
  with open(tmp, "w") as f:
    json.dump(obj, f, **dump_kwargs)
  os.replace(tmp, path)


# Format versions of settings.json. A change to what saved settings mean (a search field added,
# renamed or retired) bumps `FORMAT_VERSION` and adds one upgrade step from the version before.
#   1: every settings.json written before versions (no "format_version" field; the search fields
#      below were added along the way);
#   2: the settings of 2026-12-17, with "format_version": 2 (and `played_action`, which
#      version 1 tied to the backup);
#   3: the settings of 2026-12-22, with the search's `first_trial_budget` (version 2 spent the
#      same budget at every step: 1);
#   4: the settings of 2026-12-22 (evening), with the search's `open_loop_weight` (version 3
#      priced a revealed leaf by its revealed value alone: 0);
#   5: the settings of 2026-12-23, with the search's `max_backup_support` (version 4 backed up
#      every search alike: 0);
#   6: the settings of 2026-12-23 (night), with the search's `pool_merged_values` (version 5
#      priced a merged child by its first sample's value: False);
#   7: the same night, `pool_merged_values` retired (commit ddcab18 holds it): a version-6 file
#      that ran it off reads as version 7; one that ran it on cannot be resumed;
#   8: the same night, `open_loop_weight` retired (commit 58ccfb0 holds it): likewise, a file
#      that ran it at 0 reads as version 8, one that mixed open-loop values cannot be resumed;
#   9: the settings of 2026-12-23 (late), with the search's `noop_ends_trial` (version 8
#      searched below a no-op like below any action: False);
#  10: the same night, `noop_ends_trial` retired (commit 0c4c60f holds it): a version-9 file
#      that ran it off reads as version 10; one that ran it on cannot be resumed; and the leaf
#      value "guess" retired (commit 73d8bad holds it): a file of any version that ran it
#      cannot be resumed;
#  11: the settings of 2026-12-24, with the search's `leaf_draws` (version 10 priced a revealed
#      leaf by the producing particle alone: 1);
#  12: the same day, `leaf_draws` retired (commit 6533c66 holds it): a version-11 file that ran
#      it at 1 reads as version 12; one that averaged more draws cannot be resumed;
#  13: the same day, with the search's `support_share` (version 12 counted every distinct
#      chemistry among the learned root's belief particles: 0);
#  14: the same day, `support_share` retired (commit 7b4dbbf holds it): a version-13 file that
#      ran it at 0 reads as version 14; one that shared the support cannot be resumed;
#  15: the same day, with the search's `history_cut` (version 14 let the real history reach the
#      learned root's belief particles only through the head: False);
#  16: the settings of 2026-12-24 (later), with the planners' `certain_plan` (version 15 played
#      the search's action at every step: False);
#  17: the settings of 2026-12-24 (latest), with the search's `particle_weights` (version 16
#      drew a leaf's particle uniformly among the kept ones: "uniform");
#  18: the same day, `particle_weights` retired (commit e2fc7dd holds it): a version-17 file
#      that ran it "uniform" reads as version 18; one that weighted cannot be resumed;
#  19: the settings of 2026-12-24 (evening), with the search's `reject_unexplained` (version
#      18 kept every sample of a learned expansion: False);
#  20: the same evening, `reject_unexplained` retired (commit 038efa5 holds it): a version-19
#      file that ran it off reads as version 20; one that rejected cannot be resumed;
#  21: the settings of 2026-12-24 (night), with the search's `root_prior` (version 20 searched
#      from a uniform prior at the root: 0);
#  22: the same night, `root_prior` retired (commit 40511f7 holds it): a version-21 file that
#      ran it at 0 reads as version 22; one that weighed plan votes cannot be resumed;
#  23: the same night, with the search's `info_prior` (version 22 searched from a uniform prior
#      at the root: 0);
#  24: the same night, `info_prior` retired (commit 1cda55d holds it): a version-23 file that
#      ran it at 0 reads as version 24; one that weighed outcome entropies cannot be resumed;
#  25: the settings of 2026-12-24 (late), with the planners' `cash_top` (version 24 played the
#      search's action beside a stone at the best corner: False);
#  26: the same night, `cash_top` retired (commit 4154c01 holds it): a version-25 file that ran
#      it off reads as version 26; one that cashed the top stones cannot be resumed;
#  27: the settings of 2026-12-25, with the search's `enumerate_outcomes` (version 26 drew the
#      Bayes model's K outcomes: False);
#  28: the same day, `enumerate_outcomes` retired (commit 47a6090 holds it): a version-27 file
#      that ran it off reads as version 28; one that enumerated cannot be resumed.
FORMAT_VERSION = 28
FORMAT_KEY = formats.FORMAT_KEY

# Version 1 -> 2: what a search ran with before each of these `SearchConfig` fields existed
# (fixed, whatever the defaults become).
_V1_SEARCH_DEFAULTS = {"horizon": "episode", "trial_length": 20, "leaf_value": "zero",
                       "root_selection": "uct", "gumbel_actions": 16, "gumbel_c_visit": 50.0,
                       "gumbel_c_scale": 0.1, "backup": "mean"}


def _upgrade_from_v1(saved: dict) -> dict:
  if isinstance(saved.get("search"), dict):
    search = {**_V1_SEARCH_DEFAULTS, **saved["search"]}
    # Version 1 played the action of highest Q exactly when the backup was the Bellman one.
    search.setdefault("played_action", "value" if search["backup"] == "max" else "visits")
    saved["search"] = search
  return saved


def _added(field: str, default):
  """The upgrade step that adds a search switch: an older file ran it at `default`."""
  def step(saved: dict) -> dict:
    if isinstance(saved.get("search"), dict):
      saved["search"] = {field: default, **saved["search"]}
    return saved
  return step


def _unchanged(saved: dict) -> dict:
  """The step into a version that added a switch the next version retires again."""
  return saved


def _refuse_retired(field: str, value, commit: str, date: str):
  raise ValueError(f"the sweep ran with search.{field}={value!r}, a switch retired on "
                   f"{date} (commit {commit} holds it); it cannot be resumed by this code")


def _retire(field: str, off, commit: str, date: str):
  """The upgrade step that drops a retired search switch: a file that ran it `off` reads as the
  next version; one that ran it otherwise is refused, naming the switch and its commit."""
  def step(saved: dict) -> dict:
    if isinstance(saved.get("search"), dict) and field in saved["search"]:
      value = saved["search"].pop(field)
      if value != off:
        _refuse_retired(field, value, commit, date)
    return saved
  return step


def _retire_value(field: str, value, commit: str, date: str):
  """The upgrade step that refuses a file whose search ran a since-retired `value` of `field`."""
  def step(saved: dict) -> dict:
    if isinstance(saved.get("search"), dict) and saved["search"].get(field) == value:
      _refuse_retired(field, value, commit, date)
    return saved
  return step


def _upgrade_from_v9(saved: dict) -> dict:
  saved = _retire("noop_ends_trial", False, "0c4c60f", "2026-12-23")(saved)
  return _retire_value("leaf_value", "guess", "73d8bad", "2026-12-23")(saved)


# Version v -> the step that makes it v + 1.
_UPGRADES = {
    1: _upgrade_from_v1,
    2: _added("first_trial_budget", 1),
    3: _added("open_loop_weight", 0.0),
    4: _added("max_backup_support", 0),
    5: _unchanged,  # `pool_merged_values`, retired by the next step.
    6: _retire("pool_merged_values", False, "ddcab18", "2026-12-23"),
    7: _retire("open_loop_weight", 0.0, "58ccfb0", "2026-12-23"),
    8: _unchanged,  # `noop_ends_trial`, retired by the next step.
    9: _upgrade_from_v9,
    10: _unchanged,  # `leaf_draws`.
    11: _retire("leaf_draws", 1, "6533c66", "2026-12-24"),
    12: _unchanged,  # `support_share`.
    13: _retire("support_share", 0.0, "7b4dbbf", "2026-12-24"),
    14: _added("history_cut", False),
    15: _added("certain_plan", False),
    16: _unchanged,  # `particle_weights`, retired by the next step.
    17: _retire("particle_weights", "uniform", "e2fc7dd", "2026-12-24"),
    18: _unchanged,  # `reject_unexplained`, retired by the next step.
    19: _retire("reject_unexplained", False, "038efa5", "2026-12-24"),
    20: _unchanged,  # `root_prior`, retired by the next step.
    21: _retire("root_prior", 0.0, "40511f7", "2026-12-24"),
    22: _unchanged,  # `info_prior`, retired by the next step.
    23: _retire("info_prior", 0.0, "1cda55d", "2026-12-24"),
    24: _unchanged,  # `cash_top`, retired by the next step.
    25: _retire("cash_top", False, "4154c01", "2026-12-24"),
    26: _unchanged,  # `enumerate_outcomes`, retired by the next step.
    27: _retire("enumerate_outcomes", False, "47a6090", "2026-12-25"),
}


def upgrade_settings(saved: dict, path: str = SETTINGS_FILE) -> dict:
  """Saved settings as the current version's (without the version field), step by step."""
  return formats.upgrade(saved, FORMAT_VERSION, _UPGRADES, path)


def check_settings(output_dir: str, settings: dict) -> None:
  """Writes settings.json (with its format version), or raises ValueError if the directory
  holds other settings (an older version's are upgraded first: `upgrade_settings`).

  The `GROWING` lists may grow (a sweep continued with more budgets): the saved ones must be
  part of the requested ones, which are then saved. So may `first`, on the evaluation set,
  when every saved chunk is full (`first_grows`).
  """
  os.makedirs(output_dir, exist_ok=True)
  path = os.path.join(output_dir, SETTINGS_FILE)
  settings = json.loads(json.dumps(settings))
  if os.path.exists(path):
    saved = upgrade_settings(read_json(path, "the sweep's settings"), path)
    ckpt, wanted = saved.get("checkpoint"), settings.get("checkpoint")
    if (isinstance(ckpt, str) and isinstance(wanted, str) and os.path.isabs(ckpt)
        and not os.path.isabs(wanted) and ckpt.endswith(os.sep + wanted)):
      saved["checkpoint"] = wanted  # Saved as an absolute path in another clone.
    grows = lambda k: (k in GROWING and isinstance(saved.get(k), list)
                       and isinstance(settings.get(k), list) and set(saved[k]) <= set(settings[k]))
    diff = {k: (saved.get(k), settings.get(k)) for k in set(saved) | set(settings)
            if saved.get(k) != settings.get(k) and not grows(k) and k not in LABELS
            and not (k == "first" and first_grows(saved, settings))}
    if diff:
      raise ValueError(f"{output_dir} holds a sweep with other settings (saved, requested): {diff}; "
                       "use another --output_dir or the same settings")
    strip = lambda d: {k: v for k, v in d.items() if k not in LABELS}
    if strip(saved) == strip(settings):
      return
  # Atomic: the tasks of a job array may start at once (they write the same file).
  write_json(path, {**settings, FORMAT_KEY: FORMAT_VERSION}, indent=1, sort_keys=True)
