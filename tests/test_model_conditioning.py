"""The additions that are not in the paper plug into the world model at one place
(`mbalchemy.model.conditioning`): their names stay in their modules, their layers keep their
place in the parameters, and with every switch off the model is the paper's."""

import ast
import io
import pathlib
import tokenize

import jax
import numpy as np
import pytest

import mbalchemy
from mbalchemy import model as wm
from mbalchemy.model import conditioning

SWITCHES = ("action_features", "outcome_memory", "copy_edit_head")
PACKAGE = pathlib.Path(mbalchemy.__file__).parent
# Where a switch may be named: the conditioning module, the config that defines the switches,
# the two modules that compute what they add (the outcome memory's tables, the selected items'
# features), and the upgrade of config files saved before the switches existed.
ALLOWED = {"model/conditioning.py", "model/config.py", "model/memory.py", "model/selection.py",
           "train/run_config.py"}


def _names_in(path: pathlib.Path) -> set[str]:
  """The switches a file names, in code, strings or comments (a word-level token scan)."""
  found = set()
  for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
    if tok.type in (tokenize.NAME, tokenize.STRING, tokenize.COMMENT):
      found |= {s for s in SWITCHES if s in tok.string}
  return found


def test_the_switches_are_named_only_in_their_modules():
  named = {str(p.relative_to(PACKAGE)): _names_in(p) for p in sorted(PACKAGE.rglob("*.py"))}
  offending = {k: v for k, v in named.items() if v and k not in ALLOWED}
  assert not offending, offending
  assert named["model/conditioning.py"] == set(SWITCHES)  # the scan does see them


def test_the_scan_sees_a_switch_in_code_and_in_a_docstring(tmp_path):
  probe = tmp_path / "probe.py"
  probe.write_text('"""Uses `outcome_memory`."""\nx = config.copy_edit_head\n')
  assert _names_in(probe) == {"outcome_memory", "copy_edit_head"}
  ast.parse(probe.read_text())


def _top_level(config: wm.ModelConfig) -> set[str]:
  net = wm.WorldModel(config)
  shapes = jax.eval_shape(lambda: wm.init_params(net, jax.random.key(0)))
  return set(shapes["params"])


@pytest.mark.parametrize("switch,layer", [("action_features", "select_embed"),
                                          ("outcome_memory", "memory_embed"),
                                          ("copy_edit_head", "copy_edit")])
def test_each_switch_adds_its_layer_at_the_top_of_the_parameters(switch, layer):
  """The conditioning shares the world model's scope: its layers sit where the committed
  checkpoints hold them, not under a `conditioning` node."""
  plain = _top_level(wm.ModelConfig())
  assert "conditioning" not in plain and not plain & {"select_embed", "memory_embed", "copy_edit"}
  assert _top_level(wm.ModelConfig(**{switch: True})) - plain == {layer}


def test_the_predicates_follow_the_switches():
  plain = wm.ModelConfig()
  assert not any(f(plain) for f in (conditioning.has_state, conditioning.reads_last_token,
                                    conditioning.head_reads_token,
                                    conditioning.head_reads_indicators))
  memory, copy_edit = wm.ModelConfig(outcome_memory=True), wm.ModelConfig(copy_edit_head=True)
  assert conditioning.has_state(memory) and conditioning.reads_last_token(memory)
  assert not conditioning.head_reads_token(memory)
  assert conditioning.head_reads_token(copy_edit) and not conditioning.has_state(copy_edit)
  both = wm.ModelConfig(outcome_memory=True, copy_edit_head=True)
  assert conditioning.head_reads_indicators(both)
  assert not conditioning.head_reads_indicators(copy_edit)


def test_the_paper_model_has_no_state_and_a_step_of_a_memory_model_asks_for_one():
  """Both are decided when the model is traced, so abstract parameters suffice (nothing is
  compiled: the paper-size model's eager initialisation alone compiles ~400 primitives)."""
  abstract = lambda net: jax.eval_shape(lambda: wm.init_params(net, jax.random.key(0)))
  plain = wm.WorldModel(wm.ModelConfig())
  ids = np.zeros((1, 3, 39), np.int32)
  acts = np.zeros((1, 3), np.int32)
  state = jax.eval_shape(lambda p: plain.apply(p, ids, acts, method=wm.WorldModel.sequence_state),
                         abstract(plain))
  assert state is None
  net = wm.WorldModel(wm.ModelConfig(outcome_memory=True))
  kv_shape = net.config.token_kv_shape
  with pytest.raises(ValueError, match="memory table after the token"):
    jax.eval_shape(lambda p: net.apply(p, ids[0, 0], np.int32(0), np.int32(0),
                                       np.zeros((2,) + kv_shape), np.zeros(2, bool), np.int32(0),
                                       method=wm.WorldModel.step), abstract(net))
