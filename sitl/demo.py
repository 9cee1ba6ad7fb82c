"""Scripted flight of a swarm: the simulator plus one scripted controller process per vehicle.

Starts ``sitl`` (lockstep by default), one ``sitl.scripted`` process per vehicle flying the
same box relative to its own start (so the swarm keeps its spacing), waits for all to land,
stops everything (also on Ctrl-C or when a child dies) and prints a summary.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["main"]


def _start_sim(args, summary_path: Path, truth_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sitl", "-n", str(args.vehicles), "--scenario", args.scenario, "--seed",
           str(args.seed), "--flavour", args.flavour, "--base-port", str(args.base_port), "--clock", args.clock,
           "--summary", str(summary_path), "--truth-log", str(truth_path), "--quiet", "--camera-hz", "0",
           "--estimator-delay", "1"]  # a short estimator start-up: the controllers wait for it
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if "ready" in line:
            return p
        if not line and p.poll() is not None:
            break
    p.kill()
    raise RuntimeError("sitl did not start: " + (p.stdout.read() if p.stdout else ""))


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run(args) -> dict:
    out_dir = Path(args.out or tempfile.mkdtemp(prefix="sitl-demo-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    summary_path, truth_path = out_dir / "sitl_summary.json", out_dir / "truth.jsonl"
    sim = _start_sim(args, summary_path, truth_path)
    procs = [sim]
    t0 = time.monotonic()
    try:
        ctl = []
        for i in range(args.vehicles):
            log = open(out_dir / f"controller_{i + 1}.log", "w")
            ctl.append(subprocess.Popen([sys.executable, "-m", "sitl.scripted", "--port", str(args.base_port + i),
                                         "--sysid", str(i + 1), "--flavour", args.flavour, "--alt", str(args.alt),
                                         "--waypoints", args.waypoints, "--timeout", str(args.timeout)],
                                        stdout=log, stderr=subprocess.STDOUT))
        procs += ctl
        failed = []
        while any(p.poll() is None for p in ctl):
            if sim.poll() is not None:
                raise RuntimeError(f"sitl exited early with code {sim.returncode}")
            time.sleep(0.1)
        failed = [i + 1 for i, p in enumerate(ctl) if p.returncode != 0]
    finally:
        _stop(procs)
    wall = time.monotonic() - t0
    sim_summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    summary = {
        "vehicles": args.vehicles, "flavour": args.flavour, "scenario": args.scenario, "clock": args.clock,
        "controllers_failed": failed,
        "t_sim_s": round(sim_summary.get("t_sim_s", 0.0), 2), "wall_s": round(wall, 2),
        "sim_s_per_wall_s": round(sim_summary.get("t_sim_s", 0.0) / wall, 2),
        "collisions": sum(sim_summary.get(k, 0) for k in ("collisions_obstacle", "collisions_uav", "collisions_bounds")),
        "min_separation_m": (None if sim_summary.get("min_separation_m") is None
                             else round(sim_summary["min_separation_m"], 3)),
        "lockstep_stalls": sim_summary.get("lockstep_stalls"),
        "bad_datagrams": sim_summary.get("bad_datagrams"),
        "run_dir": str(out_dir),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sitl-demo", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("-n", "--vehicles", type=int, default=4)
    ap.add_argument("--scenario", default="sparse")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--base-port", type=int, default=15760)
    ap.add_argument("--alt", type=float, default=3.0)
    ap.add_argument("--waypoints", default="2,0;2,2;0,2;0,0", help="box relative to each start, metres")
    ap.add_argument("--timeout", type=float, default=120.0, help="wall seconds per controller")
    ap.add_argument("--out", default="", help="run folder (default: a new temporary folder)")
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        summary = run(a)
    except KeyboardInterrupt:
        print("sitl-demo: interrupted, children stopped", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"sitl-demo: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=2))
    return 0 if not summary["controllers_failed"] else 1


if __name__ == "__main__":
    sys.exit(main())
