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
cd "$(dirname "$0")/../.."
SEEDS=${SEEDS:-"31 32"}
ITERS=${ITERS:-30}
mkdir -p runs/dense
POLICY="--action velocity --avoidance-gain 2 --avoidance-arch per_obstacle --formation-bounded --frame route"
COMMON="--stages c --gamma 0.97 $POLICY --critic-warmup-iters 5 --eval-n-uavs 8,16 \
  --eval-scenarios wall,cul_de_sac,dense --eval-episodes 16 --eval-every 10 --iters-c $ITERS --lr-c 3e-4 \
  --c-avoidance-lr-scale 0.1 --groups-per-iter 2 --num-envs 16 --world-pool 256 --final-eval-episodes 8 \
  --scenarios-bc dense,dense,dense,sparse,wall,cul_de_sac,lane,configs/empty_wide.toml --no-progress --eval-at-start"
job() {  # job NAME SEED
    if [ "$1" = semanticbc ]; then
        SRC="--init-weights models/policy_semanticbc_session5.pt --obstacle-source footprint \
             --perception-scheme codec_ppo --channel awgn --snr-db 10 --planner"
    else
        SRC="--init-weights models/policy_decaf_session5.pt --obstacle-source local --no-planner"
    fi
    .venv/bin/policy-train $COMMON $SRC --run-dir runs/dense/$1_s$2 --seed $2 --out runs/dense/$1_s$2/policy.pt \
        > runs/dense/$1_s$2.log 2>&1
}
export -f job; export COMMON
for seed in $SEEDS; do echo "semanticbc $seed"; echo "decaf $seed"; done | xargs -P 2 -L 1 bash -c 'job "$0" "$1"'
