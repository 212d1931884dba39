#!/usr/bin/env bash
# Regenerate the shipped StackCube checkpoints from nothing, with fixed seeds: expert demos,
# pseudo-traces, then the full and no-trace models trained with the identical recipe and data.
# Each step resumes where an interrupted run stopped. Hours on two CPU cores (see README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
N_DEMOS=${N_DEMOS:-200}
DEMOS=demos/stackcube/stackcube_64.hdf5
.venv/bin/ivlr-gym collect --env IVLR-ManiSkill-StackCube-v0 -n "$N_DEMOS" --seed 1 --image-size 64 --out "$DEMOS" --no-progress
.venv/bin/ivlr-gym traces build "$DEMOS"
for variant in full no_trace; do
  .venv/bin/ivlr-gym train --config configs/stackcube_tiny.yaml --set data.demos="$DEMOS" \
    --set model.variant="$variant" --set out_dir="runs/stackcube/$variant" --resume --no-progress
  rm -rf "checkpoints/stackcube/$variant"
  mkdir -p checkpoints/stackcube
  cp -r "runs/stackcube/$variant/best" "checkpoints/stackcube/$variant"
done
.venv/bin/ivlr-gym eval --policy ivlr --checkpoint checkpoints/stackcube/full \
  --checkpoint checkpoints/stackcube/no_trace --episodes 50 --out runs/stackcube/eval50
