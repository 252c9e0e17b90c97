"""The search core is generic: no module of it imports a world model or the environment."""

import ast
import pathlib

from mbalchemy import search as S
from mbalchemy.env import constants as C
from mbalchemy.search import models

CORE = sorted(pathlib.Path(S.__file__).parent.glob("*.py"))
# What the core may not import: the Alchemy world, the world model, and everything built on them.
FORBIDDEN = ("mbalchemy.env", "mbalchemy.model", "mbalchemy.data", "mbalchemy.train",
             "mbalchemy.agents", "mbalchemy.search.models")


def _imports(path):
  """Every module a file imports, at any depth (top level or inside functions)."""
  names = []
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      names += [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module:
      names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
  return names


def test_the_core_imports_no_model_and_no_environment():
  assert {p.stem for p in CORE} >= {"search", "tree", "action_selection", "values", "gumbel",
                                    "reuse", "config", "protocol"}
  offending = {p.name: [n for n in _imports(p) if n.startswith(FORBIDDEN)] for p in CORE}
  assert not {k: v for k, v in offending.items() if v}, offending


def test_the_inspection_sees_an_import_inside_a_function(tmp_path):
  probe = tmp_path / "probe.py"
  probe.write_text("def f():\n  from mbalchemy import env as aenv\n  return aenv\n")
  assert any(n.startswith(FORBIDDEN) for n in _imports(probe))


def test_the_config_defaults_are_the_alchemy_episode():
  config = S.SearchConfig()
  assert (config.episode_length, config.trial_length) == (C.EPISODE_LENGTH, C.STEPS_PER_TRIAL)


def test_the_adapters_and_the_toy_mdp_are_outside_the_core_api():
  for name in ("learned_model", "bayes_model", "true_chemistry_model", "toy_model", "TabularMDP"):
    assert name not in S.__all__ and not hasattr(S, name), name
  assert {"learned_model", "bayes_model", "true_chemistry_model"} <= set(models.__all__)
