#!/usr/bin/env bash
# Issue 18's multi-stage tasks, end to end and resumable: expert demos, pseudo-traces, the full
# and no_trace variants trained with the task's recipe (configs/<task>_tiny.yaml; LIBERO then
# continues each run with configs/libero_long_task0_continue.yaml) on the same demos and codec,
# the seed-0 checkpoints shipped to checkpoints/<task>/, then the report's rows
# on the same episodes (never used by the demos): both variants on their own trace, the full one
# on the scripted expert's trace of the same episode (the oracle row, which also records the
# expert's own success: the ceiling), and random (the floor).
#   bash scripts/multistage.sh stackcube            # 100 demos, ManiSkill seed-0 episodes
#   bash scripts/multistage.sh libero_long_task0    # 50 demos from sampled starts, official states
#   EPISODES=10 ORACLE_EPISODES=5 SEEDS=0,1,2 bash scripts/multistage.sh stackcube
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
[ -x "$BIN/ivlr-gym" ] || bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
TASK=${1:?usage: multistage.sh stackcube|libero_long_task0}
EPISODES=${EPISODES:-20}
CONTINUE=""  # a second config that continues the first runs (LIBERO: 1,200 more steps)
ORACLE_EPISODES=${ORACLE_EPISODES:-10}
SEEDS=${SEEDS:-0}
SEEDS=${SEEDS// /,}
case "$TASK" in
  stackcube)
    ENV=IVLR-ManiSkill-StackCube-v0; DEMOS=demos/stackcube/stackcube_64.hdf5
    COLLECT=(-n "${N_DEMOS:-100}" --seed 1); PROTOCOL=(--seed 0) ;;
  libero_long_task0)
    ENV=IVLR-LiberoLong-v0; DEMOS=demos/libero/libero10_task0_64.hdf5
    COLLECT=(-n "${N_DEMOS:-50}" --tasks 0 --libero-init sampled --seed 1 --workers 1); PROTOCOL=(--tasks 0)
    CONTINUE=configs/libero_long_task0_continue.yaml; FINAL=runs/libero_long_ft ;;
  *) echo "unknown task '$TASK' (stackcube or libero_long_task0)" >&2; exit 2 ;;
esac
CONFIG=configs/${TASK}_tiny.yaml
OUT=runs/$TASK
SHIP=checkpoints/$TASK
mkdir -p "$OUT"

$BIN/ivlr-gym collect --env "$ENV" "${COLLECT[@]}" --image-size 64 --out "$DEMOS" --no-progress
[ -f "$(dirname "$DEMOS")/traces.jsonl" ] || $BIN/ivlr-gym traces build "$DEMOS"

train() {  # variant
  $BIN/ivlr-gym train --config "$CONFIG" --set data.demos="$DEMOS" --set model.variant="$1" \
    --set out_dir="$OUT/$1" --seeds "$SEEDS" --resume --no-progress
}
# The first run fits the codec and caches the latents; the second starts once they exist.
train full > "$OUT.full.log" 2>&1 &
first=$!
until compgen -G "$OUT/full/seed*/setup.json" > /dev/null || ! kill -0 $first 2>/dev/null; do sleep 10; done
train no_trace > "$OUT.no_trace.log" 2>&1
wait $first

FINAL=${FINAL:-$OUT}
if [ -n "$CONTINUE" ]; then  # each seed continues from its own last checkpoint of the first runs
  for variant in full no_trace; do
    for seed in ${SEEDS//,/ }; do
      $BIN/ivlr-gym train --config "$CONTINUE" --set data.demos="$DEMOS" --set model.variant="$variant" \
        --set model.init="$OUT/$variant/seed$seed/checkpoints/last/pretrained_model" \
        --set out_dir="$FINAL/$variant" --seeds "$seed" --resume --no-progress >> "$FINAL.$variant.log" 2>&1
    done
  done
fi

for variant in full no_trace; do  # the first seed's last checkpoint ships
  PYTHON=$BIN/python bash scripts/ship_checkpoint.sh "$FINAL/$variant/seed${SEEDS%%,*}" "$SHIP/$variant"
done

$BIN/ivlr-gym eval --policy ivlr --checkpoint "$SHIP/full" --checkpoint "$SHIP/no_trace" \
  --episodes "$EPISODES" "${PROTOCOL[@]}" --storyboard --out "$FINAL/eval" --no-progress
$BIN/ivlr-gym eval --policy ivlr --checkpoint "$SHIP/full" --trace oracle \
  --episodes "$ORACLE_EPISODES" "${PROTOCOL[@]}" --out "$FINAL/eval_oracle" --no-progress
$BIN/ivlr-gym eval --policy random --env "$ENV" --env-kwarg image_size=64 \
  --episodes "$EPISODES" "${PROTOCOL[@]}" --out "$OUT/eval_random" --no-progress
