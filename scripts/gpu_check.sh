#!/usr/bin/env bash
# The CUDA path measured in one prepared run (≤ 8 min on one H100), its figures as JSON:
#   bash scripts/gpu_check.sh                                # on a GPU machine: cuda, showo2-1.5b
#   bash scripts/gpu_check.sh --device cpu --preset tiny     # here, in the test suite (seconds)
# Writes $OUT/gpu_check.json (or --out DIR; default runs/gpu_check). Every part fails soft: an
# error is recorded in the JSON and the other parts still run (see ivlr_gym/gpu_check.py).
# Uses .venv/bin/python when there is one, else $PYTHON or python3 (a GPU machine's own torch).
set -uo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
OUT_DIR="${OUT:-runs/gpu_check}"
for ((i = 1; i <= $#; i++)); do  # the folder the JSON goes to, for the fallback below
    if [ "${!i}" = "--out" ]; then j=$((i + 1)); OUT_DIR="${!j}"; fi
done
mkdir -p "$OUT_DIR"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
"$PY" -m ivlr_gym.gpu_check --out "$OUT_DIR" "$@"
rc=$?
if [ ! -s "$OUT_DIR/gpu_check.json" ]; then  # the interpreter could not even start the check
    printf '{"error": "python -m ivlr_gym.gpu_check exited with %s before writing figures (interpreter %s)", "parts": {}}\n' \
        "$rc" "$PY" > "$OUT_DIR/gpu_check.json"
fi
exit $rc
