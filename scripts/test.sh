#!/usr/bin/env bash
# The test suite: bootstraps .venv (project + test extras), then runs pytest on 2 workers.
source "$(dirname "$0")/_venv.sh"
exec python -m pytest -n "${PYTEST_WORKERS:-2}" tests "$@"
