"""A sweep's result chunks on disk, and the claims that hand them out as a work queue.

Each finished chunk is one JSON file, `<output_dir>/chunks/<row>/<start>.json`, written
atomically (a temporary file, then `os.replace`), so a killed process leaves either the whole
chunk or nothing.

A work queue (`run_rows(queue=True)`): any number of processes or job-array tasks share one
sweep directory and each takes the next missing chunk that nobody holds, by creating
`<chunk>.json.claim` with `O_CREAT | O_EXCL` (atomic on local and NFSv3+ file systems). The
claim names its holder (host, pid, the process's start time, time) and is removed once the
chunk is written, or when the holder stops with an exception. A claim left by a killed process
of this host (its pid is gone, or now names a process that started later) is stale and taken
over; a claim of another host is kept, since its liveness cannot be
checked from here, unless it is older than `stale_after_s`. Taking over a stale claim is not
exclusive: two processes that find it at once may both compute that chunk, which costs time but
not correctness, since a chunk's key depends on the chunk alone and the second write replaces
the first with the same returns.
"""

from __future__ import annotations

import json
import os
import socket
import time

from mbalchemy.agents.sweep_settings import read_json, write_json

CLAIM_SUFFIX = ".claim"
_CUT_SHORT_S = 60.0


def chunk_path(output_dir: str, row_name: str, start: int) -> str:
  """Where a row's chunk of episodes [start, start + batch) is saved."""
  return os.path.join(output_dir, "chunks", row_name, f"{start:06d}.json")


def read_chunk(path: str) -> dict:
  """A saved chunk; a truncated one raises ValueError naming it (delete it to recompute)."""
  return read_json(path, "a result chunk")


def write_chunk(path: str, chunk: dict) -> None:
  """Saves a chunk atomically (readers see all of it or none)."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  write_json(path, chunk)


def _start_ticks(pid: int) -> int | None:
  """A process's start time in clock ticks since boot (Linux's /proc/<pid>/stat, field 22), which
  tells a reused pid from the claim's holder; None where /proc does not say."""
  try:
    with open(f"/proc/{pid}/stat") as f:
      return int(f.read().rsplit(")", 1)[1].split()[19])
  except (OSError, IndexError, ValueError):
    return None


def _holder() -> dict:
  return {"host": socket.gethostname(), "pid": os.getpid(), "start": _start_ticks(os.getpid()),
          "time": time.time()}


def _pid_alive(pid: int, start: int | None) -> bool:
  """Whether `pid` runs and is the process that started at `start` (when both are known)."""
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    pass  # Someone else's live process.
  now = _start_ticks(pid)
  return start is None or now is None or now == start


def read_claim(path: str) -> dict | None:
  """The holder of a chunk's claim ({host, pid, time}), or None if it is unclaimed. A claim
  file cut short (its holder killed while writing it) reads as a holder of unknown pid."""
  try:
    with open(path + CLAIM_SUFFIX) as f:
      text = f.read()
  except FileNotFoundError:
    return None
  try:
    holder = json.loads(text)
    if isinstance(holder, dict):
      return holder
  except json.JSONDecodeError:
    pass
  return {"host": None, "pid": None, "time": os.path.getmtime(path + CLAIM_SUFFIX)}


def is_stale(holder: dict, *, stale_after_s: float | None = None, now: float | None = None) -> bool:
  """Whether a claim's holder is known to be gone: a process of this host whose pid no longer
  runs (or runs another process), a claim cut short over a minute ago, or any claim older than `stale_after_s`."""
  now = time.time() if now is None else now
  if stale_after_s is not None and now - float(holder.get("time") or 0.0) > stale_after_s:
    return True
  if holder.get("host") is None:  # Cut short: stale once its writer has had ample time.
    return now - float(holder.get("time") or 0.0) > _CUT_SHORT_S
  if holder.get("host") != socket.gethostname():
    return False
  pid = holder.get("pid")
  return not (isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid, holder.get("start")))


def try_claim(path: str, *, stale_after_s: float | None = None) -> bool:
  """Takes the chunk at `path` for this process: True if it now holds its claim, False if a
  live holder has it (or it was finished meanwhile)."""
  claim = path + CLAIM_SUFFIX
  os.makedirs(os.path.dirname(path), exist_ok=True)
  try:
    fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
  except FileExistsError:
    holder = read_claim(path)
    if holder is not None and not is_stale(holder, stale_after_s=stale_after_s):
      return False
    write_json(claim, _holder())  # Taking over a stale claim: replace it with ours.
  else:
    with os.fdopen(fd, "w") as f:
      json.dump(_holder(), f)
  if os.path.exists(path):  # Finished by its holder between our look and our claim.
    release(path)
    return False
  return True


def release(path: str) -> None:
  """Drops this process's claim on a chunk (a no-op if there is none, or if it is another's)."""
  holder = read_claim(path)
  if holder is not None and holder.get("pid") == os.getpid() and (
      holder.get("host") == socket.gethostname()):
    try:
      os.remove(path + CLAIM_SUFFIX)
    except FileNotFoundError:
      pass
