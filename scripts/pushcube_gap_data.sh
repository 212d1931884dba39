# Sourced (not run) by the issue-18 PushCube comparisons, scripts/gap_*.sh, from the repository
# root: sets up, then makes sure of the data they all train on, so their runs share it — the
# 94 expert demos from seed 1 at 64 px and their pseudo-traces (collected once, resumable) —
# and defines wait_for_codec.
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
BIN=.venv/bin
DEMOS=demos/pushcube/pushcube_64.hdf5
$BIN/ivlr-gym collect --env IVLR-ManiSkill-PushCube-v0 -n 94 --seed 1 --image-size 64 --out "$DEMOS" --no-progress
[ -f "$(dirname "$DEMOS")/traces.jsonl" ] || $BIN/ivlr-gym traces build "$DEMOS"

wait_for_codec() {  # GLOB PID: until a first run has written GLOB (its setup.json: the codec is fitted and
  # the latents cached, so a second lane may start on them) or has died
  until compgen -G "$1" > /dev/null || ! kill -0 "$2" 2>/dev/null; do sleep 10; done
}
