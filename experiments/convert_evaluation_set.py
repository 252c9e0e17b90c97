"""Converts DeepMind's evaluation set (fixture JSON) into mbalchemy/env/data/evaluation_set.npz."""

from absl import app, flags

import cli  # one-line errors for bad input (experiments/cli.py)

from mbalchemy.env import evaluation_set

_JSON = flags.DEFINE_string("json", "../shared/fixtures/evaluation_set.json", "Fixture JSON path.")
_OUT = flags.DEFINE_string("output", evaluation_set.DATA_FILE, "Output .npz path.")


def main(argv):
  del argv
  es = evaluation_set.convert_json(_JSON.value, _OUT.value)
  print(f"wrote {es.size} episodes to {_OUT.value}")


if __name__ == "__main__":
  cli.run(main)
