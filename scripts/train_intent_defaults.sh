#!/usr/bin/env bash
# Regenerates the shipped intent defaults (uasc_jax/models/defaults/) from the current code: run when
# tests/test_intent.py::test_shipped_models_are_not_stale fails (docs/human_and_world.md). Two stages:
#   1. walker data (pool operators 0-9, OOD operators 10-19; the robot follows the handle force) and
#      a full model A trained on it;
#   2. closed-loop data under model A (Ours on terrain patches; the evaluation's course under Ours and
#      MSC-w/o-UA at constant authorities), appended to the walker data; the three Table III variants
#      trained on the union (8 epochs: the union is about 3.7x the walker data, so 8 epochs are about 30
#      walker-data epochs of steps; model A's best epoch was 7 of 20) and exported; the held-out episodes;
#      the full and force + motion models (and A) with the heading-offset augmentation (--heading-aug), which
#      needs Delta psi to undo: force only has none, a turned robot's force reads to it like a lateral pull;
#      closed_loop.json: A's and the new model's metrics on each closed-loop kind's held-out episodes.
#   bash scripts/train_intent_defaults.sh [OUT]      (OUT defaults to out/intent_defaults)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-out/intent_defaults}
py=${PYTHON:-.venv/bin/python}
t0=$(date +%s)
aug="--heading-aug 20"  # the variants that see Delta psi: windows re-read with the robot's body turned by up to 20 deg
"$py" -m train.train_intent $aug --out "$out/walker"
"$py" -m train.closed_loop_data --model "$out/walker/model" --data "$out/walker/data.npz" --out "$out/merged.npz"
"$py" -m train.train_intent --epochs 8 $aug --data "$out/merged.npz" --out "$out/full" --export uasc_jax/models/defaults/full
"$py" -m train.train_intent --epochs 8 $aug --modalities force_motion --data "$out/merged.npz" --out "$out/force_motion" \
  --export uasc_jax/models/defaults/force_motion
"$py" -m train.train_intent --epochs 8 --modalities force_only --data "$out/merged.npz" --out "$out/force_only" \
  --export uasc_jax/models/defaults/force_only
"$py" -c "from uasc_jax.intent_data import IntentData; IntentData.load('$out/merged.npz').heldout().save('uasc_jax/models/defaults/heldout.npz')"
"$py" -m train.closed_loop_data --after uasc_jax/models/defaults/full --out "$out/merged.npz"
cp "$out/closed_loop.json" uasc_jax/models/defaults/closed_loop.json
echo "intent defaults regenerated in $(( $(date +%s) - t0 )) s"
