#!/usr/bin/env bash
# Issue 11, session 7: the separation layer on the session 6 pair (models/policy_*_session6.pt).
# Session 6 left dense at N = 12 / 16 with 6 / 4.5 % collision episodes (target <= 2 %). Three in
# four were UAV-UAV contacts in transit: slow squeezes (0.2-0.6 m/s closing over 0.5-1 s) where
# the obstacle rows pushed UAVs into each other faster than the learnt neighbour rows pushed them
# apart. Two stage (c) fine-tunes that priced the closing speed between neighbours
# (--uav-closing-weight 8, avoidance step size x0.3 or x0.1) made dense N = 16 worse on the
# validation seeds (docs/policy.md, session 7). What worked is structural: the action's
# separation layer (PolicyConfig.separation_gain_per_s, autonomy/policy/model.py) caps the
# desired velocity's closing speed on near neighbours and known near obstacles. This wraps the
# session 6 networks, unchanged, with the layer at the gain picked on the validation seeds
# (policy-eval --separation-ablation; 2 /s): zero iterations of stage (c), the start's
# validation evaluation kept (keep-best at iteration 0). DecAF gets the same layer.
# Then: .venv/bin/python autonomy/configs/pick_route.py --runs runs/separation
set -euo pipefail
START=session6 RUNS=separation SCENES_BC=dense,dense,dense,sparse,wall,cul_de_sac,lane,configs/empty_wide.toml \
    SEEDS=0 ITERS=0 EXTRA="--separation-gain-per-s ${SEPARATION_GAIN:-2}" \
    exec bash "$(dirname "$0")/finetune_pair.sh"
