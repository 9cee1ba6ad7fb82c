"""Simulator benchmarks (issue: sitl). Prints figures; asserts nothing.

1. Batched dynamics kernel: UAV-steps/s on one core, N = 8 alone and 1024 envs x 8 UAVs.
2. Vehicles served in real time (10 Hz telemetry, 50 Hz physics by default) to one client
   process that flies them all over real UDP: it arms every vehicle, takes off, switches to
   OFFBOARD and answers every LOCAL_POSITION_NED with a setpoint echoing its time_boot_ms
   (as the agent does). Late physics ticks, late telemetry ticks (the telemetry had not all
   left half a physics period after the tick's schedule), tick lateness p99/max, the
   simulator's CPU, and telemetry -> setpoint latency as the simulator measured it.
3. Lockstep: simulated seconds per wall second with N = 8 scripted pymavlink controllers,
   one process each, measured while all are armed.

    .venv/bin/python bench/bench_sitl.py [--quick] [--n 250] [--seconds 10] [--only 2]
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


_LPN = 32  # LOCAL_POSITION_NED
_VEL_XY_POS_Z = 0b1101_1100_0011  # PX4: north/east velocity, altitude from z, no yaw


def _swarm_client(ports: list[int], seconds: float, *, altitude_m: float = 5.0) -> dict:
    """One process flying every vehicle: non-blocking sockets under one epoll selector.

    Telemetry is not decoded (the frames of a datagram are walked, and the message id and
    LOCAL_POSITION_NED's time_boot_ms read from the raw MAVLink 2 frame), so the client stays
    light beside the simulator on a shared CPU."""
    import selectors

    from pymavlink.dialects.v20 import common as M
    n = len(ports)
    mavs = [M.MAVLink(None, 255, 190) for _ in ports]
    socks, sel = [], selectors.DefaultSelector()
    for i, p in enumerate(ports):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setblocking(False)
        s.connect(("127.0.0.1", p))
        sel.register(s, selectors.EVENT_READ, i)
        socks.append(s)

    def send(i: int, msg) -> None:
        try:
            socks[i].send(msg.pack(mavs[i]))
        except OSError:
            pass

    got = answered = 0
    lpn = [0] * n
    t0 = time.monotonic()
    # (time after start, action): arm, take off, then OFFBOARD (PX4 needs the setpoint stream first)
    plan = [(0.3, lambda i, m: m.command_long_encode(i + 1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)),
            # altitude NaN: MIS_TAKEOFF_ALT above home (PX4 reads a finite one as AMSL)
            (0.6, lambda i, m: m.command_long_encode(i + 1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, float("nan"),
                                                     float("nan"), float("nan"), float("nan"))),
            (min(5.0, 0.5 * seconds), lambda i, m: m.command_long_encode(i + 1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0,
                                                                         0, 0, 0, 0))]
    next_hb, end = t0, t0 + seconds
    while (now := time.monotonic()) < end:
        if now >= next_hb:
            next_hb = now + 1.0
            for i in range(n):
                send(i, mavs[i].heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        while plan and now - t0 >= plan[0][0]:
            _, make = plan.pop(0)
            for i in range(n):
                send(i, make(i, mavs[i]))
        for key, _ in sel.select(min(0.05, max(next_hb - now, 0.0))):
            i, s = key.data, key.fileobj
            while True:
                try:
                    data = s.recv(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                got += 1
                j = 0
                while j + 12 <= len(data) and data[j] == 0xFD:  # a datagram holds whole frames back to back
                    plen = data[j + 1]
                    if (data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16) == _LPN:
                        lpn[i] += 1
                        ms = int.from_bytes(data[j + 10:j + 10 + min(plen, 4)], "little")
                        k = 0.3 * (i % 7 - 3)
                        send(i, mavs[i].set_position_target_local_ned_encode(ms, i + 1, 1, M.MAV_FRAME_LOCAL_NED,
                                                                            _VEL_XY_POS_Z, 0, 0, -altitude_m,
                                                                            0.2 * k, 0.2, 0, 0, 0, 0, 0, 0))
                        answered += 1
                    j += 12 + plen + (13 if data[j + 2] & 1 else 0)
    for s in socks:
        s.close()
    return {"client_received": got, "client_answers": answered, "client_lpn_min": min(lpn), "client_lpn_max": max(lpn)}


def _wait_ready(sim: subprocess.Popen) -> None:
    """Read the simulator's stdout up to its 'ready' line; fail if it exits first (a loop on
    readline() alone spun for ever on the closed pipe of a sitl that had died)."""
    while True:
        line = sim.stdout.readline()
        if "ready" in line:
            return
        if not line:
            raise SystemExit(f"bench_sitl: the simulator exited (code {sim.wait()}) before it was ready")


PATHS = {"fast": [], "reference": ["--no-fast-mavlink", "--datagram-bytes", "0"]}
"""sitl flags of each MAVLink path: sitl.fastmav's (struct decoding of setpoints and heartbeats, a
link's frames packed into datagrams) and the reference (pymavlink, one frame per datagram)."""


