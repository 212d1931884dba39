#!/usr/bin/env bash
# The main job on its embedded default: set up (idempotent), then evaluate the default policy on
# the default suite and print the success table. Extra arguments go to `ivlr-gym eval`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/ivlr-gym eval --out "${IVLR_OUT:-runs/default}" --episodes "${IVLR_EPISODES:-5}" "$@"
