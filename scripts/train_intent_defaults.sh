#!/usr/bin/env bash
# Regenerates the shipped intent defaults (uasc_jax/models/defaults/) from the current code: run when
# tests/test_intent.py::test_shipped_models_are_not_stale fails (docs/human_and_world.md). Two stages:
#   1. walker data (pool operators 0-9, OOD operators 10-19; the robot follows the handle force) and
#      a full model A trained on it;
#   2. closed-loop data with the robot driven by the shared controller (Ours) under model A, appended
#      to the walker data; the three Table III variants trained on the union and exported; the
#      held-out episodes of both; closed_loop.json: A's and the new model's metrics on the
#      closed-loop held-out episodes (before / after).
#   bash scripts/train_intent_defaults.sh [OUT]      (OUT defaults to out/intent_defaults)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/intent_defaults}
py=${PYTHON:-.venv/bin/python}
t0=$(date +%s)
"$py" -m train.train_intent --out "$out/walker"
"$py" -m train.closed_loop_data --model "$out/walker/model" --data "$out/walker/data.npz" --out "$out/merged.npz"
"$py" -m train.train_intent --data "$out/merged.npz" --out "$out/full" --export uasc_jax/models/defaults/full
"$py" -m train.train_intent --modalities force_motion --data "$out/merged.npz" --out "$out/force_motion" \
  --export uasc_jax/models/defaults/force_motion
"$py" -m train.train_intent --modalities force_only --data "$out/merged.npz" --out "$out/force_only" \
  --export uasc_jax/models/defaults/force_only
"$py" -c "from uasc_jax.intent_data import IntentData; IntentData.load('$out/merged.npz').heldout().save('uasc_jax/models/defaults/heldout.npz')"
"$py" -m train.closed_loop_data --after uasc_jax/models/defaults/full --out "$out/merged.npz"
cp "$out/closed_loop.json" uasc_jax/models/defaults/closed_loop.json
echo "intent defaults regenerated in $(( $(date +%s) - t0 )) s"
