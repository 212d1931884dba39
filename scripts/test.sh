#!/usr/bin/env bash
# Set up (idempotent), then run the test suite against the real simulators, headless.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m pytest -q "$@"
