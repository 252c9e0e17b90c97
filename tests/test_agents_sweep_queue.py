"""A sweep as a work queue: chunk claims (who holds what, when a claim is stale) and a queued
sweep that equals one process's."""

import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from mbalchemy import search
from mbalchemy.agents import evaluation, sweep, sweep_chunks


def _dead_pid() -> int:
  proc = subprocess.Popen([sys.executable, "-c", "pass"])
  proc.wait()
  return proc.pid


def _hold(path, **holder):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + sweep_chunks.CLAIM_SUFFIX, "w") as f:
    json.dump({"host": socket.gethostname(), "pid": os.getppid(), "time": time.time(), **holder}, f)


def test_a_claim_is_exclusive_until_its_holder_is_gone(tmp_path):
  path = str(tmp_path / "chunks" / "row" / "000000.json")
  assert sweep_chunks.read_claim(path) is None
  assert sweep_chunks.try_claim(path)
  holder = sweep_chunks.read_claim(path)
  assert (holder["host"], holder["pid"]) == (socket.gethostname(), os.getpid())
  sweep_chunks.release(path)
  assert sweep_chunks.read_claim(path) is None

  # A live process of this host (our parent) holds it: refused, and the claim is untouched.
  _hold(path)
  before = open(path + ".claim").read()
  assert not sweep_chunks.try_claim(path)
  assert open(path + ".claim").read() == before
  sweep_chunks.release(path)  # Not ours: kept.
  assert open(path + ".claim").read() == before

  # A killed process of this host: stale, taken over.
  _hold(path, pid=_dead_pid())
  assert sweep_chunks.try_claim(path) and sweep_chunks.read_claim(path)["pid"] == os.getpid()
  sweep_chunks.release(path)
  # Its pid reused by a later process (our parent, with another start time): stale too; with
  # the parent's own start time, live.
  parent_start = sweep_chunks._start_ticks(os.getppid())
  assert parent_start is not None  # Linux's /proc.
  _hold(path, start=parent_start)
  assert not sweep_chunks.try_claim(path)
  _hold(path, start=parent_start + 1)
  assert sweep_chunks.try_claim(path)
  sweep_chunks.release(path)

  # Another host's claim is kept, unless older than stale_after_s.
  _hold(path, host="elsewhere", pid=1, time=time.time() - 3600)
  assert not sweep_chunks.try_claim(path)
  assert not sweep_chunks.try_claim(path, stale_after_s=7200)
  assert sweep_chunks.try_claim(path, stale_after_s=1800)
  sweep_chunks.release(path)

  # A claim cut short (its writer killed between creating and writing it): kept for a minute.
  open(path + ".claim", "w").close()
  assert sweep_chunks.read_claim(path)["pid"] is None
  assert not sweep_chunks.try_claim(path)
  old = time.time() - 120
  os.utime(path + ".claim", (old, old))
  assert sweep_chunks.try_claim(path)
  sweep_chunks.release(path)

  # A chunk finished meanwhile is not claimed again, and leaves no claim behind.
  sweep_chunks.write_chunk(path, {"start": 0, "trial_returns": [], "wall_s": 0.0})
  assert not sweep_chunks.try_claim(path)
  assert sweep_chunks.read_claim(path) is None
  assert sorted(os.listdir(os.path.dirname(path))) == ["000000.json"]  # No temporary files.


def _settings():
  return evaluation.settings_for(
      evaluation_set=True, first=12, episodes=None,
      level="perceptual_mapping_randomized_with_random_bottleneck", seed=0, batch=4,
      expansions=[], checkpoint=None, checkpoint_step=None, search_config=search.SearchConfig())


@pytest.mark.slow
def test_a_queued_sweep_skips_held_chunks_and_then_equals_one_process(tmp_path, monkeypatch):
  """With chunk 4 held by a live process, a queued run computes chunks 0 and 8 and returns no
  row; once the holder is gone (its claim stale) a second queued run takes chunk 4 over, and
  the returns equal an ordinary run's, with no claim left behind; a chunk held as the run passes
  it and finished by its holder before the run ends is read, and the run returns the row."""
  rows = evaluation.baseline_rows()[:1]  # The random heuristic.
  whole = sweep.run_rows(str(tmp_path / "one"), _settings(), rows, progress=False)
  out = tmp_path / "queue"
  held = sweep_chunks.chunk_path(str(out), rows[0].name, 4)
  _hold(held)
  assert sweep.run_rows(str(out), _settings(), rows, progress=False, queue=True) == {}
  chunks = out / "chunks" / rows[0].name
  assert sorted(os.listdir(chunks)) == ["000000.json", "000004.json.claim", "000008.json"]
  _hold(held, pid=_dead_pid())
  queued = sweep.run_rows(str(out), _settings(), rows, progress=False, queue=True)
  np.testing.assert_array_equal(queued[rows[0].name]["trial_returns"],
                                whole[rows[0].name]["trial_returns"])
  assert sorted(os.listdir(chunks)) == ["000000.json", "000004.json", "000008.json"]
  # A chunk another process finishes while this one works (chunk 4, held, saved when this one
  # saves chunk 8) is read at the end: the last process to finish returns the rows.
  late = tmp_path / "late"
  late_held = sweep_chunks.chunk_path(str(late), rows[0].name, 4)
  _hold(late_held)
  write = sweep_chunks.write_chunk

  def write_and_finish_the_other(path, chunk):
    write(path, chunk)
    if path.endswith("000008.json"):
      write(late_held, {**json.load(open(sweep_chunks.chunk_path(str(out), rows[0].name, 4)))})
      os.remove(late_held + sweep_chunks.CLAIM_SUFFIX)

  monkeypatch.setattr(sweep_chunks, "write_chunk", write_and_finish_the_other)
  done = sweep.run_rows(str(late), _settings(), rows, progress=False, queue=True)
  np.testing.assert_array_equal(done[rows[0].name]["trial_returns"],
                                whole[rows[0].name]["trial_returns"])
  with pytest.raises(ValueError, match="queue=True with num_tasks=2"):
    sweep.run_rows(str(out), _settings(), rows, progress=False, queue=True, task_index=0,
                   num_tasks=2)
