#!/usr/bin/env bash
# The main job on CPU with its embedded defaults: bootstraps .venv, then runs the pipeline.
source "$(dirname "$0")/_venv.sh"
exec python experiments/run_pipeline.py "$@"
