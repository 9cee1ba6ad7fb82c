"""Simulator benchmarks (issue: sitl). Prints figures; asserts nothing.

1. Batched dynamics kernel: UAV-steps/s on one core, N = 8 alone and 1024 envs x 8 UAVs.
2. Vehicles served in real time at 50 Hz telemetry: late-tick fraction for growing N.
3. Lockstep: simulated seconds per wall second with N = 8 scripted pymavlink controllers,
   one process each, measured while all are armed.

    .venv/bin/python bench/bench_sitl.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sitl.dynamics import MODE_ACCEL, Airframe, detect_collisions, hold_command, initial_state, step  # noqa: E402
from sitl.world import SCENARIOS, generate_worlds  # noqa: E402
from tests.mav_client import free_port_block  # noqa: E402


def bench_kernel(b: int, n: int, seconds: float = 2.0) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    pos = np.zeros((b, n, 3))
    pos[..., :2] = rng.normal(0, 3, (b, n, 2))
    pos[..., 2] = -5
    s = initial_state(pos)
    cmd = hold_command(s, MODE_ACCEL)
    cmd.accel_ned_m_s2[..., :2] = rng.normal(0, 0.5, (b, n, 2))
    af = Airframe()
    w = generate_worlds(SCENARIOS["sparse"], b, rng)
    out = []
    for with_coll in (False, True):
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            s = step(s, cmd, af, 0.1)
            if with_coll:
                detect_collisions(s.pos_ned_m, w)
            k += 1
        out.append(b * n * k / (time.perf_counter() - t0))
    return out[0], out[1]


def _drain_client(ports: list[int], seconds: float) -> int:
    socks = []
    from pymavlink.dialects.v20 import common as M
    mav = M.MAVLink(None, 255, 190)
    hb = mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)
    for p in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setblocking(False)
        s.connect(("127.0.0.1", p))
        socks.append(s)
    got, end, next_hb = 0, time.monotonic() + seconds, 0.0
    import selectors
    sel = selectors.DefaultSelector()
    for s in socks:
        sel.register(s, selectors.EVENT_READ)
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            next_hb = time.monotonic() + 1.0
            for s in socks:
                s.send(hb)
        for key, _ in sel.select(0.05):
            while True:
                try:
                    key.fileobj.recv(65535)
                    got += 1
                except BlockingIOError:
                    break
    return got


def bench_realtime(n: int, seconds: float) -> dict:
    base = free_port_block(n)
    with tempfile.TemporaryDirectory() as d:
        summ = Path(d) / "s.json"
        sim = subprocess.Popen([sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--quiet",
                                "--telemetry-hz", "50", "--physics-hz", "50", "--camera-hz", "0",
                                # PX4 streams its telemetry unasked (a stock ArduPilot would not)
                                "--flavour", "px4", "--estimator-delay", "0",
                                "--duration", str(seconds + 3), "--summary", str(summ)], stdout=subprocess.PIPE, text=True)
        while "ready" not in sim.stdout.readline():
            pass
        got = _drain_client([base + i for i in range(n)], seconds + 2)
        sim.wait(timeout=60)
        s = json.loads(summ.read_text())
    return {"n": n, "late_pct": 100.0 * s["late_ticks"] / max(s["ticks"], 1), "ticks": s["ticks"],
            "datagrams_out": s["datagrams_out"], "client_received": got}


def bench_lockstep(n: int = 8) -> dict:
    base = free_port_block(n)
    with tempfile.TemporaryDirectory() as d:
        truth = Path(d) / "truth.jsonl"
        sim = subprocess.Popen([sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--quiet",
                                "--clock", "lockstep", "--camera-hz", "0", "--truth-log", str(truth),
                                "--estimator-delay", "1"],
                               stdout=subprocess.PIPE, text=True)
        while "ready" not in sim.stdout.readline():
            pass
        ctl = [subprocess.Popen([sys.executable, "-m", "sitl.scripted", "--port", str(base + i), "--sysid", str(i + 1),
                                 "--waypoints", "4,0;4,4;0,4;0,0"], stdout=subprocess.DEVNULL)
               for i in range(n)]
        for c in ctl:
            c.wait(timeout=300)
        sim.terminate()
        sim.wait(timeout=20)
        rows = [json.loads(line) for line in truth.read_text().splitlines() if line.strip()]
    armed = [r for r in rows if all(r["armed"])]
    t_sim = armed[-1]["t_s"] - armed[0]["t_s"]
    wall = armed[-1]["wall_s"] - armed[0]["wall_s"]
    return {"n": n, "sim_s": round(t_sim, 2), "wall_s": round(wall, 2), "sim_s_per_wall_s": round(t_sim / wall, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print("== 1. batched dynamics kernel (one core) ==")
    for b, n in ((1, 8), (1024, 8)):
        dyn, both = bench_kernel(b, n, 1.0 if a.quick else 3.0)
        print(f"B={b:5d} N={n}: step {dyn / 1e6:7.2f} M UAV-steps/s   step+collisions {both / 1e6:7.2f} M UAV-steps/s")
    print("== 2. vehicles served in real time, 50 Hz telemetry + physics ==")
    best = 0
    for n in (16, 32, 64, 96, 128):
        r = bench_realtime(n, 4.0 if a.quick else 10.0)
        ok = r["late_pct"] <= 1.0
        best = n if ok else best
        print(f"N={n:4d}: late ticks {r['late_pct']:5.2f} % of {r['ticks']}, datagrams out {r['datagrams_out']}, "
              f"received {r['client_received']}  {'ok' if ok else 'over 1 %'}")
        if not ok:
            break
    print(f"largest N with <= 1 % late ticks: {best}")
    print("== 3. lockstep, N = 8 scripted pymavlink controllers (one process each) ==")
    r = bench_lockstep(8)
    print(f"{r['sim_s']} simulated s in {r['wall_s']} wall s while all armed: {r['sim_s_per_wall_s']} x real time")


if __name__ == "__main__":
    main()
