#!/usr/bin/env bash
# StackCube on four times the demos (issue 18): at 100 demos both variants memorise the training
# scenes and never grasp from a held-out start (docs/results.md). This collects N_PER_SEED expert
# demos with `--after-success 10` for each of seeds 1 and 3 (two collections, one per core),
# merges them, builds their pseudo-traces, fine-tunes the shipped 800-step pair
# (checkpoints/stackcube/{full,no_trace}) with configs/stackcube_continue.yaml on them, and
# evaluates the last checkpoints on EPISODES held-out ManiSkill seed-0 episodes (never a demo's),
# the full one also on the expert's trace of the first ORACLE_EPISODES (the oracle row, with the
# expert's own success). Resumable at every step. ROUND=2 is 600 more steps of the same recipe (a
# second warm restart) from the first round's pair, into runs/stackcube_more_r2. ROUND=aux is
# round 1 again with the auxiliary localisation loss (data.aux_targets: cubes A and B relative to
# the hand, regressed from every action query), into runs/stackcube_aux; ROUND=aux2 is 1,000 more
# steps of it from that round's pair, into runs/stackcube_aux_r2. ROUND=mask is 1,000 more
# steps from the shipped aux pair (checkpoints/stackcube_aux) with the aux loss and heavy context
# masking in full's context rows (every context row masked, each keyframe dropped with probability
# 0.75; reasoning rows are never masked; a no-op for no_trace, which has no trace), into
# runs/stackcube_mask; ROUND=aux3 is the same 1,000 steps without the masking (its control), into
# runs/stackcube_aux3. ROUND=both is aux3 with augment.prefix_shift and data.reasoning_actions: false
# (full's prefix shifted like the live frames, actions learnt from context rows only; both no-ops for
# no_trace), into runs/stackcube_both; ROUND=both2 is 1,000 more steps of it from that round's
# checkpoints, into runs/stackcube_both_r2. ROUND=rf is 1,000 more steps of both2's recipe from its checkpoints with
# data.reasoning_fraction 0.1 (the planner is trained; nine rows in ten teach actions; a no-op for no_trace), into
# runs/stackcube_rf. ROUND=gated starts both variants from the same seed's 5,500-step no_trace checkpoint
# (runs/stackcube_rf/ship, the rf round's twin): full is warm-started as model.overrides.trace_read=gated (its
# actions read the trace only through the zero-gated reader, so it starts acting exactly as the no_trace model), its
# planner trained from there (self keyframes from step 500); no_trace runs the same 1,000 steps as its paired twin;
# into runs/stackcube_gated; ROUND=gated2 is 1,000 more steps of the same recipe from that round's shipped seed-0 pair
# (checkpoints/stackcube_gated; the reader's output norms were still growing), self keyframes refreshed from its
# first step, into runs/stackcube_gated2; every seed starts from that pair (seeds 1+ are fine-tune seed replicates).
# A chained round starts each fine-tune seed from the same seed of the round before (@SEED@ in INIT). VARIANTS picks
# which of full,no_trace a round trains.
#   bash scripts/stackcube_more_demos.sh
#   SEEDS=1 bash scripts/stackcube_more_demos.sh     # a fine-tune seed replicate (same data, codec, init)
#   ROUND=2 bash scripts/stackcube_more_demos.sh
#   ROUND=aux bash scripts/stackcube_more_demos.sh && ROUND=aux2 bash scripts/stackcube_more_demos.sh
#   ROUND=mask bash scripts/stackcube_more_demos.sh && ROUND=aux3 VARIANTS=full bash scripts/stackcube_more_demos.sh
#   ROUND=both SEEDS=0,1 bash scripts/stackcube_more_demos.sh && ROUND=both2 SEEDS=0,1 bash scripts/stackcube_more_demos.sh
#   ROUND=rf SEEDS=0,1 bash scripts/stackcube_more_demos.sh
#   ROUND=gated SEEDS=0,1 EPISODES=50 bash scripts/stackcube_more_demos.sh
#   ROUND=gated2 SEEDS=0,1,2 EPISODES=100 ORACLE_EPISODES=10 bash scripts/stackcube_more_demos.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
[ -x "$BIN/ivlr-gym" ] || bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS=1
N_PER_SEED=${N_PER_SEED:-200}
EPISODES=${EPISODES:-20}
ORACLE_EPISODES=${ORACLE_EPISODES:-10}
SEEDS=${SEEDS:-0}
VARIANTS=${VARIANTS:-full,no_trace}
DIR=demos/stackcube_as10
DEMOS=$DIR/stackcube_64.hdf5
EXTRA=()
AUX=(--set 'data.aux_targets=["objects/cubeA/pos","objects/cubeB/pos"]')
MASK=(--set augment.mask_prob=1.0 --set augment.keyframe_mask_rate=0.75)
NOROUTE=(--set augment.prefix_shift=true --set data.reasoning_actions=false)
case ${ROUND:=1} in
  1) OUT=runs/stackcube_more INIT=checkpoints/stackcube/%s STEPS=1500 ;;
  2) OUT=runs/stackcube_more_r2 INIT=runs/stackcube_more/ship/%s_seed@SEED@ STEPS=600 ;;
  aux) OUT=runs/stackcube_aux INIT=checkpoints/stackcube/%s STEPS=1500 EXTRA=("${AUX[@]}") ;;
  aux2) OUT=runs/stackcube_aux_r2 INIT=runs/stackcube_aux/ship/%s_seed@SEED@ STEPS=1000 EXTRA=("${AUX[@]}") ;;
  aux3) OUT=runs/stackcube_aux3 INIT=checkpoints/stackcube_aux/%s STEPS=1000 EXTRA=("${AUX[@]}") ;;
  mask) OUT=runs/stackcube_mask INIT=checkpoints/stackcube_aux/%s STEPS=1000 EXTRA=("${AUX[@]}" "${MASK[@]}") ;;
  both) OUT=runs/stackcube_both INIT=checkpoints/stackcube_aux/%s STEPS=1000 EXTRA=("${AUX[@]}" "${NOROUTE[@]}") ;;
  both2) OUT=runs/stackcube_both_r2 INIT=runs/stackcube_both/ship/%s_seed@SEED@ STEPS=1000 EXTRA=("${AUX[@]}" "${NOROUTE[@]}") ;;
  rf) OUT=runs/stackcube_rf INIT=runs/stackcube_both_r2/ship/%s_seed@SEED@ STEPS=1000
    EXTRA=("${AUX[@]}" "${NOROUTE[@]}" --set data.reasoning_fraction=0.1) ;;
  gated) OUT=runs/stackcube_gated INIT=runs/stackcube_rf/ship/no_trace_seed@SEED@ STEPS=1000
    EXTRA=("${AUX[@]}" --set augment.prefix_shift=true --set model.overrides.trace_read=gated
      --set self_keyframes.start=500) ;;
  gated2) OUT=runs/stackcube_gated2 INIT=checkpoints/stackcube_gated/%s STEPS=1000
    EXTRA=("${AUX[@]}" --set augment.prefix_shift=true --set model.overrides.trace_read=gated
      --set self_keyframes.start=1) ;;
  *) echo "ROUND=$ROUND: use 1 (from the shipped 800-step pair), 2 (600 more steps from round 1), aux, aux2, aux3, mask, both, both2, rf, gated or gated2" >&2
    exit 2 ;;
