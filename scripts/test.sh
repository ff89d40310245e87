#!/usr/bin/env bash
# The whole test suite, from a fresh clone: bootstrap .venv, then pytest on two workers (pytest-xdist; one
# thread each, tests/conftest.py), which overlap one test's waits for ROS messages with another's arithmetic.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
exec .venv/bin/python -m pytest -n 2 "$@"
