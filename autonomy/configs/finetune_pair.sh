#!/usr/bin/env bash
# The stage (c) fine-tune of a SemanticBC-DecAF / DecAF pair that train_frame.sh (session 5)
# and train_dense.sh (session 6) share: route-frame networks, the validation worlds that pick
# each run's kept iterate (seed 10000: wall, cul_de_sac, dense at N = 8 and 16, the start
# competing), two runs at a time. The caller sets:
#   START       the pair to start from: models/policy_{semanticbc,decaf}_$START.pt
#   RUNS        the runs folder (runs/$RUNS/<policy>_s<seed>)
#   SCENES_BC   the training scenes (comma-separated; repeat one to draw it more often)
#   SEEDS, ITERS (defaults below; overridable from the environment)
#   EXTRA       more policy-train options for both policies (optional)
#   POLICIES    which of the pair to train (default: both, "semanticbc decaf")
set -euo pipefail
cd "$(dirname "$0")/../.."
: "${START:?}" "${RUNS:?}" "${SCENES_BC:?}" "${SEEDS:?}"
ITERS=${ITERS:-30}
mkdir -p "runs/$RUNS"
POLICY="--action velocity --avoidance-gain 2 --avoidance-arch per_obstacle --formation-bounded --frame route"
COMMON="--stages c --gamma 0.97 $POLICY --critic-warmup-iters 5 --eval-n-uavs 8,16 \
  --eval-scenarios wall,cul_de_sac,dense --eval-episodes 16 --eval-every 10 --iters-c $ITERS --lr-c 3e-4 \
  --c-avoidance-lr-scale 0.1 --groups-per-iter 2 --num-envs 16 --world-pool 256 --final-eval-episodes 8 \
  --scenarios-bc $SCENES_BC --no-progress --eval-at-start ${EXTRA:-}"
job() {  # job NAME SEED
    if [ "$1" = semanticbc ]; then
        SRC="--init-weights models/policy_semanticbc_$START.pt --obstacle-source footprint \
             --perception-scheme codec_ppo --channel awgn --snr-db 10 --planner"
    else
        SRC="--init-weights models/policy_decaf_$START.pt --obstacle-source local --no-planner"
    fi
    .venv/bin/policy-train $COMMON $SRC --run-dir "runs/$RUNS/$1_s$2" --seed "$2" --out "runs/$RUNS/$1_s$2/policy.pt" \
        > "runs/$RUNS/$1_s$2.log" 2>&1
}
export -f job; export COMMON START RUNS
# two at a time (one per core), in this order as slots free (a DecAF run takes ~2 min, a
# SemanticBC-DecAF one ~5-15: the planner and the footprint map)
for seed in $SEEDS; do for p in ${POLICIES:-semanticbc decaf}; do echo "$p $seed"; done; done | xargs -P 2 -L 1 bash -c 'job "$0" "$1"'
