"""Real-time soak of a signed swarm: sitl + shim + N agents for ``--duration`` wall seconds.

Prints and writes (``--out``/soak.jsonl, one record per sample) the memory of every process
over time, and at the end: RSS growth after warm-up per process kind, the simulator's late
ticks, frames the signed links refused, and genuine frames lost on the autopilot links
(MAVLink sequence gaps, both directions: sitl -> agent counted by pymavlink in each agent,
agent -> sitl counted by the simulator per companion). The issue's target is a 1 h soak of
16 UAVs (``--duration 3600``) with RSS growth <= 5 % after warm-up and 0 genuine frames lost.

    .venv/bin/python bench/soak.py --duration 3600 -n 16
    .venv/bin/python bench/soak.py --duration 300 -n 16 --out runs/soak5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from autonomy.flight.config import resolve_model_path  # noqa: E402
from autonomy.flight.children import Children as _Children  # noqa: E402
from comms.radio.signing import new_key  # noqa: E402
from sitl.world import generate_worlds, scenario_by_name  # noqa: E402


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench/soak.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="wall seconds of flight (after start-up)")
    ap.add_argument("-n", "--uavs", type=int, default=16)
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--scenario", default="sparse")
    ap.add_argument("--scheme", choices=("semantic", "none"), default="semantic")
    ap.add_argument("--sample", type=float, default=10.0, help="seconds between memory samples")
    ap.add_argument("--warmup", type=float, default=-1.0,
                    help="seconds after start-up before the RSS baseline (default: 10 %% of --duration, >= 60 s)")
    ap.add_argument("--startup-timeout", type=float, default=900.0, help="wall seconds for the swarm to take off")
    ap.add_argument("--base-port", type=int, default=18760)
    ap.add_argument("--out", default="runs/soak", help="folder for logs and soak.jsonl")
    a = ap.parse_args(argv)
    if not (a.duration > 0 and a.sample > 0 and 4 <= a.uavs <= 16):
        ap.error("need --duration > 0, --sample > 0 and 4 <= -n <= 16")
    warmup = a.warmup if a.warmup >= 0 else max(60.0, 0.1 * a.duration)
    out = Path(a.out)
    for sub in ("logs", "agents"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for stale in [out / "sitl_summary.json", out / "soak.jsonl", *(out / "agents").glob("*.jsonl")]:
        stale.unlink(missing_ok=True)  # a reused --out folder must not mix two runs
    key = new_key()  # in memory and in the children's pipes only
    py = sys.executable
    scen = scenario_by_name(a.scenario)
    world = generate_worlds(scen, 1, np.random.default_rng(0), n_uavs=a.uavs)
    kids = _Children(out / "logs")
    policy = resolve_model_path("models/policy_decaf.pt" if a.scheme == "none" else "models/policy_semanticbc.pt")
    first = kids.start("shim", [py, "-m", "comms.radio.shim", "--port", "0", "--n-uavs", str(a.uavs), "--set",
                                "stats_interval_s=0"], capture_first_line=True, key=key)
    shim_addr = first.strip().rsplit(" ", 1)[-1]
    sim_args = [py, "-m", "sitl", "-n", str(a.uavs), "--scenario", a.scenario, "--flavour", a.flavour, "--clock",
                "realtime", "--base-port", str(a.base_port), "--summary", str(out / "sitl_summary.json"), "--quiet"]
    if a.flavour == "ardupilot":
        sim_args.append("--sysid-enforce")
    kids.start("sitl", sim_args, capture_first_line=True, key=key)
    time.sleep(0.3)
    for i in range(a.uavs):
        kids.start(f"agent{i}", [
            py, "-m", "autonomy.flight.agent", "--role", "leader" if i == 0 else "follower", "--uav", str(i),
            "--n-uavs", str(a.uavs), "--autopilot", f"udpout:127.0.0.1:{a.base_port + i}", "--radio", shim_addr,
            "--scheme", a.scheme, "--target", "%g,%g" % tuple(world.target_ne_m[0]), "--altitude", str(scen.altitude_m),
            "--policy", policy, "--log-dir", str(out / "agents"),
            "--geofence=%g,%g,%g,%g" % (*scen.arena_north_m, *scen.arena_east_m)], key=key)
    # the measured period starts once the whole swarm flies the policy (16 agents loading torch
    # on a busy 2-core machine take minutes to start)
    t_start = time.monotonic()
    while time.monotonic() - t_start < a.startup_timeout:
        flying = sum("swarm assembled" in kids.tail(f"agent{i}", 400) for i in range(a.uavs))
        if flying == a.uavs or kids.dead():
            break
        time.sleep(2.0)
    startup_s = time.monotonic() - t_start
    print(f"soak: {flying} of {a.uavs} agents flying after {startup_s:.0f} s of start-up", flush=True)
    t0 = time.monotonic()
    samples = []
    log = open(out / "soak.jsonl", "w")
    died = []
    try:
        next_sample = t0
        while time.monotonic() - t0 < a.duration:
            dead = [(n, c) for n, c in kids.dead() if n not in {d[0] for d in died}]
            for n, c in dead:
                died.append((n, c))
                print(f"soak: {n} exited with {c} at {time.monotonic() - t0:.0f} s:\n{kids.tail(n)}", flush=True)
            if time.monotonic() >= next_sample:
                rec = {"t_s": round(time.monotonic() - t0, 1),
                       "rss_mb": {n: rss_mb(p.pid) for n, p in kids.procs.items()}}
                samples.append(rec)
                log.write(json.dumps(rec) + "\n")
                log.flush()
                agents = [v for n, v in rec["rss_mb"].items() if n.startswith("agent") and v]
                print(f"soak: t {rec['t_s']:7.1f} s  sitl {rec['rss_mb']['sitl'] or 0:6.1f} MB  shim "
                      f"{rec['rss_mb']['shim'] or 0:6.1f} MB  agents max {max(agents, default=0):6.1f} MB", flush=True)
                next_sample += a.sample
            time.sleep(min(1.0, a.sample))
    except KeyboardInterrupt:
        pass
    finally:
        agents = [n for n in kids.procs if n.startswith("agent")]
        kids.stop(agents, grace_s=10)
        kids.stop(["sitl", "shim"])
        log.close()
    report = summarise(out, samples, warmup, died, a)
    report["startup_s"] = round(startup_s, 1)
    report["agents_flying_at_start"] = flying
    (out / "soak_summary.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0


def summarise(out: Path, samples: list, warmup: float, died: list, a) -> dict:
    base = next((s for s in samples if s["t_s"] >= warmup), samples[-1] if samples else None)
    last = samples[-1] if samples else None
    growth = {}
    if base and last:
        for kind in ("sitl", "shim", "agent"):
            b = [v for n, v in base["rss_mb"].items() if n.startswith(kind) and v]
            e = [v for n, v in last["rss_mb"].items() if n.startswith(kind) and v]
            if b and e:
                growth[kind] = {"rss_mb_after_warmup": round(max(b), 1), "rss_mb_end": round(max(e), 1),
                                "growth_pct_max_process": round(100 * max(
                                    (last["rss_mb"][n] - base["rss_mb"][n]) / base["rss_mb"][n]
                                    for n in base["rss_mb"] if n.startswith(kind) and base["rss_mb"][n]
                                    and last["rss_mb"].get(n)), 2)}
    sim = json.loads((out / "sitl_summary.json").read_text()) if (out / "sitl_summary.json").exists() else {}
    agent_summaries = []
    for f in sorted((out / "agents").glob("agent_*.jsonl")):
        for line in reversed(f.read_text().splitlines()):
            if line.startswith('{"summary"'):
                agent_summaries.append(json.loads(line)["summary"])
                break
    ap_links = [s.get("autopilot_link", {}) for s in agent_summaries]
    return {
        "duration_s": a.duration, "uavs": a.uavs, "flavour": a.flavour, "warmup_s": warmup,
        "baseline_sample_t_s": base["t_s"] if base else None, "last_sample_t_s": last["t_s"] if last else None,
        "rss": growth,
        "sitl_ticks": sim.get("ticks"), "sitl_late_ticks": sim.get("late_ticks"),
        "sitl_late_pct": round(100 * sim["late_ticks"] / sim["ticks"], 2) if sim.get("ticks") else None,
        "sitl_refused": sim.get("refused"), "signing": sim.get("signing"),
        "agent_to_sitl_seq_lost": sum(v.get("refused", {}).get("companion_seq_lost", 0) for v in sim.get("vehicles", [])),
        "sitl_to_agent_seq_lost": sum(l.get("seq_lost", 0) for l in ap_links),
        "sitl_to_agent_frames": sum(l.get("frames_received", 0) for l in ap_links),
        "agent_to_sitl_frames": sum(v.get("messages_in", 0) for v in sim.get("vehicles", [])),
        "agents_reporting": len(agent_summaries),
        "agent_steps": sum(s.get("steps", 0) for s in agent_summaries),
        "agent_deadline_misses": sum(s.get("deadline_misses", 0) for s in agent_summaries),
        "radio_refused": [s.get("radio", {}).get("refused") for s in agent_summaries if s.get("radio", {}).get("refused")],
        "children_died": died,
    }


if __name__ == "__main__":
    sys.exit(main())
