"""Bayesian optimisation of the search hyperparameters with optuna (a resumable SQLite study).

  pip install -e '.[tune]'
  python experiments/tune_search.py --study_dir=results/tune_bayes_1250 --model=bayes \
      --expansions=1250 --episodes=50 --trials=20
  # C1 and C2 only, with T = 0, the trial horizon and revealed leaf values held fixed:
  python experiments/tune_search.py --study_dir=results/tune_bayes_500 --model=bayes \
      --expansions=500 --tune=c1 --tune=c2 --search=configs/search.py:best_bayes --trials=20

The fields that are not tuned keep the values of the `--search` preset (configs/search.py,
default `default`; `--search.<field>=` overrides one).

The objective is the mean return of the planner on --episodes episodes drawn from the level's
prior with --episode_seed, none of whose chemistries is in the evaluation set
(`mbalchemy.agents.tuning`). The study lives in <study_dir>/study.db: rerunning the command adds
--trials more trials to it (settings that define the objective are pinned; other settings are
refused). The first trial is the paper's settings. Each run rewrites <study_dir>/trials.md (every
trial, best first), best.json and history.png, and prints the evaluate_planner command that
reports the best settings on the evaluation set.
"""

from __future__ import annotations

import cpu_devices  # noqa: F401  (first: one XLA CPU device per core)

import dataclasses
import json
import os

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)
import search_flags  # --search=configs/search.py:<preset>

from mbalchemy.agents import tuning
from mbalchemy.search import SearchConfig

_STUDY_DIR = flags.DEFINE_string("study_dir", None, "Study directory (resumed if it exists).",
                                 required=True)
_MODEL = flags.DEFINE_enum("model", "bayes", list(tuning.MODELS), "Planner model.")
_EXPANSIONS = flags.DEFINE_integer("expansions", 1250, "Expansions per step.", lower_bound=1)
_EPISODES = flags.DEFINE_integer("episodes", 50, "Tuning episodes.", lower_bound=2)
_EPISODE_SEED = flags.DEFINE_integer("episode_seed", 2026, "Seed of the tuning episodes.")
_SEED = flags.DEFINE_integer("seed", 0, "Planner seed (the same in every trial).")
_BATCH = flags.DEFINE_integer("batch", 50, "Episodes per lockstep batch.", lower_bound=1)
_TRIALS = flags.DEFINE_integer("trials", 10, "Trials to add in this run.", lower_bound=0)
_TUNE = flags.DEFINE_multi_enum("tune", ["c1", "c2", "temperature"],
                                ["c1", "c2", "temperature", "horizon", "leaf_value",
                                 "root_selection", "backup", "played_action"],
                                "Hyperparameters to tune; the others stay "
                                "at the values of the --search preset.")
_SEARCH = search_flags.define()

PAPER = {"c1": 0.57, "c2": 16.15, "temperature": 0.55}


def suggest(trial, tune, base: SearchConfig, model: str = "bayes") -> SearchConfig:
  """The trial's SearchConfig: the tuned fields from optuna, the others from `base`
  (`model`'s leaf values: "learned" is the learned model's alone; its "revealed" and "learned"
  need the checkpoint's belief and value heads)."""
  values = {}
  if "c1" in tune:
    values["c1"] = trial.suggest_float("c1", 0.01, 10.0, log=True)
  if "c2" in tune:
    values["c2"] = trial.suggest_float("c2", 0.5, 500.0, log=True)
  if "temperature" in tune:
    values["temperature"] = trial.suggest_float("temperature", 0.02, 2.0, log=True)
  for name, choices in (("horizon", SearchConfig.HORIZONS),
                        ("leaf_value", [v for v in SearchConfig.LEAF_VALUES
                                        if model == "learned" or v != "learned"]),
                        ("root_selection", SearchConfig.ROOT_SELECTIONS),
                        ("backup", SearchConfig.BACKUPS),
                        ("played_action", SearchConfig.PLAYED_ACTIONS)):
    if name in tune:
      values[name] = trial.suggest_categorical(name, list(choices))
  return dataclasses.replace(base, **values)


def pinned_settings(setup: search_flags.Search) -> dict:
  """What defines the objective. The base search fields are pinned as four keys (what the
  studies saved before the presets) plus every other field whose value differs from the
  `default` preset, so an earlier study resumes with the same command's values."""
  base = setup.config
  pinned = {"model": _MODEL.value, "expansions": _EXPANSIONS.value, "episodes": _EPISODES.value,
            "episode_seed": _EPISODE_SEED.value, "seed": _SEED.value, "tune": sorted(_TUNE.value),
            "horizon": base.horizon, "leaf_value": base.leaf_value,
            "temperature": base.temperature, "backup": base.backup}
  default = search_flags.presets.get_config("default")
  for name in search_flags.presets.SEARCH_FIELDS + ("distinct_actions",):
    value = getattr(base, name) if name != "distinct_actions" else setup.distinct_actions
    if name not in pinned and value != default[name]:
      pinned[name] = value
  return pinned


