#!/usr/bin/env bash
# The main job: set up .venv if needed, then fly the default swarm in SITL and print a summary.
# Extra arguments go to the runner (see --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/sitl-demo "$@"
