#!/usr/bin/env bash
# LIBERO-Long task 0 with DART-style demos (issue 18): the shipped 1,800-step pair
# (checkpoints/libero_long_task0/{full,no_trace}) fine-tuned 600 steps on 50 demos collected with
# --action-noise 0.2 (seed 2: new sampled starts; the official init states stay held out), their
# pseudo-traces capped at the tiny preset's 8 stages; the last checkpoints ship as
# checkpoints/libero_long_task0_dart/{full,no_trace} and are evaluated on the 50 official init states,
# executing 4 of each chunk's 8 actions (and all 8, as the earlier rows). Resumable; docs/results.md
# says what it measured. SEEDS=1,2 (a comma list) trains and evaluates
# fine-tune seed replicates beside the shipped seed 0, from the same base checkpoints, demos and codec.
# N_STEPS=2 executes 2 actions per decode instead (folders end in _n2). STARTS=sampled evaluates
# on 30 sampled starts of eval seed 7 (neither a demo's start nor an official state; folders under
# $OUT/sampled) instead of the official states: the validation set that chose N_STEPS, and a second
# held-out set for the seeds.
#   bash scripts/libero_dart.sh
#   SEEDS=1,2 bash scripts/libero_dart.sh
#   STARTS=sampled N_STEPS=2 bash scripts/libero_dart.sh    # the validation of N_STEPS=2 (its full row)
#   STARTS=sampled SEEDS=0,1,2 bash scripts/libero_dart.sh
#   ORACLE_EPISODES=50 bash scripts/libero_dart.sh    # + seed 0's full on the expert's trace, states 0-49
# ROUND=2 is the second DART round: 600 more steps from the first round's pair
# (checkpoints/libero_long_task0_dart) on N_DEMOS of seed 2's DART demos: 100 (the first 50 and
# 50 more; the default) or 50 (the same demos: the control for the extra steps). Its runs go to
# runs/libero_dart_r2_d<N>; seed 0 of the 100-demo run ships as checkpoints/libero_long_task0_dart2.
#   ROUND=2 STARTS=sampled bash scripts/libero_dart.sh    # its validation on the 30 sampled starts
#   ROUND=2 N_DEMOS=50 STARTS=sampled bash scripts/libero_dart.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
[ -x "$BIN/ivlr-gym" ] || bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
ROUND=${ROUND:-1}
case $ROUND in
  1) N_DEMOS=${N_DEMOS:-50} OUT=runs/libero_dart INIT=checkpoints/libero_long_task0 SHIP=checkpoints/libero_long_task0_dart ;;
  2) N_DEMOS=${N_DEMOS:-100} OUT=runs/libero_dart_r2_d$N_DEMOS INIT=checkpoints/libero_long_task0_dart
     SHIP=checkpoints/libero_long_task0_dart2
     [ "$N_DEMOS" = 100 ] || SHIP=$OUT/ship/seed0 ;;
  *) echo "ROUND=$ROUND: use 1 (the first DART round) or 2 (the second)" >&2; exit 2 ;;
esac
case $ROUND/$N_DEMOS in
  */50) DEMOS=demos/libero_noise/libero10_task0_64.hdf5 ;;
  2/100) DEMOS=demos/libero_dart100/libero10_task0_64.hdf5 ;;
  *) echo "N_DEMOS=$N_DEMOS: the first round has 50 demos, the second 50 or 100" >&2; exit 2 ;;
esac
EPISODES=${EPISODES:-50}
SEEDS=${SEEDS:-0}
N_STEPS=${N_STEPS:-4}
STARTS=${STARTS:-official}
EVAL=(--episodes "$EPISODES") EVAL_OUT=$OUT
case $STARTS in
  official) ;;
  sampled) EVAL=(--episodes 30 --seed 7 --env-kwarg init_states=sampled) EVAL_OUT=$OUT/sampled ;;
  *) echo "STARTS=$STARTS: use official or sampled" >&2; exit 2 ;;
esac
mkdir -p "$EVAL_OUT"

$BIN/ivlr-gym collect --env IVLR-LiberoLong-v0 -n "$N_DEMOS" --tasks 0 --libero-init sampled --seed 2 --workers 1 \
  --image-size 64 --action-noise 0.2 --out "$DEMOS" --no-progress
[ -f "$(dirname "$DEMOS")/traces.jsonl" ] || $BIN/ivlr-gym traces build "$DEMOS" --max-stages 8

# full: the continuation recipe (peak lr 3e-4, 50 warm-up steps, self_keyframes from step 1 every 300)
$BIN/ivlr-gym train --config configs/libero_long_task0_continue.yaml --set model.variant=full \
  --set data.demos="$DEMOS" --set model.init="$INIT/full" --set max_steps=600 \
  --set out_dir="$OUT/full" --seeds "$SEEDS" --resume --no-progress > "$OUT.full.log" 2>&1
# no_trace: the same optimiser settings (self_keyframes do not apply to it)
$BIN/ivlr-gym train --config configs/libero_long_task0_tiny.yaml --set model.variant=no_trace \
  --set data.demos="$DEMOS" --set model.init="$INIT/no_trace" --set max_steps=600 \
  --set optim.lr=3e-4 --set optim.backbone_lr=3e-4 --set optim.action_lr=3e-4 --set optim.warmup_steps=50 \
  --set out_dir="$OUT/no_trace" --seeds "$SEEDS" --resume --no-progress > "$OUT.no_trace.log" 2>&1

# Seed 0 ships as $SHIP/<variant> (its evaluations: eval_<variant>_n$N_STEPS); other seeds stay under $OUT/ship.
ship_and_eval() {  # variant seed
  local variant=$1 seed=$2 dest="$OUT/ship/$1_seed$2" out="$EVAL_OUT/eval_$1_seed$2_n$N_STEPS"
  if [ "$seed" = 0 ]; then dest="$SHIP/$variant" out="$EVAL_OUT/eval_${variant}_n$N_STEPS"; fi
  PYTHON=$BIN/python bash scripts/ship_checkpoint.sh "$OUT/$variant/seed$seed" "$dest"
  $BIN/ivlr-gym eval --policy ivlr --checkpoint "$dest" --tasks 0 "${EVAL[@]}" \
    --policy-kwarg n_action_steps=$N_STEPS --out "$out" --no-progress
}
for seed in ${SEEDS//,/ }; do
  for variant in full no_trace; do ship_and_eval "$variant" "$seed"; done
done
# the shipped full policy at all 8 actions per decode (the earlier rows)
if [[ ",$SEEDS," == *,0,* && $N_STEPS == 4 && $STARTS == official && $ROUND == 1 ]]; then
  $BIN/ivlr-gym eval --policy ivlr --checkpoint "$SHIP/full" --tasks 0 --episodes "$EPISODES" \
    --out "$OUT/eval_full" --no-progress
fi
# the oracle-trace row: the shipped full policy acting on the expert's pseudo-trace of each episode
if [[ ${ORACLE_EPISODES:-0} -gt 0 && $STARTS == official ]]; then
  $BIN/ivlr-gym eval --policy ivlr --checkpoint "$SHIP/full" --tasks 0 --episodes "$ORACLE_EPISODES" \
    --policy-kwarg n_action_steps=$N_STEPS --trace oracle --out "$OUT/eval_full_n${N_STEPS}_oracle" --no-progress
fi
