#!/usr/bin/env bash
# Sets up (if needed) and runs the test suite: before every commit; the CI entry point (.ci/run calls it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two workers (CI and this machine have 2 cores; an MJX compile uses about one): tests that share a
# compiled fixture run on one worker (tests/conftest.py groups them). PYTEST_WORKERS=0 runs in-process.
exec .venv/bin/python -m pytest tests -n "${PYTEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder "$@"
