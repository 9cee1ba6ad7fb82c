#!/usr/bin/env bash
# Create .venv and install the exact versions of requirements.lock (hash-checked; the tests
# passed with them), then the project itself, editable, without touching its dependencies.
# Idempotent and quick when done. torch is the CPU wheel 2.13.0 (2.13.0+cpu, from pip's
# find-links /opt/wheels on this machine), so pip never reaches for a multi-GB CUDA build.
# Refresh the lock with scripts/lock.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
pipq() {  # pip, quiet; its whole output (less the local index's "is ignored" noise) on failure
    local log
    log=$(mktemp)
    if ! .venv/bin/python -m pip "$@" >"$log" 2>&1; then
        grep -v "is ignored" "$log" >&2
        rm -f "$log"
        echo "setup.sh: pip $* failed" >&2
        exit 1
    fi
    rm -f "$log"
}
stamp=.venv/.installed-$(cat pyproject.toml requirements.lock scripts/mavproxy.lock | sha1sum | cut -c1-12)
if [ ! -f "$stamp" ]; then
    pipq install -q --require-hashes -r requirements.lock
    pipq install -q --no-deps -e .
    # MAVProxy beside the environment, not in it (why: scripts/mavproxy.lock)
    rm -rf .venv/mavproxy
    pipq install -q --no-deps --require-hashes --target .venv/mavproxy -r scripts/mavproxy.lock
    .venv/bin/python -c "import sitl, torch, pymavlink, cv2, filterpy, rerun, mpe2, pytest"
    pipq check
    rm -f .venv/.installed-*
    touch "$stamp"
fi
# numba's kernels into its on-disk cache (~30 s on a fresh checkout, ~2 s once cached), so no
# flight or test pays the compile at take-off
.venv/bin/python scripts/warm_kernels.py
