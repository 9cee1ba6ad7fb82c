"""Flights in SITL over a matrix of cells: scheme x scene x shield x flavour x seed, one table.

Each cell is a real `swarm-launch` run (sitl + shim + one agent per UAV, lockstep, no Rerun).
A mission with any contact counts as reached-with-contacts, not as a success. Prints a
Markdown table per (scheme, scene, shield, flavour) and writes every summary to --out.

    .venv/bin/python bench/flight_matrix.py --scenes dense wall --seeds 0 1 2 --n 8
    .venv/bin/python bench/flight_matrix.py --quick        # one tiny cell: it runs and prints
    .venv/bin/python bench/flight_matrix.py --combine runs/a/matrix.json runs/b/matrix.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from autonomy.policy.evaluate import wilson_interval as wilson


def table(rows: list[dict]) -> str:
    """One Markdown row per (scheme, scene, shield, flavour): flights, successes with their
    Wilson interval, missions that reached the target with a contact, flights with any contact."""
    lines = ["| scheme | scene | shield | flavour | flights | success (95 % CI) | reached with contacts | "
             "contact flights | mean time of successes (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for key in sorted({(r["scheme"], r["scene"], r["shield"], r["flavour"]) for r in rows}):
        rs = [r for r in rows if (r["scheme"], r["scene"], r["shield"], r["flavour"]) == key]
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        times = [r["time_s"] for r in rs if r["success"] and r["time_s"] is not None]
        lines.append(f"| {' | '.join(key)} | {len(rs)} | {k}/{len(rs)} ({100 * lo:.0f}-{100 * hi:.0f} %) | "
                     f"{sum(r['reached'] and not r['success'] for r in rs)} | {sum((r['contacts'] or 0) > 0 for r in rs)} | "
                     f"{np.mean(times) if times else float('nan'):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--scenes", nargs="+", default=["dense", "wall"])
    p.add_argument("--schemes", nargs="+", default=["semantic", "none"])
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    p.add_argument("--flavours", nargs="+", default=["ardupilot"])
    p.add_argument("--firmware", choices=("none", "ardupilot", "px4"), default="none",
                   help="fly real firmware (swarm-launch --firmware; real time, ~40 s of EKF boot per flight): "
                        "the flavour column then reads e.g. ardupilot-firmware")
    p.add_argument("--shield", nargs="+", choices=("on", "off"), default=["on", "off"])
    p.add_argument("--timeout", type=float, default=90.0, help="simulated seconds per mission")
    p.add_argument("--out", default="runs/flight_matrix")
    p.add_argument("--quick", action="store_true", help="one N = 4 sparse flight, 30 s")
    p.add_argument("--combine", nargs="+", metavar="MATRIX_JSON",
                   help="fly nothing: print one table over these earlier runs' matrix.json files")
    a = p.parse_args(argv)
    if a.combine:
        rows = []
        for f in a.combine:
            try:
                rows += json.loads(Path(f).read_text())
            except (OSError, ValueError) as e:
                p.error(f"{f}: {e}")
        print(table(rows))
        return 0
    if a.quick:
        a.n, a.scenes, a.schemes, a.seeds, a.flavours, a.shield, a.timeout = 4, ["sparse"], ["semantic"], [0], ["ardupilot"], ["on"], 30.0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    cells = list(itertools.product(a.schemes, a.scenes, a.shield, a.flavours, a.seeds))
    t0 = time.monotonic()
    for k, (scheme, scene, shield, flavour, seed) in enumerate(cells):
        name = f"{scheme}_{scene}_shield{shield}_{a.firmware + '-fw' if a.firmware != 'none' else flavour}_s{seed}"
        cmd = [sys.executable, "-m", "autonomy.flight.launcher", "-n", str(a.n), "--scenario", scene, "--seed", str(seed),
               "--scheme", scheme, "--flavour", flavour, "--timeout", str(a.timeout), "--no-rerun",
               "--out", str(out / name)] + (["--no-shield"] if shield == "off" else []) \
            + (["--firmware", a.firmware] if a.firmware != "none" else [])
        r = subprocess.run(cmd, capture_output=True, text=True)
        (out / name).mkdir(parents=True, exist_ok=True)
        (out / name / "launcher.out").write_text(r.stdout + r.stderr)  # why a cell had no summary
        f = out / name / "summary.json"
        s = json.loads(f.read_text()) if f.exists() else {"result": f"no summary (exit {r.returncode})"}
        row = {"scheme": scheme, "scene": scene, "shield": shield,
               "flavour": f"{a.firmware}-firmware" if a.firmware != "none" else flavour, "seed": seed,
               "exit": r.returncode, "result": s.get("result"), "success": bool(s.get("success")),
               "reached": bool(s.get("reached_target")), "contacts": s.get("collisions"),
               "time_s": s.get("time_to_target_s"), "min_sep_m": s.get("min_separation_m"),
               "map_recall_min": s.get("map_recall_min"), "shield_steps": s.get("shield_steps")}
        rows.append(row)
        print(f"[{k + 1}/{len(cells)} {time.monotonic() - t0:5.0f} s] {name}: {row['result']} exit {row['exit']} "
              f"contacts {row['contacts']} time {row['time_s']} recall {row['map_recall_min']}", flush=True)
    (out / "matrix.json").write_text(json.dumps(rows, indent=1))
    print("\n" + table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
