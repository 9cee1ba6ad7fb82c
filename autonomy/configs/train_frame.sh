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
START=session3 RUNS=frame SCENES_BC=sparse,dense,wall,cul_de_sac,lane,configs/empty_wide.toml SEEDS=${SEEDS:-"21 22 23"} \
    exec bash "$(dirname "$0")/finetune_pair.sh"
