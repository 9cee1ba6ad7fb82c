"""Pick the shipped run of each policy among the training seeds of train_route.sh, train_frame.sh, train_dense.sh or train_separation.sh, on validation only.

Each run keeps its best periodic evaluation (validation worlds, seed 10000: wall, cul_de_sac and
dense at N = 8 (train_route.sh) or N = 8 and 16 (train_frame.sh, train_dense.sh), 16 episodes each; score = success - collisions averaged over the scenes). This
script reads every run's log, prints the spread over seeds (per scene, at each run's kept
iterate) and copies the run with the best kept score to models/ (ties: the lower seed). The
test set (policy-eval's seeds) is never looked at here.

    .venv/bin/python autonomy/configs/pick_route.py [--runs runs/frame] [--dry-run]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

EVAL = re.compile(r"\[stage c it (\d+)\] eval (\S+) N=(\d+): success ([\d.]+) collision ([\d.]+)")
KEEP = re.compile(r"\[stage c\] keeping iteration (\d+) \(score (-?[\d.]+)\)")


FALLBACK_NOTE = ("a follower with no decoded broadcast for 3 s (policy-eval: no image in its world's map; "
                 "swarm-agent --fallback) flies this DecAF file: local sensing, its own planner setting")


def read_run(log: Path) -> dict | None:
    text = log.read_text()
    keep = KEEP.findall(text)
    if not keep:
        return None
    it, score = int(keep[-1][0]), float(keep[-1][1])
    scenes = {f"{m[1]} N={m[2]}": {"success": float(m[3]), "collision": float(m[4])}
              for m in EVAL.findall(text) if int(m[0]) == it}
    return {"log": str(log), "kept_iteration": it, "score": score, "scenes": scenes}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", default="runs/frame")
    p.add_argument("--models", default="models")
    p.add_argument("--dry-run", action="store_true")
    a = p.parse_args(argv)
    report = {}
    for name, dest in (("semanticbc", "policy_semanticbc"), ("decaf", "policy_decaf")):
        runs = {}
        for log in sorted(Path(a.runs).glob(f"{name}_s*.log")):
            r = read_run(log)
            if r is not None and (log.with_suffix("") / "policy.pt").exists():
                runs[int(log.stem.split("_s")[-1])] = r
        if not runs:
            print(f"error: no finished {name} runs in {a.runs}", file=sys.stderr)
            return 2
        best = max(sorted(runs), key=lambda s: runs[s]["score"])
        report[name] = {"runs": runs, "picked_seed": best}
        for s in sorted(runs):
            r = runs[s]
            cells = ", ".join(f"{sc} {v['success']:.2f}/{v['collision']:.2f}" for sc, v in sorted(r["scenes"].items()))
            print(f"{name} seed {s}: kept iteration {r['kept_iteration']}, score {r['score']:.3f} ({cells})"
                  f"{'  <- picked' if s == best else ''}")
        if not a.dry_run:
            src = Path(a.runs) / f"{name}_s{best}"
            shutil.copy(src / "policy.pt", Path(a.models) / f"{dest}.pt")
            man = json.loads((src / "policy.manifest.json").read_text())
            man["selection"] = {"rule": "best kept validation score among training seeds (autonomy/configs/pick_route.py)",
                                "validation": "seed 10000 worlds, 16 episodes each: " + ", ".join(sorted(runs[best]["scenes"])),
                                "runs": a.runs,
                                "seeds": {str(k): {kk: v[kk] for kk in ("kept_iteration", "score", "scenes")}
                                          for k, v in runs.items()},
                                "picked_seed": best}
            man["recipe"] = ("bash autonomy/configs/train_all.sh (from nothing: train_shipped.sh, train_route.sh + "
                             "pick_route.py --runs runs/route, train_frame.sh + pick_route.py --runs runs/frame, "
                             "train_dense.sh + pick_route.py --runs runs/dense, train_separation.sh + pick_route.py --runs "
                             "runs/separation); "
                             f"this file: the pick over {a.runs}")
            if name == "semanticbc":  # its followers fly DecAF while they have no fresh broadcast
                man["fallback_policy"] = "policy_decaf.pt"
                man["fallback_note"] = FALLBACK_NOTE
            (Path(a.models) / f"{dest}.manifest.json").write_text(json.dumps(man, indent=1) + "\n")
    if not a.dry_run:
        (Path(a.runs) / "selection.json").write_text(json.dumps(report, indent=1))
        # the figure the tests re-measure (tests/test_shipped_policies.py): the picked pair on
        # the wall scene, a seeded set of its own
        import torch

        from autonomy.policy.evaluate import GAIN_SET, record_gain
        torch.set_num_threads(1)
        gain = record_gain(a.models, "python autonomy/configs/pick_route.py")
        print(f"wall gain (seeded set {GAIN_SET}): {gain['informed_success']:.3f} vs {gain['baseline_success']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
