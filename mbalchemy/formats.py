"""Format versions of the files a run or a sweep saves (config.json, settings.json).

A file carries `FORMAT_KEY`; one without it is version 1. Each kind of file has its current
version and one upgrade step per older version, so a file saved by any version reads as the
current one.
"""

from __future__ import annotations

from typing import Callable

FORMAT_KEY = "format_version"


def upgrade(saved: dict, current: int, steps: dict[int, Callable[[dict], dict]],
            what: str) -> dict:
  """`saved` (a copy, without its version field) brought to version `current`.

  Args:
    saved: the file's contents; nested dicts are copied before the steps change them.
    current: the version this code writes; steps[v] makes version v into v + 1.
    what: the file, for the error message.

  Raises:
    ValueError: the version is not an int in 1..current (a newer version of the code wrote it).
  """
  saved = {k: dict(v) if isinstance(v, dict) else v for k, v in saved.items()}
  version = saved.pop(FORMAT_KEY, 1)
  if not isinstance(version, int) or not 1 <= version <= current:
    raise ValueError(f"{what} has {FORMAT_KEY}={version!r}; this code reads versions 1 to "
                     f"{current} (a newer version of mbalchemy wrote it?)")
  for v in range(version, current):
    saved = steps[v](saved)
  return saved
