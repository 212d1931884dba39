#!/usr/bin/env bash
# The main job on its embedded default: set up (idempotent), then evaluate the shipped trained
# IVLR policy (full trace) and its no-trace twin on the task they were trained for, print the
# success table and write each episode's trace storyboard; then the full policy on the oracle
# trace (the scripted expert's pseudo-trace of the same episode), the ceiling of its planner.
# With arguments, they go to `ivlr-gym eval` instead (e.g. --policy maniskill-expert --episodes 5).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT="${IVLR_OUT:-runs/default}"
# The self_keyframes recipe's seed-0 pair (docs/results.md); checkpoints/pushcube holds the earlier recipe.
SHIPPED=checkpoints/pushcube_selfkf
if [ "$#" -gt 0 ]; then
  exec .venv/bin/ivlr-gym eval --out "$OUT" "$@"
fi
.venv/bin/ivlr-gym eval --policy ivlr \
  --checkpoint $SHIPPED/full --checkpoint $SHIPPED/no_trace \
  --episodes "${IVLR_EPISODES:-20}" --storyboard --out "$OUT"
# The ceiling: the same full policy acting on the scripted expert's pseudo-trace of each episode.
exec .venv/bin/ivlr-gym eval --policy ivlr --checkpoint $SHIPPED/full --trace oracle \
  --episodes "${IVLR_ORACLE_EPISODES:-10}" --out "$OUT/oracle"
