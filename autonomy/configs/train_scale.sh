#!/usr/bin/env bash
# Issue 13, session 8: one policy for N = 4..64. The shipped pair (session 7: the session 6
# networks with the separation layer, copied to models/policy_*_session7.pt) was trained with
# N in 4..16; its observation's swarm-size input (N / 16) is out of range beyond, and at N = 32
# sparse it succeeded in 50 % of policy-eval's episodes (formation timeouts, no collisions).
# This stage (c) fine-tune draws N from 4..64 (uniform, two draws per update), the session 6
# scene mix and recipe otherwise, the layer kept; DecAF gets the same mix and budget. The kept
# iterate is the best on the validation worlds (seed 10000: wall, cul_de_sac, dense at N = 8,
# 16 and 32, the start competing), never policy-eval's test seeds; then
#   .venv/bin/python autonomy/configs/pick_route.py --runs runs/scale
# picks one run per policy. SEEDS and ITERS from the environment.
set -euo pipefail
# run 1 (runs/scale, seed 41): the validation grid below; both runs kept their start or got
# worse at N = 32 (docs/policy.md, issue 13). Run 2 (runs/scale2, seed 42) after the episode
# time limit began to scale with sqrt(N / 16) (EnvConfig.size_time_ref_n): sparse twice as often,
# N from 8..64, the validation on sparse, dense and wall at N = 8, 32 and 64:
#   RUNS=scale2 SEEDS=42 SCENES_BC=sparse,sparse,dense,wall,cul_de_sac,lane,configs/empty_wide.toml \
#     EVAL="--eval-n-uavs 8,32,64 --eval-scenarios sparse,dense,wall --n-uavs-min 8" bash autonomy/configs/train_scale.sh
START=session7 RUNS=${RUNS:-scale} SCENES_BC=${SCENES_BC:-dense,dense,dense,sparse,wall,cul_de_sac,lane,configs/empty_wide.toml} \
    SEEDS=${SEEDS:-"41"} ITERS=${ITERS:-30} \
    EXTRA="--separation-gain-per-s 2 --n-uavs-max 64 ${EVAL:---eval-n-uavs 8,16,32}" \
    exec bash "$(dirname "$0")/finetune_pair.sh"
