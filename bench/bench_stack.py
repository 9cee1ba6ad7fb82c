"""Full-stack benchmarks (issue: the flying system). Prints figures; asserts nothing.

1. Lockstep, N = 8, perception and policy in the loop: simulated seconds per wall second
   while the whole swarm is airborne (target >= 5x).
2. Real time, N = 16: missed control steps (target <= 2 %). Every control step that did not
   happen on time counts as missed: late, skipped or merged (see :func:`classify_control_steps`);
   per UAV and for the swarm, with the lateness distribution.
3. Agent memory (max RSS, target <= 400 MB each) and image capture -> map update latency
   (median, target <= 100 ms).

    .venv/bin/python bench/bench_stack.py [--n-lockstep 8] [--n-realtime 16] [--seconds 20]
                                          [--only realtime] [--base-port 17760] [--run-dir DIR]

``--run-dir`` re-reads a finished run's folder (truth.jsonl, agents/, summary.json) instead of
flying one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONTROL_HZ = 10.0
"""The agent runs one control step per LOCAL_POSITION_NED, which it asks for at 10 Hz
(autonomy.flight.autopilot.WANTED_STREAMS; sitl's --telemetry-hz default is the same)."""
LATENESS_BINS_MS = (0.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
"""Edges of the 'late by' histogram: how far past its deadline a late step's setpoint arrived."""


def classify_control_steps(expected: int, latencies_s, period_s: float) -> dict:
    """One UAV's control steps over a window, every step that did not happen on time missed.

    ``expected``: control steps due in the window (its duration x the control rate).
    ``latencies_s``: for each step that ran, telemetry sent -> the setpoint answering it received
    (as the simulator saw them; NaN for a step known to have run, latency unknown).
    A step is **on time** if its setpoint arrived within one control period (``period_s``) of
    its telemetry, i.e. before the next step's telemetry; **late** if it arrived after that
    (``late_by_s`` = latency - period); **skipped** if it never ran: the agent merged it into a
    later step (it read two telemetry messages and acted on the newer), never got to it, or
    its telemetry was never sent (a simulator falling behind). Missed = late + skipped.
    """
    lat = np.asarray(list(latencies_s), float).reshape(-1)
    known = lat[np.isfinite(lat)]
    ran = int(len(lat))
    on_time = int((known <= period_s).sum())
    late = int((known > period_s).sum())
    skipped = max(int(expected) - ran, 0)
    missed = late + skipped
    due = max(int(expected), ran)
    return {"expected": int(expected), "ran": ran, "on_time": on_time, "late": late, "skipped": skipped,
            "unknown": ran - on_time - late, "missed": missed, "missed_fraction": missed / due if due else 0.0,
            "latency_s": known, "late_by_s": known[known > period_s] - period_s}


def summarise_control_steps(per_uav: list[dict]) -> dict:
    """Swarm figures from :func:`classify_control_steps` rows: worst and mean missed fraction,
    latency percentiles of the steps that ran, and a histogram of every expected step: on time,
    late by (bins of :data:`LATENESS_BINS_MS`), skipped."""
    if not per_uav:
        return {}
    lat = np.concatenate([r["latency_s"] for r in per_uav]) * 1e3
    late_by = np.concatenate([r["late_by_s"] for r in per_uav]) * 1e3
    q = (lambda p: round(float(np.percentile(lat, p)), 1) if len(lat) else None)
    hist = {"on time": sum(r["on_time"] for r in per_uav)}
    edges = list(LATENESS_BINS_MS) + [math.inf]
    for lo, hi in zip(edges[:-1], edges[1:]):
        hist[f"late {lo:g}-{hi:g} ms" if math.isfinite(hi) else f"late >{lo:g} ms"] = int(((late_by > lo) & (late_by <= hi)).sum())
    hist["skipped"] = sum(r["skipped"] for r in per_uav)
    hist["ran, latency unknown"] = sum(r["unknown"] for r in per_uav)
    frac = [r["missed_fraction"] for r in per_uav]
    return {"expected": sum(r["expected"] for r in per_uav), "ran": sum(r["ran"] for r in per_uav),
            "missed": sum(r["missed"] for r in per_uav),
            "missed_fraction_worst": max(frac), "missed_fraction_mean": float(np.mean(frac)),
            "worst_uav": int(np.argmax(frac)), "latency_ms": {"p50": q(50), "p90": q(90), "p99": q(99),
                                                              "max": round(float(lat.max()), 1) if len(lat) else None},
            "histogram": hist}


def _rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "truth.jsonl").read_text().splitlines() if x.strip()]


