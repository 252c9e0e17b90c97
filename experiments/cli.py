"""How the experiment binaries start: bad input is one line on stderr and exit status 2.

    import cli
    ...
    if __name__ == "__main__":
      cli.run(main)

instead of `absl.app.run(main)`. A flag that does not parse (absl's flags.Error, which also
carries a config file's error, e.g. an unknown preset), an `app.UsageError` and a ValueError /
FileNotFoundError / NotADirectoryError that escapes `main` (the library names the offending
value and what it expected in those: a missing checkpoint directory, an invalid config value)
are printed as `<binary>: error: <message>`, with `--helpshort` for the flags, and the process
exits with status 2. Other exceptions (bugs) keep their traceback; so do these with
MBALCHEMY_TRACEBACK=1.
"""

from __future__ import annotations

import os
import re
import sys

from absl import app
from absl import flags

USER_ERRORS = (app.UsageError, ValueError, FileNotFoundError, NotADirectoryError)
EXIT_USAGE = 2


def _fail(message: str) -> None:
  name = os.path.basename(sys.argv[0]) if sys.argv else "binary"
  print(f"{name}: error: {message} (--helpshort lists the flags)", file=sys.stderr, flush=True)
  sys.exit(EXIT_USAGE)


def _one_line(error: BaseException) -> str:
  """The message of an error, without the traceback text that config_flags embeds."""
  text = str(error).strip()
  # config_flags wraps a config file's exception with its traceback: keep the last
  # "SomeError: message" line.
  raised = re.findall(r"^\s*\w*(?:Error|Exception): (.+)$", text, flags=re.M)
  if raised and "Traceback" in text:
    text = raised[-1]
  return " ".join(text.split())


def _parse_flags(argv):
  try:
    return flags.FLAGS(argv)
  except flags.Error as error:
    if os.environ.get("MBALCHEMY_TRACEBACK"):
      raise
    _fail(_one_line(error))


def config_flag(define, name: str, *args, **kwargs):
  """`define(name, ...)` (a `config_flags.DEFINE_config_*`) with a bad override on the command
  line (`--<name>.nosuch=1`, which config_flags looks up while defining the flag) reported as
  one line and exit status 2, as any other bad flag."""
  try:
    return define(name, *args, **kwargs)
  except (AttributeError, KeyError) as error:
    if os.environ.get("MBALCHEMY_TRACEBACK"):
      raise
    wanted = [a.split("=")[0] for a in sys.argv[1:] if a.startswith(f"--{name}.")]
    _fail(f"{', '.join(wanted) or '--' + name}: no such field in the config "
          f"({_one_line(error)}); --helpfull lists the fields")


def run(main) -> None:
  """`absl.app.run(main)` with bad input reported as one line and exit status 2."""

  def checked(argv):
    try:
      return main(argv)
    except USER_ERRORS as error:
      if os.environ.get("MBALCHEMY_TRACEBACK"):
        raise
      _fail(_one_line(error))

  app.run(checked, flags_parser=_parse_flags)
