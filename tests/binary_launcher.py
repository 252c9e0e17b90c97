"""Run experiment binaries as fresh processes without paying Python's and JAX's import each time.

A test that checks what a binary prints and which status it exits with (bad input: one line,
status 2) needs a new process per run, but most of such a run is importing JAX, Flax and the
package (~2.5 s), not the binary's own work. `Launcher` starts one server process that imports
them once, without starting a JAX backend, then forks a child per request: the child runs the
binary as `__main__` (`runpy`, `sys.argv` and `sys.path[0]` as `python <binary> ...` sets them)
with its stdout and stderr in files, and exits with the binary's status. Each child is a
separate process with a fresh flag registry and no backend, as under `python <binary>`.

Used as a context manager:

  with Launcher() as launch:
    proc = launch(["experiments/eval_world_model.py", "--episodes=abc"])
    proc.returncode, proc.stderr
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import types

_PRELOAD = ("numpy", "jax", "jax.numpy", "flax.linen", "optax", "ml_collections", "absl.app",
            "absl.flags", "absl.logging", "mbalchemy", "mbalchemy.train", "mbalchemy.agents")


def _exit_status(exc: SystemExit) -> int:
  """The status `python` exits with for `sys.exit(code)`."""
  if exc.code is None:
    return 0
  if isinstance(exc.code, int):
    return exc.code
  print(exc.code, file=sys.stderr)
  return 1


def _child(argv: list[str], cwd: str, env: dict | None, out: str, err: str) -> None:
  """In the forked child: run `argv[0]` (a script, or `-c CODE`) as `__main__` under `env`
  and exit with its status (never returns)."""
  import runpy  # pylint: disable=import-outside-toplevel
  import traceback  # pylint: disable=import-outside-toplevel
  status = 1
  try:
    for fd, path in ((1, out), (2, err)):
      os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__  # the server swapped them
    os.chdir(cwd)
    if env is not None:
      # XLA reads its flags when the backend starts (in this child); JAX reads the platform
      # list when it is imported (in the server), so that one is set again.
      platforms = env.get("JAX_PLATFORMS")
      if platforms != os.environ.get("JAX_PLATFORMS"):
        import jax  # pylint: disable=import-outside-toplevel
        jax.config.update("jax_platforms", platforms)
      os.environ.clear()
      os.environ.update(env)
    try:
      if argv[0] == "-c":
        sys.argv, sys.path[0] = ["-c", *argv[2:]], ""
        exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__"})  # pylint: disable=exec-used
      else:
        script = os.path.abspath(argv[0])
        sys.argv, sys.path[0] = [script, *argv[1:]], os.path.dirname(script)
        runpy.run_path(script, run_name="__main__")
      status = 0
    except SystemExit as e:
      status = _exit_status(e)
    except BaseException:  # pylint: disable=broad-except
      traceback.print_exc()
      status = 1
  finally:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)  # pylint: disable=protected-access


def serve() -> None:
  """The server: one JSON request per stdin line, one JSON reply per stdout line."""
  import importlib  # pylint: disable=import-outside-toplevel
  for name in _PRELOAD:
    importlib.import_module(name)
  replies = sys.stdout
  sys.stdout = sys.stderr  # nothing but replies on the protocol's stream
  replies.write("ready\n")
  replies.flush()
  for line in sys.stdin:
    request = json.loads(line)
    with tempfile.TemporaryDirectory() as tmp:
      out, err = os.path.join(tmp, "out"), os.path.join(tmp, "err")
      pid = os.fork()
      if pid == 0:
        _child(request["argv"], request["cwd"], request["env"], out, err)
      _, status = os.waitpid(pid, 0)
      code = os.waitstatus_to_exitcode(status)
      texts = []
      for path in (out, err):
        with open(path, errors="replace") if os.path.exists(path) else open(os.devnull) as f:
          texts.append(f.read())
    replies.write(json.dumps({"returncode": code, "stdout": texts[0], "stderr": texts[1]}) + "\n")
    replies.flush()


class Launcher:
  """A client of one server process (see the module's docstring)."""

  def __init__(self, cwd: str | None = None, env: dict | None = None):
    self._cwd = cwd or os.getcwd()
    self._proc = subprocess.Popen([sys.executable, os.path.abspath(__file__)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                  env=env, cwd=self._cwd)
    ready = self._proc.stdout.readline()
    if ready != "ready\n":
      raise RuntimeError(f"binary launcher did not start (said {ready!r})")

  def __call__(self, argv: list[str], cwd: str | None = None,
               env: dict | None = None) -> types.SimpleNamespace:
    """Runs `python argv...` (a script and its arguments, or `-c CODE`) in a fresh child, in
    `cwd` and under `env` (the server's own by default); its returncode, stdout and stderr."""
    request = {"argv": list(argv), "cwd": cwd or self._cwd,
               "env": None if env is None else dict(env)}
    self._proc.stdin.write(json.dumps(request) + "\n")
    self._proc.stdin.flush()
    reply = self._proc.stdout.readline()
    if not reply:
      raise RuntimeError("binary launcher exited")
    return types.SimpleNamespace(**json.loads(reply))

  def close(self) -> None:
    if self._proc.poll() is None:
      self._proc.stdin.close()
      self._proc.wait(timeout=60)
    self._proc.stdout.close()

  def __enter__(self) -> "Launcher":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


if __name__ == "__main__":
  serve()