def mission_window(rows: list[dict], altitude_m: float, end_s: float | None = None) -> tuple[float, float] | None:
    """(start, end) simulated s: from the first truth row with every UAV at altitude (the
    launcher's mission start) to ``end_s`` (the launcher's t_sim at its end; the agents were
    alive up to it) or the last row."""
    start = next((r["t_s"] for r in rows if all(p[2] < -(altitude_m - 0.5) for p in r["pos_ned_m"])), None)
    if start is None:
        return None
    end = min(rows[-1]["t_s"], end_s) if end_s else rows[-1]["t_s"]
    return (start, end) if end > start else None


def control_steps_of_run(run: Path, n: int, *, altitude_m: float, end_s: float | None = None,
                         period_s: float = 1.0 / CONTROL_HZ) -> tuple[list[dict], dict]:
    """Per-UAV :func:`classify_control_steps` over the mission window of a launcher run folder.

    The evidence is the simulator's: its truth log lists each control step it resolved
    (``control``: vehicle, the telemetry's t_s, latency ms or None if never answered). Without
    it (an older sitl) the agents' own step records count the steps that ran (latency unknown).
    The window's last period is left out: its setpoints may still have been on the way."""
    rows = _rows(run)
    win = mission_window(rows, altitude_m, end_s)
    info = {"window_s": None, "evidence": None}
    if win is None:
        return [], info
    t0, t1 = win[0], win[1] - period_s
    info["window_s"] = (round(t0, 2), round(t1, 2))
    expected = int(round((t1 - t0) / period_s))
    if any("control" in r for r in rows):
        info["evidence"] = "sitl"
        lat: list[list[float]] = [[] for _ in range(n)]
        for r in rows:
            for i, t_s, lat_ms, _waited in r.get("control", ()):
                if lat_ms is not None and t0 <= t_s < t1 and 0 <= i < n:
                    lat[i].append(lat_ms * 1e-3)
        per = [classify_control_steps(expected, lat[i], period_s) for i in range(n)]
    else:
        info["evidence"] = "agent logs"
        per = []
        for i in range(n):
            f = run / "agents" / f"agent_{i}.jsonl"
            ts = set()
            for line in (f.read_text().splitlines() if f.exists() else []):
                rec = json.loads(line)
                if "step_ms" in rec and t0 <= rec["t_s"] < t1:
                    ts.add(rec["t_s"])
            per.append(classify_control_steps(expected, [math.nan] * len(ts), period_s))
    # what the agents logged, beside it: steps they ran and steps whose own processing overran
    agent_ran = []
    for i in range(n):
        f = run / "agents" / f"agent_{i}.jsonl"
        recs = [json.loads(x) for x in (f.read_text().splitlines() if f.exists() else []) if '"step_ms"' in x]
        agent_ran.append(sum(1 for r in recs if t0 <= r["t_s"] < t1))
    info["agent_steps_logged"] = agent_ran
    return per, info


def _airborne_rate(run: Path) -> tuple[float, float, float]:
    rows = _rows(run)
    air = [r for r in rows if all(p[2] < -0.5 for p in r["pos_ned_m"])]
    if len(air) < 2:
        return 0.0, 0.0, 0.0
    t_sim = air[-1]["t_s"] - air[0]["t_s"]
    wall = air[-1]["wall_s"] - air[0]["wall_s"]
    return t_sim, wall, t_sim / max(wall, 1e-9)


def run_once(n: int, clock: str, seconds: float, scheme: str, base_port: int | None = None,
             agents_per_process: int = 0) -> dict:
    from autonomy.flight.launcher import LaunchConfig, launch
    from tests.mav_client import free_port_block
    out = Path(tempfile.mkdtemp(prefix=f"bench-stack-{clock}-"))
    cfg = LaunchConfig(n_uavs=n, scenario="sparse", seed=1, scheme=scheme, clock=clock, timeout_s=seconds,
                       base_port=base_port or free_port_block(n), out_dir=str(out), rerun=False,
                       agents_per_process=agents_per_process)
    s = launch(cfg, progress=False)
    t_sim, wall, rate = _airborne_rate(out)
    s.update({"airborne_sim_s": round(t_sim, 2), "airborne_wall_s": round(wall, 2), "airborne_rate": round(rate, 2)})
    return s


