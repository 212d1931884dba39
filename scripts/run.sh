#!/usr/bin/env bash
# The main job on its embedded default: set up (idempotent), then evaluate the shipped trained
# IVLR policy (full trace) and its no-trace twin on the task they were trained for, print the
# success table and write each episode's trace storyboard. With arguments, they go to
# `ivlr-gym eval` instead (e.g. --policy maniskill-expert --episodes 5).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${IVLR_OUT:-runs/default}"
SHIPPED=checkpoints/pushcube   # see the README for why PushCube and not StackCube
if [ "$#" -gt 0 ]; then
  exec .venv/bin/ivlr-gym eval --out "$OUT" "$@"
fi
exec .venv/bin/ivlr-gym eval --policy ivlr \
  --checkpoint $SHIPPED/full --checkpoint $SHIPPED/no_trace \
  --episodes "${IVLR_EPISODES:-20}" --storyboard --out "$OUT"
