#!/usr/bin/env bash
# Reproduces the shipped policies (session 2 recipe). Stage (a) sees no obstacles, so
# SemanticBC-DecAF and DecAF share it; stages (b) and (c) then run for each obstacle source,
# in parallel (one core each), then stage (c) continues. As it ran on the 2-core machine (with
# another training beside each step): stage (a) ~10 min, (b)+(c) ~8 min, (c) continued ~12 min.
# The trainer's own defaults are the first (session 1) recipe.
set -euo pipefail
cd "$(dirname "$0")/../.."
POLICY="--action velocity --avoidance-gain 2 --avoidance-arch per_obstacle --formation-bounded"
# (a) formation and navigation, targets ahead to abeam, kept iterate picked at N = 4, 8, 16
.venv/bin/policy-train --stages a --scenarios-a configs/empty_wide.toml,configs/empty_near.toml $POLICY \
    --eval-n-uavs 4,8,16 --iters-a 600 --run-dir runs/aG --seed 1
# (b) avoidance prior (regression onto the analytic field), then MAPPO on the avoidance part;
# (c) both jointly, the avoidance part at a tenth of the step size; two (scenario, N) rollouts per update
for src in global local; do
    .venv/bin/policy-train --stages bc --init-from runs/aG/stage_a_best.ckpt --obstacle-source $src --gamma 0.97 \
        $POLICY --avoidance-prior-steps 3000 --eval-at-start --eval-n-uavs 4,8 --eval-every 20 \
        --iters-b 40 --lr-b 1e-4 --iters-c 200 --lr-c 3e-4 --c-avoidance-lr-scale 0.1 --groups-per-iter 2 \
        --num-envs 16 --scenarios-bc sparse,dense,configs/empty_wide.toml --run-dir runs/Q_$src --seed 1 --out runs/Q_$src/policy.pt &
done
wait
# (c) continued: 300 more iterations from each kept stage (c) iterate (seed 2), the kept one
# again the best periodic evaluation (the start competes): SemanticBC-DecAF kept 160, DecAF 300
for src in global local; do
    out=models/policy_semanticbc.pt; [ "$src" = local ] && out=models/policy_decaf.pt
    .venv/bin/policy-train --stages c --init-from runs/Q_$src/stage_c_best.ckpt --obstacle-source $src --gamma 0.97 \
        $POLICY --eval-at-start --eval-n-uavs 4,8 --eval-every 20 --iters-c 300 --lr-c 3e-4 \
        --c-avoidance-lr-scale 0.1 --groups-per-iter 2 --num-envs 16 --scenarios-bc sparse,dense,configs/empty_wide.toml \
        --run-dir runs/R_$src --seed 2 --out $out &
done
wait