def bench_realtime(n: int, seconds: float, *, telemetry_hz: float = 10.0, physics_hz: float = 50.0,
                   base_port: int | None = None, profile: str = "", path: str = "fast") -> dict:
    base = base_port or free_port_block(n)
    with tempfile.TemporaryDirectory() as d:
        summ = Path(d) / "s.json"
        # `python -m cProfile -m sitl` runs sitl's CLI module as __main__, where its config's
        # annotations do not resolve (NameError: ServerConfig): profile its main() instead
        pre = [sys.executable, "-c", "import cProfile, sys; from sitl.__main__ import main; "
               f"sys.argv[0] = 'sitl'; cProfile.run('main()', {str(profile)!r})"] if profile else [sys.executable, "-m", "sitl"]
        sim = subprocess.Popen(pre + ["-n", str(n), "--base-port", str(base), "--quiet",
                                      "--telemetry-hz", str(telemetry_hz), "--physics-hz", str(physics_hz),
                                      "--camera-hz", "0",
                                      # PX4 streams its telemetry unasked (a stock ArduPilot would not)
                                      "--flavour", "px4", "--estimator-delay", "0",
                                      "--duration", str(seconds + 1.5), "--summary", str(summ), *PATHS[path]],
                               stdout=subprocess.PIPE, text=True)
        _wait_ready(sim)
        c = _swarm_client([base + i for i in range(n)], seconds + 1.0)
        sim.wait(timeout=120)
        s = json.loads(summ.read_text())
    cs = s["control_steps"]
    return {"n": n, "path": path, "load_1min": round(os.getloadavg()[0], 2), "frames_out": s["frames_out"],
            "late_pct": 100.0 * s["late_ticks"] / max(s["ticks"], 1), "ticks": s["ticks"],
            "ticks_per_s": s["ticks"] / max(s["wall_s"], 1e-9),
            "late_telemetry_pct": 100.0 * s["late_telemetry_ticks"] / max(s["telemetry_ticks"], 1),
            "telemetry_ticks": s["telemetry_ticks"], "tick_p99_ms": s["tick_lateness"]["p99_ms"],
            "tick_max_ms": s["tick_lateness"]["max_ms"], "telemetry_p99_ms": s["telemetry_lateness"]["p99_ms"],
            "cpu_pct": 100.0 * s["cpu_s"] / max(s["wall_s"], 1e-9), "datagrams_out": s["datagrams_out"],
            "airborne": sum(v["mode"] == "GUIDED" for v in s["vehicles"]),
            "answer_p50_ms": cs["latency"]["p50_ms"], "answer_p99_ms": cs["latency"]["p99_ms"],
            "answers_on_time_pct": 100.0 * cs["on_time"] / max(cs["on_time"] + cs["late"] + cs["skipped"], 1), **c}


