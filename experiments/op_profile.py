"""Where a compiled program spends its time, op by op: a profiler trace read back as a table.

`jax.profiler.trace(..., create_perfetto_trace=True)` records one event per executed XLA op
(on CPU, one per thunk: a fusion, a dot, a loop) with its start and duration, nested inside the
loops that run it. `self_times` subtracts each event's children from it (the time the op itself
took), `op_names` maps the compiled HLO's instruction names (`ynn_fusion.4`) to the JAX source
operation they came from (`.../WorldModel.sample/obs_head.sample/.../dot_general`), and
`top_ops_table` prints the ops that cost most as a Markdown table.

    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
      jax.block_until_ready(compiled(*args))
    print(top_ops_table(self_times(read_events(trace_dir)), op_names(compiled.as_text())))

The profiler keeps at most about a million events, so a long run is covered in part (the
table says how many ops it counted); its own cost inflates the short ops, so read the shares,
not the absolute times, and compare two programs traced the same way.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re

# Events that wrap a whole program or the tracer itself, not one op.
_WRAPPERS = ("ThunkExecutor", "$", "PjitFunction", "PjRt", "XlaModule")
_HLO_LINE = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]*)\"")


def read_events(trace_dir: str) -> list[dict]:
  """The complete ('X') events of the newest perfetto trace under `trace_dir`."""
  paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"),
                           recursive=True), key=os.path.getmtime)
  if not paths:
    raise FileNotFoundError(f"read_events: no perfetto_trace.json.gz under {trace_dir}; trace "
                            "with jax.profiler.trace(dir, create_perfetto_trace=True).")
  with gzip.open(paths[-1]) as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  return [e for e in events if e.get("ph") == "X" and "dur" in e]


def self_times(events: list[dict]) -> dict[str, tuple[float, int]]:
  """{op name: (self time in microseconds, calls)}, children subtracted, per thread.

  An event's children are the later events of its thread that start before it ends; wrapper
  events (the executor, API calls) are dropped from the result but still lose their children.
  """
  total = collections.Counter()
  calls = collections.Counter()
  by_thread = collections.defaultdict(list)
  for e in events:
    by_thread[(e.get("pid"), e.get("tid"))].append(e)
  for thread in by_thread.values():
    thread.sort(key=lambda e: (e["ts"], -e["dur"]))
    stack: list[dict] = []
    for e in thread:
      while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
        stack.pop()
      if stack:
        total[stack[-1]["name"]] -= e["dur"]
      total[e["name"]] += e["dur"]
      calls[e["name"]] += 1
      stack.append(e)
  return {name: (float(t), calls[name]) for name, t in total.items()
          if not name.startswith(_WRAPPERS)}


def op_names(hlo_text: str) -> dict[str, str]:
  """{HLO instruction name: its JAX op_name metadata} from `compiled.as_text()`."""
  names = {}
  for line in hlo_text.splitlines():
    match = _HLO_LINE.match(line)
    if match:
      names.setdefault(match.group(1), match.group(2))
  return names


def _short(op_name: str, width: int = 90) -> str:
  """The op_name without the jit / vmap / loop-body scaffolding, its tail kept."""
  parts = [p for p in op_name.split("/")
           if not (p.startswith(("jit(", "vmap(", "closed_call", "while", "body", "cond"))
                   and "." not in p)]
  text = "/".join(parts)
  return text if len(text) <= width else "…" + text[-width + 1:]


def top_ops_table(stats: dict[str, tuple[float, int]], names: dict[str, str] | None = None,
                  top: int = 25) -> str:
  """Markdown: the `top` ops by self time (ms, share of all ops, calls, µs a call, source)."""
  if top < 1:
    raise ValueError(f"top_ops_table: top={top}; expected >= 1.")
  names = names or {}
  total = sum(t for t, _ in stats.values()) or 1.0
  rows = sorted(stats.items(), key=lambda kv: -kv[1][0])[:top]
  lines = [f"ops counted: {sum(c for _, c in stats.values()):,}, {total / 1e3:.1f} ms of self time",
           "", "| op | self ms | share | calls | µs a call | JAX source |",
           "|---|---:|---:|---:|---:|---|"]
  for name, (t, c) in rows:
    lines.append(f"| `{name}` | {t / 1e3:.1f} | {t / total:.1%} | {c:,} | {t / c:.1f} | "
                 f"{_short(names.get(name, ''))} |")
  return "\n".join(lines)
