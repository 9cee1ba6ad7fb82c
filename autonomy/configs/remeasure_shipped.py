"""Re-measure what the shipped policy manifests and models/policy_gain.json record, after a change
to the environment's knowledge model (not to the networks): the quality-check set each manifest's
floors refer to, and the wall gain the tests re-check. Weights and their sha256 are untouched.

    .venv/bin/python autonomy/configs/remeasure_shipped.py
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from autonomy.evaluate_policy import GAIN_SET, QUALITY_SET, measure_gain, quality_check
from autonomy.policy import FormationPolicy

MODELS = Path(__file__).resolve().parents[2] / "models"


def main() -> int:
    torch.set_num_threads(1)
    for name in ("policy_semanticbc", "policy_decaf"):
        pol = FormationPolicy.load(MODELS / f"{name}.pt")
        q = quality_check(pol)
        path = MODELS / f"{name}.manifest.json"
        man = json.loads(path.read_text())
        man["metrics"]["quality_check"] = {"set": QUALITY_SET, "success_rate": q["success_rate"],
                                           "collision_rate": q["collision_rate"],
                                           "success_floor": round(max(0.0, q["success_rate"] - 0.1), 3),
                                           "collision_ceiling": round(min(1.0, q["collision_rate"] + 0.05), 3),
                                           "remeasured_by": "autonomy/configs/remeasure_shipped.py"}
        path.write_text(json.dumps(man, indent=1) + "\n")
        print(name, "quality check", q["success_rate"], q["collision_rate"])
    gain = measure_gain(FormationPolicy.load(MODELS / "policy_semanticbc.pt"), FormationPolicy.load(MODELS / "policy_decaf.pt"),
                        **GAIN_SET)
    gain["command"] = "python autonomy/configs/pick_route.py (then autonomy/configs/remeasure_shipped.py)"
    (MODELS / "policy_gain.json").write_text(json.dumps(gain, indent=1) + "\n")
    print("wall gain", gain["informed_success"], gain["baseline_success"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