def write_reports(study, study_dir: str) -> dict:
  """trials.md, best.json and history.png; returns the best trial's record."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  done = [t for t in study.trials if t.value is not None]
  names = sorted({k for t in done for k in t.params})
  lines = ["| trial | mean return | s.e. | " + " | ".join(names) + " |",
           "|---:|---:|---:|" + "---:|" * len(names)]
  for t in sorted(done, key=lambda t: -t.value):
    cells = [f"{t.params[n]:.3g}" if isinstance(t.params.get(n), float) else str(t.params.get(n))
             for n in names]
    lines.append(f"| {t.number} | {t.value:.1f} | {t.user_attrs.get('se', float('nan')):.1f} | "
                 + " | ".join(cells) + " |")
  with open(os.path.join(study_dir, "trials.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  best = study.best_trial
  record = {"trial": best.number, "mean": best.value, "se": best.user_attrs.get("se"),
            "params": best.params, "settings": study.user_attrs.get("settings")}
  with open(os.path.join(study_dir, "best.json"), "w") as f:
    json.dump(record, f, indent=1)
  fig, ax = plt.subplots(figsize=(6, 3.5))
  numbers = [t.number for t in done]
  ax.plot(numbers, [t.value for t in done], "o", label="trial")
  running = [max(t.value for t in done[:i + 1]) for i in range(len(done))]
  ax.plot(numbers, running, "-", label="best so far")
  ax.set_xlabel("trial")
  ax.set_ylabel("mean return (tuning episodes)")
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(os.path.join(study_dir, "history.png"), dpi=120)
  plt.close(fig)
  return record


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  try:
    import optuna  # pylint: disable=import-outside-toplevel
  except ImportError:
    raise app.UsageError("optuna is not installed: pip install -e '.[tune]'") from None
  study_dir = _STUDY_DIR.value
  os.makedirs(study_dir, exist_ok=True)
  optuna.logging.set_verbosity(optuna.logging.WARNING)
  study = optuna.create_study(study_name="search", direction="maximize",
                              storage=f"sqlite:///{os.path.abspath(study_dir)}/study.db",
                              sampler=optuna.samplers.TPESampler(seed=_SEED.value),
                              load_if_exists=True)
  setup = search_flags.read(_SEARCH, switches=False)
  settings = pinned_settings(setup)
  saved = study.user_attrs.get("settings")
  if saved is None:
    study.set_user_attr("settings", settings)
    study.enqueue_trial({k: v for k, v in PAPER.items() if k in _TUNE.value})
  elif saved != settings:
    diff = {k: (saved.get(k), settings.get(k)) for k in settings if saved.get(k) != settings[k]}
    raise app.UsageError(f"{study_dir} holds a study with other settings (saved, requested): "
                         f"{diff}; use another --study_dir")
  base = setup.config
  episodes = tuning.tuning_episodes(_EPISODE_SEED.value, _EPISODES.value)

  def objective(trial):
    config = suggest(trial, _TUNE.value, base, _MODEL.value)
    result = tuning.score(_MODEL.value, config, _EXPANSIONS.value, episodes, _SEED.value,
                          _BATCH.value)
    trial.set_user_attr("se", result["se"])
    return result["mean"]

  study.optimize(objective, n_trials=_TRIALS.value, show_progress_bar=_TRIALS.value > 0)
  if not [t for t in study.trials if t.value is not None]:
    print(f"{study_dir}: no finished trial yet")
    return
  best = write_reports(study, study_dir)
  with open(os.path.join(study_dir, "trials.md")) as f:
    print(f.read())
  preset = search_flags.presets.get_config(setup.preset)
  overrides = {k: _SEARCH.value[k] for k in search_flags.presets.SEARCH_FIELDS
               if _SEARCH.value[k] != preset[k] and k not in best["params"]}
  flags_ = " ".join(f"--search.{k}={v}" for k, v in {**overrides, **best["params"]}.items())
  print(f"best: trial {best['trial']}, {best['mean']:.1f} ± {best['se']:.1f} on the tuning "
        f"episodes. On the evaluation set:\n  python experiments/evaluate_planner.py "
        f"--{_MODEL.value}_planner --expansions={_EXPANSIONS.value} --first=100 "
        f"--search=configs/search.py:{setup.preset} {flags_} "
        f"--output_dir=results/tuned_{_MODEL.value}")


if __name__ == "__main__":
  cli.run(main)
