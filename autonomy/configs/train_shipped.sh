#!/usr/bin/env bash
# Reproduces the shipped policies (the trainer's defaults are the shipped recipe).
# Stage (a) sees no obstacles, so SemanticBC-DecAF and DecAF share it; stages (b) and (c)
# then run for each obstacle source (in parallel: one core each).
set -euo pipefail
cd "$(dirname "$0")/../.."
.venv/bin/policy-train --stages a --run-dir runs/stage_a --seed 1 --formation-tolerance-m 0.5
.venv/bin/policy-train --stages bc --init-from runs/stage_a/stage_a_best.ckpt --obstacle-source global --gamma 0.97 \
    --run-dir runs/semanticbc_gated --seed 1 --out models/policy_semanticbc.pt &
.venv/bin/policy-train --stages bc --init-from runs/stage_a/stage_a_best.ckpt --obstacle-source local --gamma 0.97 \
    --run-dir runs/decaf_gated --seed 1 --out models/policy_decaf.pt &
wait
