#!/usr/bin/env bash
# The test command: sets up .venv if needed, then runs the whole pytest suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# both cores (pytest-xdist): each test file on one worker, so a file's module fixtures (a
# trained policy, an extracted PX4) are built once; PYTEST_WORKERS=0 runs in one process
exec .venv/bin/python -m pytest -n "${PYTEST_WORKERS:-auto}" --dist loadfile "$@"
