#!/usr/bin/env bash
# The main job: set up .venv if needed, fly the default swarm mission in SITL with the shipped
# models (simulator + radio shim + one agent per UAV, lockstep), then review the run: merge and
# verify its Rerun recordings, write plots, print the summary. Extra arguments go to swarm-launch
# (see: .venv/bin/swarm-launch --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
run="runs/$(date +%Y%m%d-%H%M%S)-main"
status=0
.venv/bin/swarm-launch --out "$run" "$@" || status=$?
if [ -f "$run/summary.json" ]; then
    echo "== review =="
    .venv/bin/swarm-review "$run" | tail -n 5
fi
exit $status
