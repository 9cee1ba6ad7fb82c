#!/usr/bin/env bash
# Issue 11's evaluation of the shipped pair (docs/policy.md), on policy-eval's test seeds only.
# Jobs side by side: N = 8 (EPISODES per row), N = 16 (EPISODES16 per row), N = 4 and 12
# (EPISODES_4_12 per row), and with SWEEP=1 the SNR sweep of SemanticBC-DecAF (PPO codec, MSE
# codec, digital baseline; AWGN and Rayleigh) beside DecAF on the wall scene, with the planner
# ablation. 200 episodes per row, as the issue asks (session 5: about 40 minutes of the 2-core
# machine for the three jobs; see docs/policy.md).
set -euo pipefail
cd "$(dirname "$0")/../.."
EPISODES=${EPISODES:-200}
EPISODES16=${EPISODES16:-200}
EPISODES_4_12=${EPISODES_4_12:-200}
SWEEP=${SWEEP:-0}
SWEEP_EPISODES=${SWEEP_EPISODES:-100}
PAIR="models/policy_semanticbc.pt models/policy_decaf.pt"
SCENES="wall cul_de_sac lane dense sparse"
mkdir -p docs/eval_policy/n8 docs/eval_policy/n16 docs/eval_policy/n4_12
.venv/bin/policy-eval $PAIR --episodes "$EPISODES" --n-uavs 8 --scenes $SCENES --out docs/eval_policy/n8 \
    > docs/eval_policy/n8/log.txt 2>&1 &
.venv/bin/policy-eval $PAIR --episodes "$EPISODES16" --n-uavs 16 --scenes $SCENES --out docs/eval_policy/n16 \
    > docs/eval_policy/n16/log.txt 2>&1 &
.venv/bin/policy-eval $PAIR --episodes "$EPISODES_4_12" --n-uavs 4 12 --scenes $SCENES --out docs/eval_policy/n4_12 \
    > docs/eval_policy/n4_12/log.txt 2>&1 &
if [ "$SWEEP" = 1 ]; then
    mkdir -p docs/eval_policy/sweep
    .venv/bin/policy-eval $PAIR --episodes "$SWEEP_EPISODES" --n-uavs 8 --scenes wall --sweep \
        --sweep-episodes "$SWEEP_EPISODES" --planner-ablation --out docs/eval_policy/sweep \
        > docs/eval_policy/sweep/log.txt 2>&1 &
    # the same sweep on the dense scene, where the map's recall shows (the wall saturates at 100 %)
    mkdir -p docs/eval_policy/sweep_dense
    .venv/bin/policy-eval $PAIR --episodes "$SWEEP_EPISODES" --n-uavs 8 --scenes dense --sweep --sweep-scenes dense \
        --sweep-episodes "$SWEEP_EPISODES" --out docs/eval_policy/sweep_dense > docs/eval_policy/sweep_dense/log.txt 2>&1 &
fi
wait
# one table and one set of plots over N = 4, 8, 12, 16 (success, collisions, time vs N per scene)
.venv/bin/python - <<'PY'
import json
from pathlib import Path
from autonomy.policy.evaluate import _plots, _table
rows = [r for d in ("n4_12", "n8", "n16") for r in json.loads(Path(f"docs/eval_policy/{d}/policy_eval.json").read_text())]
rows.sort(key=lambda r: (r["policy"], r["scenario"], r["n_uavs"]))
out = Path("docs/eval_policy/all")
out.mkdir(parents=True, exist_ok=True)
(out / "policy_eval.json").write_text(json.dumps(rows, indent=1))
(out / "policy_eval.md").write_text(_table(rows))
_plots(rows, out / "img")
PY
