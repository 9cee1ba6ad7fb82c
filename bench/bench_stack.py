"""Full-stack benchmarks (issue: the flying system). Prints figures; asserts nothing.

1. Lockstep, N = 8, perception and policy in the loop: simulated seconds per wall second
   while the whole swarm is airborne (target >= 5x).
2. Real time, N = 16: missed 100 ms policy deadlines (target <= 2 %).
3. Agent memory (max RSS, target <= 400 MB each) and image capture -> map update latency
   (median, target <= 100 ms).

    .venv/bin/python bench/bench_stack.py [--n-lockstep 8] [--n-realtime 16] [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from autonomy.flight.launcher import LaunchConfig, launch  # noqa: E402
from tests.mav_client import free_port_block  # noqa: E402


def _airborne_rate(run: Path) -> tuple[float, float, float]:
    rows = [json.loads(x) for x in (run / "truth.jsonl").read_text().splitlines() if x.strip()]
    air = [r for r in rows if all(p[2] < -0.5 for p in r["pos_ned_m"])]
    if len(air) < 2:
        return 0.0, 0.0, 0.0
    t_sim = air[-1]["t_s"] - air[0]["t_s"]
    wall = air[-1]["wall_s"] - air[0]["wall_s"]
    return t_sim, wall, t_sim / max(wall, 1e-9)


def run_once(n: int, clock: str, seconds: float, scheme: str) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"bench-stack-{clock}-"))
    cfg = LaunchConfig(n_uavs=n, scenario="sparse", seed=1, scheme=scheme, clock=clock, timeout_s=seconds,
                       base_port=free_port_block(n), out_dir=str(out), rerun=False)
    s = launch(cfg, progress=False)
    t_sim, wall, rate = _airborne_rate(out)
    s.update({"airborne_sim_s": round(t_sim, 2), "airborne_wall_s": round(wall, 2), "airborne_rate": round(rate, 2)})
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-lockstep", type=int, default=8)
    ap.add_argument("--n-realtime", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of flight per run")
    ap.add_argument("--quick", action="store_true", help="smoke run: 4 UAVs, 3 simulated s each")
    a = ap.parse_args()
    if a.quick:
        a.n_lockstep, a.n_realtime, a.seconds = 4, 4, 3.0
    print(f"== 1. lockstep, N = {a.n_lockstep}, semantic scheme, perception + policy in the loop ==")
    s = run_once(a.n_lockstep, "lockstep", a.seconds, "semantic")
    print(f"{s['airborne_sim_s']} simulated s in {s['airborne_wall_s']} wall s while airborne: "
          f"{s['airborne_rate']} x real time (result {s['result']}, collisions {s['collisions']})")
    print(f"agent step median {s['step_ms_median']} ms, capture->map median {s['capture_to_map_ms_median']} ms, "
          f"max agent RSS {s['agent_max_rss_mb']:.0f} MB")
    print(f"== 2. real time, N = {a.n_realtime}, semantic scheme ==")
    r = run_once(a.n_realtime, "realtime", a.seconds, "semantic")
    pct = 100.0 * r["deadline_misses"] / max(r["agent_steps"], 1)
    print(f"missed 100 ms deadlines: {r['deadline_misses']} of {r['agent_steps']} steps ({pct:.2f} %); "
          f"step median {r['step_ms_median']} ms; capture->map median {r['capture_to_map_ms_median']} ms; "
          f"max agent RSS {r['agent_max_rss_mb']:.0f} MB")
    steps_expected = a.n_realtime * r["airborne_sim_s"] * 10
    print(f"control steps taken {r['agent_steps']} vs ~{steps_expected:.0f} expected at 10 Hz while airborne "
          "(fewer means telemetry or steps were skipped)")


if __name__ == "__main__":
    main()
