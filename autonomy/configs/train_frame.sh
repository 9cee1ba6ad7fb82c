#!/usr/bin/env bash
# Issue 11, session 5: the route-frame pair. Starts from the session 3 route-aware pair
# (models/policy_*_session3.pt, made by train_route.sh + pick_route.py) and fine-tunes each with
# stage (c) after switching its networks to the route frame (PolicyConfig.frame = 'route': every
# vector of the observation turned into the target direction's frame, so the policy no longer
# carries the northward bias that every training mission gave it; see docs/policy.md). The
# swarm's path (EnvConfig.route_reference = 'centroid') is the env default since session 4.
#   SemanticBC-DecAF: the leader-footprint map through the measured perception of the PPO
#                     codec at AWGN 10 dB and the EKF map, the route planner on that map;
#   DecAF:            local sensing (1.5 m), no planner; the same architecture, frame and budget.
# Three training seeds each; the kept iterate of each run is its best periodic evaluation on the
# validation worlds (seed 10000: wall, cul_de_sac, dense at N = 8 and 16), the start competing,
# never policy-eval's test seeds. Then pick_route.py --runs runs/frame picks one run per policy.
# SEEDS and ITERS may be overridden from the environment.
set -euo pipefail
cd "$(dirname "$0")/../.."
SEEDS=${SEEDS:-"21 22 23"}
ITERS=${ITERS:-30}
mkdir -p runs/frame
POLICY="--action velocity --avoidance-gain 2 --avoidance-arch per_obstacle --formation-bounded --frame route"
COMMON="--stages c --gamma 0.97 $POLICY --critic-warmup-iters 5 --eval-n-uavs 8,16 \
  --eval-scenarios wall,cul_de_sac,dense --eval-episodes 16 --eval-every 10 --iters-c $ITERS --lr-c 3e-4 \
  --c-avoidance-lr-scale 0.1 --groups-per-iter 2 --num-envs 16 --world-pool 256 --final-eval-episodes 8 \
  --scenarios-bc sparse,dense,wall,cul_de_sac,lane,configs/empty_wide.toml --no-progress --eval-at-start"
job() {  # job NAME SEED
    if [ "$1" = semanticbc ]; then
        SRC="--init-weights models/policy_semanticbc_session3.pt --obstacle-source footprint \
             --perception-scheme codec_ppo --channel awgn --snr-db 10 --planner"
    else
        SRC="--init-weights models/policy_decaf_session3.pt --obstacle-source local --no-planner"
    fi
    .venv/bin/policy-train $COMMON $SRC --run-dir runs/frame/$1_s$2 --seed $2 --out runs/frame/$1_s$2/policy.pt \
        > runs/frame/$1_s$2.log 2>&1
}
export -f job; export COMMON
# two at a time (one per core), in this order as slots free (a DecAF run takes ~2 min, a
# SemanticBC-DecAF one ~15: the planner and the footprint map)
for seed in $SEEDS; do echo "semanticbc $seed"; echo "decaf $seed"; done | xargs -P 2 -L 1 bash -c 'job "$0" "$1"'
