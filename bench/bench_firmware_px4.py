"""N real PX4 SITL firmwares (none_iris) in lockstep over sitl's physics (issue 28, part 2).
Prints figures; asserts nothing.

Starts the simulator_mavlink backend and N PX4s (``sitl.px4_launch``), waits until every PX4
is ready (home, global position, pre-arm checks), optionally arms them all in OFFBOARD and
hovers at 5 m (``--fly``), then measures over ``--seconds`` of wall time: the real-time factor
(physics s per wall s, from the backend's truth log), the CPU of each PX4 process and of the
backend (share of one core, psutil), lockstep stalls and lost firmwares.

    .venv/bin/python bench/bench_firmware_px4.py --n 4 [--seconds 30] [--fly] [--quick]

``--quick``: N = 1, 5 s; prints why and exits 0 where PX4 is absent.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.px4_launch import find_px4, start_px4_swarm  # noqa: E402


class _Offboard:
    """Each vehicle's companion link streaming a 5 m position hold (OFFBOARD, armed)."""

    def __init__(self, swarm) -> None:
        from pymavlink import mavutil
        self.swarm = swarm
        self.links = [mavutil.mavlink_connection(v.companion_link(), source_system=v.sysid, source_component=191)
                      for v in swarm.vehicles]

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for v, m in zip(self.swarm.vehicles, self.links):
                m.mav.set_position_target_local_ned_send(0, v.sysid, 1, 1, 0b110111111000, 0, 0, -5.0,
                                                         0, 0, 0, 0, 0, 0, 0, 0)
                m.mav.heartbeat_send(18, 8, 0, 0, 0)
                while m.recv_match(blocking=False) is not None:
                    pass
            time.sleep(0.05)

    def take_off(self, timeout_s: float = 60.0) -> bool:
        self.pump(1.0)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for v, m in zip(self.swarm.vehicles, self.links):
                if not m.motors_armed():
                    m.mav.command_long_send(v.sysid, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
                    m.mav.command_long_send(v.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            self.pump(1.0)
            t = self.swarm.last_truth()
            if t and all(z < -4.7 for _n, _e, z in t["pos_ned_m"]):
                return True
        return False

    def close(self) -> None:
        for m in self.links:
            m.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=30.0, help="wall s measured")
    ap.add_argument("--scenario", default="empty")
    ap.add_argument("--ready-timeout", type=float, default=120.0)
    ap.add_argument("--fly", action="store_true", help="measure while every vehicle hovers at 5 m (OFFBOARD)")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.seconds = 1, 5.0
    found = find_px4()
    if isinstance(found, str):
        print(json.dumps({"skipped": found}))
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_px4_") as tmp:
        t0 = time.monotonic()
        swarm = start_px4_swarm(Path(tmp), a.n, px4_dir=found, scenario=a.scenario)
        off = None
        try:
            ready = swarm.wait_ready(a.ready_timeout)
            flying = None
            if a.fly:
                off = _Offboard(swarm)
                flying = off.take_off()
                off.pump(5.0)  # settle at 5 m before measuring
            procs = swarm.procs
            c0 = swarm.cpu_s
            tr0, w0 = swarm.last_truth(), time.monotonic()
            load0 = psutil.getloadavg()[0]
            if off is not None:
                off.pump(a.seconds)
            else:
                time.sleep(a.seconds)
            c1 = swarm.cpu_s
            tr1, w1 = swarm.last_truth(), time.monotonic()
            status = swarm.backend_status()[-1]
            rtf = (tr1["t_s"] - tr0["t_s"]) / (tr1["wall_s"] - tr0["wall_s"])
            cpu = [(b - a_) / (w1 - w0) for a_, b in zip(c0, c1)]
            hold = None
            if a.fly:  # each vehicle's largest distance from its mean position over the window (truth)
                import numpy as np
                rows = [json.loads(t) for t in swarm.truth_log.read_text().splitlines() if t.endswith("}")]
                pos = np.array([r["pos_ned_m"] for r in rows if tr0["t_s"] <= r["t_s"] <= tr1["t_s"]])
                hold = np.linalg.norm(pos - pos.mean(0), axis=-1).max(0).round(3).tolist()
            out = {"n": a.n, "fly": a.fly, "flying": flying, "measured_wall_s": round(w1 - w0, 1), "rtf": round(rtf, 3),
                   "hold_max_m": hold,
                   "cpu_per_px4": [round(c, 3) for c in cpu[:-1]], "cpu_px4_mean": round(sum(cpu[:-1]) / len(procs), 3),
                   "cpu_backend": round(cpu[-1], 3), "ready_wall_s": [round(r, 1) for r in ready],
                   "imu_hz": round(status["steps"] / max(status["t_s"], 1e-9), 1), "stalls": status["stalls"],
                   "lost": status["lost"], "load_1min": [round(load0, 2), round(psutil.getloadavg()[0], 2)],
                   "cores": psutil.cpu_count(), "start_to_measure_s": round(w0 - t0, 1)}
        finally:
            if off is not None:
                off.close()
            closed = swarm.close()
    out["closed"] = closed
    print(f"N = {out['n']}{' hovering' if a.fly else ' on the ground'}: real-time factor {out['rtf']:.3f}, CPU per PX4 "
          f"{out['cpu_px4_mean']:.2f} core (each {out['cpu_per_px4']}), backend {out['cpu_backend']:.2f} core, "
          f"{out['imu_hz']} Hz IMU, stalls {out['stalls']}, ready after {out['ready_wall_s']} s"
          + (f", hold within {out['hold_max_m']} m" if hold else ""))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
