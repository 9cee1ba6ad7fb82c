#!/usr/bin/env bash
# Refresh requirements.lock, the exact versions (with sha256 hashes) that scripts/setup.sh
# installs and the tests passed with. Run after changing pyproject.toml's dependencies, then
# run the whole suite (bash scripts/test.sh -q) and commit both files together.
#   bash scripts/lock.sh            # pip-tools in .venv-lock/ (created on first use)
set -euo pipefail
cd "$(dirname "$0")/.."
tools=.venv-lock
if [ ! -x "$tools/bin/pip-compile" ]; then
    "${PYTHON:-python3}" -m venv "$tools"
    "$tools/bin/python" -m pip install -q pip-tools 2>&1 | grep -v "is ignored" || true
fi
"$tools/bin/pip-compile" --quiet --extra test --generate-hashes --strip-extras --allow-unsafe --no-emit-index-url --no-emit-find-links \
    -c scripts/lock-constraints.txt --output-file requirements.lock pyproject.toml 2>&1 | grep -v "is ignored" || true
echo "requirements.lock: $(grep -c '==' requirements.lock) pinned packages"
