#!/usr/bin/env bash
# Regenerates the shipped intent defaults from today's code: closed-loop data (pool operators 0-9,
# OOD operators 10-19), the three Table III variants, the held-out episodes. Prints the wall time.
#   bash scripts/train_intent_defaults.sh [OUT]      (OUT defaults to out/intent_defaults)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/intent_defaults}
py=${PYTHON:-.venv/bin/python}
t0=$(date +%s)
"$py" -m train.train_intent --out "$out/full" --export uasc_jax/models/defaults/full
"$py" -m train.train_intent --modalities force_motion --data "$out/full/data.npz" --out "$out/force_motion" \
  --export uasc_jax/models/defaults/force_motion
"$py" -m train.train_intent --modalities force_only --data "$out/full/data.npz" --out "$out/force_only" \
  --export uasc_jax/models/defaults/force_only
cp "$out/full/heldout.npz" uasc_jax/models/defaults/heldout.npz
echo "intent defaults regenerated in $(( $(date +%s) - t0 )) s"
