#!/usr/bin/env bash
# Copy the model a training run stands for (its eval.select: the last checkpoint in the shipped
# configs) to a shipped folder, replacing what was there.
#   bash scripts/ship_checkpoint.sh runs/stackcube/full/seed0 checkpoints/stackcube/full
set -euo pipefail
RUN=${1:?usage: ship_checkpoint.sh RUN_FOLDER DEST}
DEST=${2:?usage: ship_checkpoint.sh RUN_FOLDER DEST}
PYTHON=${PYTHON:-$(dirname "$0")/../.venv/bin/python}
model=$("$PYTHON" -c "import sys; from ivlr_gym.training.checkpoint import resolve_model_dir; print(resolve_model_dir(sys.argv[1]))" "$RUN")
rm -rf "$DEST"
mkdir -p "$(dirname "$DEST")"
cp -rL "$model" "$DEST"
