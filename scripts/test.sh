#!/usr/bin/env bash
# The whole test suite: lint (ruff), types (mypy), then pytest. Sets up .venv first.
# Extra arguments go to pytest (e.g. scripts/test.sh tests/core -k replay).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=setup.sh
source "$here/scripts/setup.sh"
cd "$here"
echo "== ruff"; ruff check . && ruff format --check .
echo "== mypy"; mypy
# Each test has its own 120 s limit (pyproject.toml); this caps the whole run, so a hang
# outside any test (say, at interpreter exit) fails instead of stalling CI.
echo "== pytest"; timeout --kill-after=30 2400 pytest "$@"
