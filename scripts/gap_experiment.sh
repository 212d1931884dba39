#!/usr/bin/env bash
# Issue 18's PushCube experiment, end to end and resumable: does a policy trained with its own
# sampled keyframes in the action rows (self_keyframes) act as well on its own trace as on the
# scripted expert's (oracle) trace, and at least as well as its no-trace twin? Every variant is
# trained for each seed of SEEDS on the same demos and codec; each checkpoint is evaluated on
# the same EPISODES episodes (seed 0, never used in training), the full ones on their own trace
# (scored against the oracle's) and on the oracle trace; the expert and random give the ceiling
# and floor on those episodes. Hours on two cores; each step resumes where it stopped.
#   bash scripts/gap_experiment.sh                      # 3 seeds, 600 steps, 30 episodes
#   SEEDS=0 STEPS=300 EPISODES=5 bash scripts/gap_experiment.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
BIN=.venv/bin
DEMOS=demos/pushcube/pushcube_64.hdf5
SEEDS=${SEEDS:-0,1,2}
STEPS=${STEPS:-600}
EPISODES=${EPISODES:-30}
OUT=${OUT:-runs/gap}
mkdir -p "$OUT"
SELF_KF=(--set self_keyframes.fraction=0.5 --set self_keyframes.start=250 --set self_keyframes.every=150)

$BIN/ivlr-gym collect --env IVLR-ManiSkill-PushCube-v0 -n 94 --seed 1 --image-size 64 --out "$DEMOS" --no-progress
[ -f "$(dirname "$DEMOS")/traces.jsonl" ] || $BIN/ivlr-gym traces build "$DEMOS"

train() {  # variant, out folder, extra overrides...
  local variant=$1 out=$2; shift 2
  $BIN/ivlr-gym train --config configs/pushcube_tiny.yaml --set data.demos="$DEMOS" \
    --set model.variant="$variant" --set out_dir="$out" --set max_steps="$STEPS" --set save_every=100 \
    --set eval.env=null --seeds "$SEEDS" --resume --no-progress "$@"
}
# The first run fits the codec and caches the latents; the second starts once they exist.
train full "$OUT/full_selfkf" "${SELF_KF[@]}" > "$OUT.full_selfkf.log" 2>&1 &
first=$!
until compgen -G "$OUT/full_selfkf/seed*/setup.json" > /dev/null || ! kill -0 $first 2>/dev/null; do sleep 10; done
train no_trace "$OUT/no_trace" > "$OUT.no_trace.log" 2>&1
wait $first

# One grid: the shipped checkpoints (the earlier recipe, one seed) first, so their cells keep
# their folders; then each replicate folder as one row group; expert and random rows; the base
# protocol and the oracle-trace ceiling; Table 3 carries both columns.
$BIN/python examples/compare_baselines.py --checkpoint checkpoints/pushcube/full --checkpoint checkpoints/pushcube/no_trace \
  --checkpoint "$OUT/full_selfkf" --checkpoint "$OUT/no_trace" --env-kwarg image_size=64 \
  --settings base,oracle_trace --episodes "$EPISODES" --out "$OUT/compare" --no-progress