def bench_lockstep(n: int = 8, *, path: str = "fast") -> dict:
    base = free_port_block(n)
    with tempfile.TemporaryDirectory() as d:
        truth, summ = Path(d) / "truth.jsonl", Path(d) / "s.json"
        sim = subprocess.Popen([sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--quiet",
                                "--clock", "lockstep", "--camera-hz", "0", "--truth-log", str(truth),
                                "--estimator-delay", "1", "--summary", str(summ), *PATHS[path]],
                               stdout=subprocess.PIPE, text=True)
        _wait_ready(sim)
        ctl = [subprocess.Popen([sys.executable, "-m", "sitl.scripted", "--port", str(base + i), "--sysid", str(i + 1),
                                 "--waypoints", "4,0;4,4;0,4;0,0"], stdout=subprocess.DEVNULL)
               for i in range(n)]
        cpu = []  # (wall, sitl's CPU s) while the controllers fly: its own share of the lockstep pace
        while any(c.poll() is None for c in ctl) and len(cpu) < 3000:
            cpu.append((time.monotonic(), _cpu_s(sim.pid)))
            time.sleep(0.1)
        codes = [c.wait(timeout=300) for c in ctl]
        sim.terminate()
        sim.wait(timeout=20)
        rows = [json.loads(line) for line in truth.read_text().splitlines() if line.strip()]
        s = json.loads(summ.read_text())
    if any(codes):
        raise RuntimeError(f"scripted controllers failed (exit codes {codes}); their reasons are on stderr above")
    # the window with all N in the air; lockstep waits only for the controllers already live,
    # so on a loaded machine the first ones can finish before the last one has started: then
    # the window with any in the air, and the line says so
    armed = [r for r in rows if all(r["armed"])]
    overlap = len(armed) >= 2
    if not overlap:
        armed = [r for r in rows if any(r["armed"])]
    if len(armed) < 2:
        raise RuntimeError(f"no vehicle was armed in the {len(rows)} truth rows of the lockstep run")
    t_sim = armed[-1]["t_s"] - armed[0]["t_s"]
    wall = armed[-1]["wall_s"] - armed[0]["wall_s"]
    # sitl's own share: its CPU in the same window (truth wall_s and ours are both CLOCK_MONOTONIC)
    inside = [c for w, c in cpu if armed[0]["wall_s"] <= w <= armed[-1]["wall_s"] and c is not None]
    sitl_cpu_s = inside[-1] - inside[0] if len(inside) >= 2 else float("nan")
    return {"n": n, "path": path, "sim_s": round(t_sim, 2), "wall_s": round(wall, 2),
            "sim_s_per_wall_s": round(t_sim / wall, 2), "all_armed": overlap,
            "sitl_cpu_pct": round(100.0 * sitl_cpu_s / wall, 1),
            "sitl_cpu_ms_per_step": round(1e3 * sitl_cpu_s / (t_sim / 0.1), 2),
            "sitl_cpu_s_run": s["cpu_s"], "load_1min": round(os.getloadavg()[0], 2)}


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (Linux /proc; None elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def print_realtime(r: dict, *, flush: bool = False) -> None:
    print(f"N={r['n']:4d} {r['path']} (load {r['load_1min']}): late physics ticks {r['late_pct']:5.2f} % of "
          f"{r['ticks']} ({r['ticks_per_s']:.1f} ticks/s, lateness p99 {r['tick_p99_ms']} ms, max {r['tick_max_ms']} ms); "
          f"late telemetry ticks "
          f"{r['late_telemetry_pct']:5.2f} % of {r['telemetry_ticks']} (p99 {r['telemetry_p99_ms']} ms); "
          f"sitl CPU {r['cpu_pct']:.0f} %; {r['frames_out']} frames in {r['datagrams_out']} datagrams")
    print(f"        {r['airborne']}/{r['n']} in OFFBOARD at the end; client answered {r['client_answers']} telemetry "
          f"(per vehicle {r['client_lpn_min']}..{r['client_lpn_max']}); telemetry->setpoint at the sitl p50 "
          f"{r['answer_p50_ms']} ms, p99 {r['answer_p99_ms']} ms, on time {r['answers_on_time_pct']:.1f} %  "
          f"{'ok' if r['late_pct'] <= 1.0 and r['late_telemetry_pct'] <= 1.0 else 'over 1 %'}", flush=flush)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument("--n", type=int, action="append", help="vehicles for section 2 (repeat; default a sweep "
                    "16, 64, 128, 250 that stops at the first over 1 %%); sitl serves 1..250 (MAVLink system ids)")
    ap.add_argument("--seconds", type=float, default=None, help="section 2: wall s per run (default 10, quick 3)")
    ap.add_argument("--telemetry-hz", type=float, default=10.0)
    ap.add_argument("--physics-hz", type=float, default=50.0)
    ap.add_argument("--base-port", type=int, default=None, help="section 2: first UDP port (default: a free block)")
    ap.add_argument("--profile", default="", help="section 2: write the simulator's cProfile stats here")
    ap.add_argument("--only", type=int, choices=(1, 2, 3), action="append", help="run only these sections")
    ap.add_argument("--path", choices=sorted(PATHS), action="append",
                    help="sections 2 and 3: sitl's MAVLink path (repeat to compare them in one run, alternating; "
                    "default fast)")
    ap.add_argument("--repeat", type=int, default=1, help="sections 2 and 3: runs of each path (alternating)")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    only = set(a.only or (1, 2, 3))
    if 1 in only:
        print("== 1. batched dynamics kernel (one core) ==")
        for b, n in ((1, 8), (1024, 8)):
            dyn, both = bench_kernel(b, n, 1.0 if a.quick else 3.0)
            print(f"B={b:5d} N={n}: step {dyn / 1e6:7.2f} M UAV-steps/s   step+collisions {both / 1e6:7.2f} M UAV-steps/s")
    if 2 in only:
        print(f"== 2. vehicles served in real time, {a.telemetry_hz:g} Hz telemetry, {a.physics_hz:g} Hz physics, "
              "one client flying them all ==")
        best, sweep = 0, a.n or ([8] if a.quick else [16, 64, 128, 250])
        for n in sweep:
            ok = True
            for _ in range(a.repeat):
                for path in a.path or ["fast"]:
                    r = bench_realtime(n, a.seconds or (3.0 if a.quick else 10.0), telemetry_hz=a.telemetry_hz,
                                       physics_hz=a.physics_hz, base_port=a.base_port, profile=a.profile, path=path)
                    print_realtime(r, flush=True)
                    if path == (a.path or ["fast"])[-1]:
                        ok = ok and r["late_pct"] <= 1.0 and r["late_telemetry_pct"] <= 1.0
            best = n if ok else best
            if not ok and not a.n:
                break
        print(f"largest N with <= 1 % late physics and telemetry ticks: {best}")
    if 3 in only:
        print("== 3. lockstep, N = 8 scripted pymavlink controllers (one process each) ==")
        for _ in range(a.repeat):
            for path in a.path or ["fast"]:
                r = bench_lockstep(8, path=path)
                print(f"{path} (load {r['load_1min']}): {r['sim_s']} simulated s in {r['wall_s']} wall s while "
                      + ("all armed" if r["all_armed"] else "any armed (the flights did not overlap: fewer than N "
                         "controllers in the loop at a time, so this overstates the N-vehicle pace)")
                      + f": {r['sim_s_per_wall_s']} x real time; sitl in that window: {r['sitl_cpu_pct']} % of a core, "
                        f"{r['sitl_cpu_ms_per_step']} ms CPU per 0.1 s step", flush=True)


if __name__ == "__main__":
    main()
