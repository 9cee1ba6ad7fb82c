"""N real ArduCopter SITL firmwares in lockstep over sitl's physics (issue 28). Prints figures;
asserts nothing.

Starts the JSON backend and N firmwares (``sitl.firmware_launch``), waits for every EKF to use
GPS (or, with ``--no-ready``, only for every firmware to connect), then measures over
``--seconds`` of wall time: the real-time factor (physics s per wall s, from the backend's
truth log), the CPU of each firmware process and of the backend (share of one core, from
/proc via psutil), lockstep stalls and lost firmwares.

    .venv/bin/python bench/bench_firmware.py --n 4 [--seconds 30] [--speedup 1] [--quick]

``--quick``: N = 1, 5 s, no EKF wait (the smoke test); prints why and exits 0 where the
firmware is absent.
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

from sitl.firmware_launch import find_ardupilot, start_firmware_swarm  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=30.0, help="wall s measured")
    ap.add_argument("--speedup", type=float, default=1.0, help="the firmwares' --speedup")
    ap.add_argument("--scenario", default="empty")
    ap.add_argument("--ready-timeout", type=float, default=240.0)
    ap.add_argument("--no-ready", action="store_true", help="measure from connection, not from EKF ready")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.seconds, a.no_ready = 1, 5.0, True
    found = find_ardupilot()
    if isinstance(found, str):
        print(json.dumps({"skipped": found}))
        return 0
    exe, parm = found
    with tempfile.TemporaryDirectory(prefix="bench_firmware_") as tmp:
        t0 = time.monotonic()
        swarm = start_firmware_swarm(Path(tmp), a.n, exe=exe, copter_parm=parm, speedup=a.speedup, scenario=a.scenario)
        try:
            if a.no_ready:
                end = time.monotonic() + 60
                while time.monotonic() < end:
                    st = swarm.backend_status()
                    if st and all(st[-1].get("connected", [False])):
                        break
                    time.sleep(0.2)
                ready = None
            else:
                ready = swarm.wait_ready(a.ready_timeout)
            procs = swarm.procs
            c0 = swarm.cpu_s
            tr0, w0 = swarm.last_truth(), time.monotonic()
            load0 = psutil.getloadavg()[0]
            time.sleep(a.seconds)
            c1 = swarm.cpu_s
            tr1, w1 = swarm.last_truth(), time.monotonic()
            status = swarm.backend_status()[-1]
            # the truth lines carry the backend's monotonic clock: the same clock as ours
            rtf = (tr1["t_s"] - tr0["t_s"]) / (tr1["wall_s"] - tr0["wall_s"])
            cpu = [(b - a_) / (w1 - w0) for a_, b in zip(c0, c1)]
            out = {"n": a.n, "speedup": a.speedup, "measured_wall_s": round(w1 - w0, 1), "rtf": round(rtf, 3),
                   "cpu_per_firmware": [round(c, 3) for c in cpu[:-1]],
                   "cpu_firmware_mean": round(sum(cpu[:-1]) / len(procs), 3), "cpu_backend": round(cpu[-1], 3),
                   "ekf_ready_wall_s": None if ready is None else [round(r, 1) for r in ready],
                   "physics_hz": round(status["steps"] / max(status["t_s"], 1e-9), 1),
                   "stalls": status["stalls"], "lost": status["lost"], "load_1min": [round(load0, 2),
                                                                                     round(psutil.getloadavg()[0], 2)],
                   "cores": psutil.cpu_count(), "start_to_measure_s": round(w0 - t0, 1)}
        finally:
            closed = swarm.close()
    out["closed"] = closed
    print(f"N = {out['n']}: real-time factor {out['rtf']:.3f} (physics s per wall s, --speedup {a.speedup:g}), "
          f"CPU per firmware {out['cpu_firmware_mean']:.2f} core (each {out['cpu_per_firmware']}), "
          f"backend {out['cpu_backend']:.2f} core, {out['physics_hz']} Hz physics, stalls {out['stalls']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
