"""Keeps orbax's INFO chatter out of the binaries' terminal output.

Orbax logs ~25 INFO lines per checkpoint save or restore through absl logging,
which buries the progress bars and tables. `quiet_checkpoint_logs()` (called by
the experiment binaries' `main`) drops orbax's records below WARNING; its
warnings and errors, and every other module's INFO, still show. `--verbosity=1`
or higher keeps everything.
"""

from __future__ import annotations

import logging
import os

from absl import logging as absl_logging

_ORBAX_PATH = os.sep + "orbax" + os.sep


class _DropOrbaxInfo(logging.Filter):

  def filter(self, record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or _ORBAX_PATH not in record.pathname


def quiet_checkpoint_logs() -> None:
  """Installs the filter on absl's handler (idempotent); no-op at --verbosity >= 1."""
  if absl_logging.get_verbosity() >= 1:
    return
  handler = absl_logging.get_absl_handler()
  if not any(isinstance(f, _DropOrbaxInfo) for f in handler.filters):
    handler.addFilter(_DropOrbaxInfo())
