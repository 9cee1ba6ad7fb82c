#!/usr/bin/env bash
# Create .venv and install the project with its test extras. Idempotent and quick when done.
# torch is pinned to the CPU wheel 2.13.0 first, so that the range in pyproject.toml is
# already satisfied and pip never reaches for a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
    .venv/bin/python -c "import torch" 2>/dev/null || \
        .venv/bin/python -m pip install -q "torch==2.13.0" 2>&1 | grep -v "is ignored" || true
    .venv/bin/python -m pip install -q -e ".[test]" 2>&1 | grep -v "is ignored" || true
    .venv/bin/python -c "import sitl, torch, pymavlink, cv2, filterpy, rerun" 
    rm -f .venv/.installed-*
    touch "$stamp"
fi
