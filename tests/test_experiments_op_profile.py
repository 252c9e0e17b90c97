"""The op profile of `bench_search --trace_ops`: self times by nesting, HLO names, a real trace."""

import gzip
import json
import os

import jax
import jax.numpy as jnp
import pytest

from tests.conftest import ROOT


@pytest.fixture(name="op_profile")
def _op_profile(monkeypatch):
  monkeypatch.syspath_prepend(os.path.join(ROOT, "experiments"))
  import op_profile  # pylint: disable=import-outside-toplevel
  return op_profile


def _event(name, ts, dur, tid=1):
  return {"ph": "X", "name": name, "ts": ts, "dur": dur, "pid": 7, "tid": tid}


def test_self_times_subtract_nested_children_per_thread(op_profile):
  # A loop of 100 us holding two ops (30 + 20 us, one of them holding a 5-us op), then an op
  # outside it; a wrapper around everything; the same names on another thread add up.
  events = [_event("ThunkExecutor::Execute", 0, 200), _event("while.1", 10, 100),
            _event("dot.2", 15, 30), _event("fusion.3", 50, 20), _event("copy.4", 55, 5),
            _event("fusion.3", 150, 10), _event("dot.2", 0, 8, tid=2),
            {"ph": "i", "name": "instant", "ts": 3}]
  stats = op_profile.self_times([e for e in events if e["ph"] == "X"])
  assert stats == {"while.1": (50.0, 1), "dot.2": (38.0, 2), "fusion.3": (25.0, 2),
                   "copy.4": (5.0, 1)}


def test_op_names_and_table(op_profile):
  hlo = "\n".join([
      '  %ynn_fusion.4 = f32[20,3,96]{2,1,0} fusion(%a), kind=kCustom, calls=%f.4, '
      'metadata={op_name="jit(sharded_search)/vmap()/while/body/closed_call/WorldModel.sample/'
      'obs_head.sample/while/body/closed_call/dot_general" stack_frame_id=1}',
      '  ROOT %add.7 = f32[3]{0} add(%x, %y), metadata={op_name="jit(f)/add"}',
      '  %copy.1 = f32[3]{0} copy(%x)'])
  names = op_profile.op_names(hlo)
  assert names == {
      "ynn_fusion.4": "jit(sharded_search)/vmap()/while/body/closed_call/WorldModel.sample/"
                      "obs_head.sample/while/body/closed_call/dot_general",
      "add.7": "jit(f)/add"}
  table = op_profile.top_ops_table({"ynn_fusion.4": (3000.0, 30), "add.7": (1000.0, 10)},
                                   names, top=1)
  lines = table.splitlines()
  assert lines[0] == "ops counted: 40, 4.0 ms of self time"
  assert len(lines) == 5  # the count, a blank line, the header, its rule, one row
  assert lines[-1] == ("| `ynn_fusion.4` | 3.0 | 75.0% | 30 | 100.0 | "
                       "WorldModel.sample/obs_head.sample/dot_general |")
  with pytest.raises(ValueError, match="top=0"):
    op_profile.top_ops_table({}, top=0)


def test_read_events_names_a_missing_trace(op_profile, tmp_path):
  with pytest.raises(FileNotFoundError, match="no perfetto_trace.json.gz"):
    op_profile.read_events(str(tmp_path))
  path = tmp_path / "plugins" / "profile" / "run"
  path.mkdir(parents=True)
  with gzip.open(path / "perfetto_trace.json.gz", "wt") as f:
    json.dump({"traceEvents": [_event("dot.1", 0, 4), {"ph": "M", "name": "meta"}]}, f)
  assert op_profile.read_events(str(tmp_path)) == [_event("dot.1", 0, 4)]


def test_a_real_trace_counts_each_loop_iteration_of_a_dot(op_profile, tmp_path):
  steps = 37
  fn = jax.jit(lambda x, w: jax.lax.fori_loop(0, steps, lambda i, s: jnp.tanh(s @ w), x))
  x, w = jnp.ones((64, 64)), jnp.eye(64) * 0.5
  compiled = fn.lower(x, w).compile()
  jax.block_until_ready(compiled(x, w))
  with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
    jax.block_until_ready(compiled(x, w))
  stats = op_profile.self_times(op_profile.read_events(str(tmp_path)))
  names = op_profile.op_names(compiled.as_text())
  dots = [n for n in stats if "dot_general" in names.get(n, "")]
  assert dots, (stats, names)
  assert any(stats[n][1] == steps for n in dots), {n: stats[n] for n in dots}
