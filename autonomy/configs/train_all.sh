#!/usr/bin/env bash
# The shipped formation-policy pair from nothing: the five recipes in the order they were made,
# each step starting from the pair the step before shipped (docs/policy.md says why each exists).
#   1. train_shipped.sh                      session 2: stages a, b, c        -> policy_*_session2.pt
#   2. train_route.sh + pick_route.py        session 3: route-aware stage c   -> policy_*_session3.pt
#   3. train_frame.sh + pick_route.py        session 5: route-frame stage c   -> policy_*_session5.pt
#   4. train_dense.sh + pick_route.py        session 6: dense-weighted stage c -> policy_*_session6.pt
#   5. train_separation.sh + pick_route.py   session 7: the separation layer   -> policy_*.pt (shipped)
# About 70 minutes of this 2-core machine in all (~32 + ~15 + ~10 + ~12 + ~1 min; docs/policy.md).
# The wall gain the tests re-measure (models/policy_gain.json) is recorded by the last pick.
set -euo pipefail
cd "$(dirname "$0")/../.."
keep() {  # keep NAME: the pair in models/ as policy_*_NAME.pt (+ manifests)
    for p in semanticbc decaf; do
        cp "models/policy_$p.pt" "models/policy_${p}_$1.pt"
        cp "models/policy_$p.manifest.json" "models/policy_${p}_$1.manifest.json"
    done
}
bash autonomy/configs/train_shipped.sh
keep session2
bash autonomy/configs/train_route.sh
.venv/bin/python autonomy/configs/pick_route.py --runs runs/route
keep session3
bash autonomy/configs/train_frame.sh
.venv/bin/python autonomy/configs/pick_route.py --runs runs/frame
keep session5
bash autonomy/configs/train_dense.sh
.venv/bin/python autonomy/configs/pick_route.py --runs runs/dense
keep session6
bash autonomy/configs/train_separation.sh
.venv/bin/python autonomy/configs/pick_route.py --runs runs/separation