esac
mkdir -p "$OUT" "$DIR"

pids=()
for s in 1 3; do
  $BIN/ivlr-gym collect --env IVLR-ManiSkill-StackCube-v0 -n "$N_PER_SEED" --seed $s --after-success 10 \
    --image-size 64 --out "$DIR/seed$s.hdf5" --no-progress > "$OUT.collect_seed$s.log" 2>&1 &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
$BIN/ivlr-gym convert merge "$DIR/seed1.hdf5" "$DIR/seed3.hdf5" --out "$DEMOS"
[ -f "$DIR/traces.jsonl" ] || $BIN/ivlr-gym traces build "$DEMOS"

train() {  # variant seed
  local init
  init=$(printf "$INIT" "$1")
  $BIN/ivlr-gym train --config configs/stackcube_continue.yaml --set model.variant="$1" \
    --set data.demos="$DEMOS" --set model.init="${init//@SEED@/$2}" --set out_dir="$OUT/$1" --seeds "$2" \
    --set max_steps=$STEPS "${EXTRA[@]}" \
    --resume --no-progress >> "$OUT.$1.seed$2.log" 2>&1
}
evaluate() {  # variant seed: ship the last checkpoint under $OUT/ship, evaluate it held out
  local dest="$OUT/ship/$1_seed$2"
  PYTHON=$BIN/python bash scripts/ship_checkpoint.sh "$OUT/$1/seed$2" "$dest"
  $BIN/ivlr-gym eval --policy ivlr --checkpoint "$dest" --episodes "$EPISODES" --seed 0 \
    --out "$OUT/eval_$1_seed$2" --no-progress > "$OUT.eval_$1_seed$2.log" 2>&1
}
has() { [[ ",$VARIANTS," == *,$1,* ]]; }
for seed in ${SEEDS//,/ }; do
  lanes=()
  if has full; then
    # full builds the latent cache of the merged file; no_trace starts once it exists (same codec)
    train full "$seed" &
    first=$!
    until compgen -G "$OUT/full/seed$seed/setup.json" > /dev/null || ! kill -0 $first 2>/dev/null; do sleep 10; done
  fi
  if has no_trace; then
    (train no_trace "$seed" && evaluate no_trace "$seed") &
    lanes+=($!)
  fi
  if has full; then
    wait $first
    evaluate full "$seed"
  fi
  for pid in "${lanes[@]}"; do wait "$pid"; done
done
if has full && [[ ",$SEEDS," == *,0,* && $ORACLE_EPISODES -gt 0 ]]; then
  $BIN/ivlr-gym eval --policy ivlr --checkpoint "$OUT/ship/full_seed0" --trace oracle --episodes "$ORACLE_EPISODES" \
    --seed 0 --out "$OUT/eval_full_seed0_oracle" --no-progress > "$OUT.eval_full_seed0_oracle.log" 2>&1
fi
