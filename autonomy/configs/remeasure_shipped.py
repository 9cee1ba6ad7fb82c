"""Re-measure what the shipped policy manifests and models/policy_gain.json record, after a change
to the environment's knowledge model (not to the networks): the quality-check set each manifest's
floors refer to, and the wall gain the tests re-check. Weights and their sha256 are untouched.

    .venv/bin/python autonomy/configs/remeasure_shipped.py
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from autonomy.policy.evaluate import quality_record, record_gain
from autonomy.policy.model import FormationPolicy

MODELS = Path(__file__).resolve().parents[2] / "models"


def main() -> int:
    torch.set_num_threads(1)
    for name in ("policy_semanticbc", "policy_decaf"):
        pol = FormationPolicy.load(MODELS / f"{name}.pt")
        path = MODELS / f"{name}.manifest.json"
        man = json.loads(path.read_text())
        man["metrics"]["quality_check"] = {**quality_record(pol), "remeasured_by": "autonomy/configs/remeasure_shipped.py"}
        path.write_text(json.dumps(man, indent=1) + "\n")
        q = man["metrics"]["quality_check"]
        print(name, "quality check", q["success_rate"], q["collision_rate"])
    gain = record_gain(MODELS, "python autonomy/configs/pick_route.py (then autonomy/configs/remeasure_shipped.py)")
    print("wall gain", gain["informed_success"], gain["baseline_success"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