def print_control_steps(run: Path, n: int, end_s: float | None) -> dict:
    from sitl.world import scenario_by_name
    per, info = control_steps_of_run(run, n, altitude_m=scenario_by_name("sparse").altitude_m, end_s=end_s)
    if not per:
        print("control steps: no mission window (the swarm never got to altitude)")
        return {}
    s = summarise_control_steps(per)
    w = info["window_s"]
    print(f"control steps over the mission ({w[0]}..{w[1]} s simulated, {CONTROL_HZ:g} Hz, evidence: {info['evidence']}): "
          f"{s['ran']} ran of {s['expected']} expected; missed {s['missed']} "
          f"({100 * s['missed'] / max(s['expected'], 1):.2f} %): worst UAV {s['worst_uav']} "
          f"{100 * s['missed_fraction_worst']:.2f} %, mean {100 * s['missed_fraction_mean']:.2f} %")
    lat = s["latency_ms"]
    print(f"telemetry -> setpoint latency of the steps that ran: p50 {lat['p50']} ms, p90 {lat['p90']} ms, "
          f"p99 {lat['p99']} ms, max {lat['max']} ms")
    print("histogram: " + ", ".join(f"{k} {v}" for k, v in s["histogram"].items()))
    print("per UAV (on time/late/skipped of expected): " + "  ".join(
        f"{i}:{r['on_time']}/{r['late']}/{r['skipped']}" for i, r in enumerate(per)))
    print(f"agent-logged steps in the window per UAV: {info['agent_steps_logged']}")
    return s


def _cpu_line(s: dict) -> str:
    """The agent processes' CPU per UAV and control step, three ways: the whole process (start-up,
    take-off and assembly included) over the steps; the processes' CPU from their first control
    step to their last (radio, MAVLink, perception, the steps) over the steps; the control
    step's own (its share of the host's batched pass), median over UAVs of each UAV's median."""
    cpu, steps = s.get("agent_cpu_s_total"), s.get("agent_steps")
    if not cpu or not steps:
        return "agent CPU: not reported"
    fly, own = s.get("agent_cpu_ms_per_step_flying"), s.get("step_cpu_ms_median")
    return (f"agent CPU {cpu:.1f} s over {steps} control steps: {1000.0 * cpu / steps:.2f} ms per UAV and step "
            f"(whole process); flying {'-' if fly is None else f'{fly:.2f}'} ms per UAV-step (all the "
            f"processes' work between their first and last step); the control step itself "
            f"{'-' if own is None else f'{own:.2f}'} ms CPU per UAV-step median")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-lockstep", type=int, default=8)
    ap.add_argument("--n-realtime", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of flight per run")
    ap.add_argument("--only", choices=("lockstep", "realtime"), help="run one of the two")
    ap.add_argument("--base-port", type=int, default=None, help="first sitl UDP port (default: a free block)")
    ap.add_argument("--run-dir", default="", help="only re-read this finished real-time run folder")
    ap.add_argument("--quick", action="store_true", help="smoke run: 4 UAVs, 3 simulated s each")
    ap.add_argument("--agents-per-process", type=int, default=0, metavar="K",
                    help="UAVs per agent process (swarm-launch's flag; 0: the launcher's default for N)")
    a = ap.parse_args()
    if a.quick:
        a.n_lockstep, a.n_realtime, a.seconds = 4, 4, 3.0
    if a.run_dir:
        run = Path(a.run_dir)
        summ = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
        print_control_steps(run, summ.get("n_uavs", a.n_realtime), summ.get("t_sim_s"))
        return
    if a.only != "realtime":
        print(f"== 1. lockstep, N = {a.n_lockstep}, semantic scheme, perception + policy in the loop, "
              f"UAVs per process: {a.agents_per_process or 'default'} ==")
        s = run_once(a.n_lockstep, "lockstep", a.seconds, "semantic", a.base_port, a.agents_per_process)
        print(f"{s['airborne_sim_s']} simulated s in {s['airborne_wall_s']} wall s while airborne: "
              f"{s['airborne_rate']} x real time (result {s['result']}, collisions {s['collisions']})")
        print(f"agent step median {s['step_ms_median']} ms, capture->map median {s['capture_to_map_ms_median']} ms, "
              f"max agent RSS {s['agent_max_rss_mb']:.0f} MB")
        print(f"{s['agent_processes']} agent processes x {s['agents_per_process']} UAVs; " + _cpu_line(s))
    if a.only != "lockstep":
        print(f"== 2. real time, N = {a.n_realtime}, semantic scheme ==")
        r = run_once(a.n_realtime, "realtime", a.seconds, "semantic", a.base_port, a.agents_per_process)
        print(f"run folder {r['run_dir']} (result {r['result']}); agents' own count: {r['deadline_misses']} of "
              f"{r['agent_steps']} steps took over 100 ms to process; step median {r['step_ms_median']} ms; "
              f"capture->map median {r['capture_to_map_ms_median']} ms; max agent RSS {r['agent_max_rss_mb']:.0f} MB")
        print(f"{r['agent_processes']} agent processes x {r['agents_per_process']} UAVs; " + _cpu_line(r))
        print_control_steps(Path(r["run_dir"]), a.n_realtime, r.get("t_sim_s"))


if __name__ == "__main__":
    main()
