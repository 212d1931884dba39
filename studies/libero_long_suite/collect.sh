#!/usr/bin/env bash
# Suite demonstrations for LIBERO-Long (issue 42): DART-style demos (--action-noise 0.2, as task 0's
# rounds) from sampled starts of base seed 3 (the official init states stay held out), both cameras
# at 64 px drawn with the decimated visual meshes (same physics, ≈ 5x cheaper renders), for TASKS
# (default all ten). The starts are tried in blocks of BLOCK per task, so a collection cut off at
# any point holds about as many demos of every task; a rerun skips what the file holds (resumable
# after a kill) and every start and noise draw is a function of the seeds. With the decimated
# meshes the expert's physics, not the rendering, is the cost: two halves of the suite collected
# side by side (one per core) and merged make the same demos in about half the time.
#   bash studies/libero_long_suite/collect.sh                  # N=60 starts per task, all tasks
#   TASKS=3,9 bash studies/libero_long_suite/collect.sh        # only some tasks
#   HALVES=1 bash studies/libero_long_suite/collect.sh         # tasks 0-4 and 5-9 side by side, merged
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${BIN:-.venv/bin}
[ -x "$BIN/ivlr-gym" ] || bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
N=${N:-60}
BLOCK=${BLOCK:-10}
TASKS=${TASKS:-0,1,2,3,4,5,6,7,8,9}
DEMOS=${DEMOS:-demos/libero_long_suite/libero10_64.hdf5}
WORKERS=${WORKERS:-2}
mkdir -p "$(dirname "$DEMOS")"
if [ -n "${HALVES:-}" ]; then
  part=${DEMOS%.hdf5}
  TASKS=0,1,2,3,4 DEMOS=$part.a.hdf5 WORKERS=1 HALVES= bash "$0" &
  TASKS=5,6,7,8,9 DEMOS=$part.b.hdf5 WORKERS=1 HALVES= bash "$0"
  wait
  $BIN/ivlr-gym convert merge "$part.a.hdf5" "$part.b.hdf5" --out "$DEMOS"
  exit 0
fi
for ((n = BLOCK; n <= N; n += BLOCK)); do
  $BIN/ivlr-gym collect --env IVLR-LiberoLong-v0 -n "$n" --tasks "$TASKS" --libero-init sampled --seed 3 \
    --workers "$WORKERS" --image-size 64 --action-noise 0.2 --low-poly-meshes --out "$DEMOS" --no-progress
done
