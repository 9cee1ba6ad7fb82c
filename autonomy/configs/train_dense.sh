#!/usr/bin/env bash
# Issue 11, session 6: dense-weighted stage (c) fine-tune of the shipped route-frame pair.
# Session 5's pair met every target but dense at N = 12 and 16 (94.5 / 85 % success, 5 / 13 %
# collision episodes against >= 90 % and <= 2 %). In its training mix dense at N >= 12 was ~6 %
# of the rollouts (1 scene of 6, 5 sizes of 13). This fine-tune draws dense three times as often
# (3 of 8 scene slots) from the shipped pair, same recipe otherwise; DecAF gets the same mix and
# budget. The kept iterate is the best on the validation worlds (seed 10000: wall, cul_de_sac,
# dense at N = 8 and 16), the start competing, never policy-eval's test seeds; then
# pick_route.py --runs runs/dense picks one run per policy. SEEDS and ITERS from the environment.
set -euo pipefail
START=session5 RUNS=dense SCENES_BC=dense,dense,dense,sparse,wall,cul_de_sac,lane,configs/empty_wide.toml SEEDS=${SEEDS:-"31 32"} \
    exec bash "$(dirname "$0")/finetune_pair.sh"
