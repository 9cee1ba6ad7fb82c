#!/usr/bin/env bash
# Issue 11: the route-aware pair. Starts from the session 2 policies, kept as models/policy_*_session2.pt
# (rebuilt from nothing by
# autonomy/configs/train_shipped.sh) and fine-tunes each with stage (c) on the scene mix that
# includes the lookahead scenes, with the knowledge it has in flight:
#   SemanticBC-DecAF: the leader-footprint map through the measured perception of the PPO
#                     codec at AWGN 10 dB and the EKF map, the route planner on that map;
#   DecAF:            local sensing (1.5 m); no planner (with local knowledge it hurt: see docs/policy.md).
# Three training seeds each, 20 iterations (the budget this 2-core machine allowed beside other
# work; see docs/policy.md); the kept iterate of each run is its best periodic evaluation on the
# validation worlds (seed 10000: wall, cul_de_sac, dense at N = 8), never on policy-eval's test seeds.
# Then autonomy/configs/pick_route.py --runs runs/route picks one run per policy by that kept validation score and
# copies it to models/.  SEEDS and ITERS may be overridden from the environment.
set -euo pipefail
cd "$(dirname "$0")/../.."
SEEDS=${SEEDS:-"11 12 13"}
ITERS=${ITERS:-20}
POLICY="--action velocity --avoidance-gain 2 --avoidance-arch per_obstacle --formation-bounded"
COMMON="--stages c --gamma 0.97 $POLICY --critic-warmup-iters 5 --eval-n-uavs 8 \
  --eval-scenarios wall,cul_de_sac,dense --eval-episodes 16 --eval-every 10 --iters-c $ITERS --lr-c 3e-4 \
  --c-avoidance-lr-scale 0.1 --groups-per-iter 2 --num-envs 16 --world-pool 256 --final-eval-episodes 8 \
  --scenarios-bc sparse,dense,wall,cul_de_sac,lane,configs/empty_wide.toml --no-progress"
mkdir -p runs/route
FIRST=${SEEDS%% *}
for seed in $SEEDS; do
    # the common starting point is evaluated once (in the first seed's run), not once per seed
    START=""; [ "$seed" = "$FIRST" ] && START="--eval-at-start"
    .venv/bin/policy-train $COMMON $START --init-weights models/policy_semanticbc_session2.pt --obstacle-source footprint \
        --perception-scheme codec_ppo --channel awgn --snr-db 10 --planner \
        --run-dir runs/route/semanticbc_s$seed --seed $seed --out runs/route/semanticbc_s$seed/policy.pt \
        > runs/route/semanticbc_s$seed.log 2>&1 &
    .venv/bin/policy-train $COMMON $START --init-weights models/policy_decaf_session2.pt --obstacle-source local --no-planner \
        --run-dir runs/route/decaf_s$seed --seed $seed --out runs/route/decaf_s$seed/policy.pt \
        > runs/route/decaf_s$seed.log 2>&1 &
done
wait
