"""The `--search` flag of every binary that searches: a named preset of `configs/search.py`
(`--search=configs/search.py:best_bayes`) whose fields `--search.<field>=<value>` override.

    import search_flags
    _SEARCH = search_flags.define()            # default: the project's `default` preset
    ...
    setup = search_flags.read(_SEARCH)         # .config (SearchConfig), .distinct_actions, ...
"""

from __future__ import annotations

import os
import sys
from typing import NamedTuple

from absl import app
from ml_collections import config_flags

import cli  # one-line errors for bad input (experiments/cli.py)

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # `configs` is a package at the repository root.
  sys.path.insert(0, _ROOT)

from configs import search as presets  # noqa: E402  pylint: disable=wrong-import-position

PRESET_FILE = os.path.join(_ROOT, "configs", "search.py")


class Search(NamedTuple):
  """What `--search` selects: the search's static config, the planner switches, the preset's
  name and a label of the settings (name + the fields that differ from `default`)."""
  config: object
  distinct_actions: bool
  reuse_subtree: bool
  preset: str
  label: str
  belief_particles: int = 0


def define(default: str = "default", name: str = "search"):
  """Defines `--<name>` (a config file flag) with preset `default`; returns its holder."""
  return cli.config_flag(
      config_flags.DEFINE_config_file, name, f"{PRESET_FILE}:{default}",
      f"Search settings: a preset of configs/search.py ({', '.join(presets.PRESETS)}), e.g. "
      f"--{name}=configs/search.py:best_bayes; override a field with --{name}.<field>=<value>.",
      lock_config=True)


def read(holder, switches: bool = True, belief_particles: bool | None = None,
         flag: str = "search") -> Search:
  """The selection of `--search`; with `switches=False` the binary's planners have no
  distinct-actions or subtree-reuse switch, and a preset that changes them is refused; the
  belief-particle switch follows `switches` unless `belief_particles` says otherwise. `flag`
  names the flag in the messages."""
  c = holder.value
  particles_ok = switches if belief_particles is None else belief_particles
  # (field, the value a binary without that switch needs, whether this binary has the switch)
  fixed = [("distinct_actions", True, switches), ("reuse_subtree", False, switches),
           ("belief_particles", 0, particles_ok)]
  wanted = [f"--{flag}.{name}={value}" for name, value, has_switch in fixed
            if not has_switch and c[name] != value]
  if wanted:
    missing = [name for name, _, has_switch in fixed if not has_switch]
    raise app.UsageError(f"the planners of {os.path.basename(sys.argv[0])} have no "
                         f"{', '.join(missing)} switch: {' '.join(wanted)}")
  if c.belief_particles < 0 or c.belief_particles % 32:
    raise app.UsageError(f"--{flag}.belief_particles={c.belief_particles}: expected 0 or a "
                         "positive multiple of 32")
  return Search(config=presets.search_config(c), distinct_actions=bool(c.distinct_actions),
                reuse_subtree=bool(c.reuse_subtree), preset=str(c.get("preset", "custom")),
                label=presets.describe(c), belief_particles=int(c.belief_particles))
