"""Where a command's time goes in JAX: tracing, lowering and XLA compiles, per test and per program.

  python experiments/profile_compiles.py -- python -m pytest -n 1 tests --durations=0
  python experiments/profile_compiles.py --top=10 -- python -m pytest -p no:xdist tests/test_train.py
  python experiments/profile_compiles.py -- python experiments/run_pipeline.py --workdir=/tmp/p

Runs the command with a `sitecustomize` on `PYTHONPATH` that registers a `jax.monitoring`
duration listener in every Python process it starts (pytest's workers, the binaries the tests
start and the processes forked from them), which appends one JSON line per event (tracing a
jaxpr, lowering it to MLIR, the backend compile, a persistent-cache hit) to a file per process.
Then prints three Markdown tables: the totals per event, the tests (pytest's
`PYTEST_CURRENT_TEST`, inherited by the processes a test starts) and the programs (the jitted
function's name) with the most backend-compile time.

The listener imports JAX when a process starts, before the suite's `tests/conftest.py` can set
the one setting JAX reads at import that the suite uses, its per-run persistent compilation
cache; so this sets a fresh one first (unless one is set or `MBALCHEMY_TEST_JAX_CACHE=0`). XLA's
flags are read later, when a backend starts, so `conftest.py` still sets the test processes'. Figures are CPU seconds of the processes, so run it alone or on a pinned core
(`taskset -c 0`) and compare runs made under the same load.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import subprocess
import sys
import tempfile

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

_TOP = flags.DEFINE_integer("top", 25, "rows of the per-test and per-program tables")
_EVENTS = flags.DEFINE_string("events", "", "folder for the event files (default: a fresh "
                              "temporary folder, kept and named at the end)")

_SITECUSTOMIZE = '''
import json, os
_OUT = os.environ.get("MBALCHEMY_PROFILE_EVENTS")
if _OUT:
  from jax import monitoring

  def _record(event, duration, **kwargs):
    if event.startswith(("/jax/core/compile", "/jax/compilation_cache")):
      with open(os.path.join(_OUT, f"{os.getpid()}.jsonl"), "a") as f:
        f.write(json.dumps({"event": event.rsplit("/", 1)[-1], "fun": kwargs.get("fun_name", ""),
                            "s": duration,
                            "test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" (")[0]}) + "\\n")

  monitoring.register_event_duration_secs_listener(_record)
'''

_EVENT_NAMES = {"jaxpr_trace_duration": "tracing", "jaxpr_to_mlir_module_duration": "lowering",
                "backend_compile_duration": "backend compile",
                "cache_retrieval_time_sec": "cache reads"}


def environment(events: str, site: str) -> dict:
  env = dict(os.environ, MBALCHEMY_PROFILE_EVENTS=events)
  env["PYTHONPATH"] = os.pathsep.join(p for p in (site, env.get("PYTHONPATH", "")) if p)
  if env.get("MBALCHEMY_TEST_JAX_CACHE", "1") == "1" and "JAX_COMPILATION_CACHE_DIR" not in env:
    env["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mbalchemy-profile-jax-cache-")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  return env


def read_events(events: str) -> list[dict]:
  records = []
  for path in sorted(glob.glob(os.path.join(events, "*.jsonl"))):
    with open(path) as f:
      records += [json.loads(line) for line in f if line.strip().endswith("}")]
  return records


def tables(records: list[dict], top: int) -> str:
  """The three Markdown tables of the module docstring."""
  totals = collections.defaultdict(lambda: [0, 0.0])
  per_test = collections.defaultdict(lambda: collections.defaultdict(float))
  per_fun = collections.defaultdict(lambda: [0, 0.0, set()])
  for r in records:
    totals[r["event"]][0] += 1
    totals[r["event"]][1] += r["s"]
    per_test[r["test"] or "(outside a test)"][r["event"]] += r["s"]
    if r["event"] == "backend_compile_duration":
      entry = per_fun[r["fun"]]
      entry[0] += 1
      entry[1] += r["s"]
      entry[2].add(r["test"])
  out = ["| event | count | seconds |", "|---|---:|---:|"]
  out += [f"| {_EVENT_NAMES[e]} | {totals[e][0]} | {totals[e][1]:.1f} |"
          for e in _EVENT_NAMES if e in totals]
  out += ["", "| test | tracing | lowering | backend compile |", "|---|---:|---:|---:|"]
  compile_time = lambda d: sum(d[e] for e in list(_EVENT_NAMES)[:3])
  for test, d in sorted(per_test.items(), key=lambda kv: -compile_time(kv[1]))[:top]:
    out.append(f"| `{test}` | {d['jaxpr_trace_duration']:.1f} | "
               f"{d['jaxpr_to_mlir_module_duration']:.1f} | {d['backend_compile_duration']:.1f} |")
  out += ["", "| program | compiles | backend compile (s) | tests |", "|---|---:|---:|---:|"]
  for fun, (n, s, tests) in sorted(per_fun.items(), key=lambda kv: -kv[1][1])[:top]:
    out.append(f"| `{fun}` | {n} | {s:.1f} | {len(tests)} |")
  return "\n".join(out)


def main(argv):
  command = argv[1:]
  if command[:1] == ["--"]:
    command = command[1:]
  if not command:
    raise app.UsageError("profile_compiles: no command given; expected e.g. "
                         "`profile_compiles.py -- python -m pytest -n 1 tests`.")
  if _TOP.value < 1:
    raise app.UsageError(f"--top={_TOP.value}; expected an int >= 1.")
  events = _EVENTS.value or tempfile.mkdtemp(prefix="mbalchemy-profile-events-")
  if os.path.isdir(events) and glob.glob(os.path.join(events, "*.jsonl")):
    raise app.UsageError(f"--events={events} already holds event files; expected an empty or "
                         "new folder (nothing is overwritten).")
  os.makedirs(events, exist_ok=True)
  site = tempfile.mkdtemp(prefix="mbalchemy-profile-site-")
  with open(os.path.join(site, "sitecustomize.py"), "w") as f:
    f.write(_SITECUSTOMIZE)
  status = subprocess.call(command, env=environment(events, site))
  print(tables(read_events(events), _TOP.value))
  print(f"\nevents: {events}; the command exited with status {status}")
  sys.exit(status)


if __name__ == "__main__":
  cli.run(main)
