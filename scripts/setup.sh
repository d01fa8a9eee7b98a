#!/usr/bin/env bash
# Creates .venv with the pinned dependencies (CPU JAX) and installs uasc_jax in editable mode: run once after
# cloning (scripts/test.sh calls it; for a GPU machine see docs/gpu.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[dev]"
