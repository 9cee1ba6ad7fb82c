"""One agent against each real autopilot (stock ArduCopter SITL, stock PX4 SIH SITL), both
setpoint modes: how close it gets to its target, how far it overshoots along the way, how
well it holds its altitude. The builds are found as the tests find them (tests/autopilots.py);
an autopilot that is absent is reported and skipped.

Altitude: above the agent's take-off point (the ``ground_z_m`` its log records; PX4's local
origin sits off the ground), on the autopilot's estimate the agent flies on; for PX4 SIH also
its true altitude (SIH's HIL_STATE_QUATERNION on its display link, udp 19410 + instance) over
the same wall-time window, which shows how far PX4's own estimate strays.

    .venv/bin/python bench/companion_flight.py [--target 18,0] [--modes accel,velocity]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests import autopilots as aps  # noqa: E402


def fly(flavour: str, mode: str, target: tuple[float, float], run: Path, seconds: float) -> dict:
    if flavour == "ardupilot":
        found = aps.ardupilot_sitl()
        if isinstance(found, str):
            return {"skipped": found}
        ap = aps.start_ardupilot(run / "ap")
    else:
        px4 = aps.px4_sitl(run)
        if isinstance(px4, str):
            return {"skipped": px4}
        ap = aps.start_px4(run / "ap", px4, instance=5)  # clear of the tests' instances 1..3
    truth = _SihTruth(19410 + 5) if flavour == "px4" else None
    try:
        agent, out = aps.start_agent(ap, run, target=target, tag="agent", extra=("--setpoint", mode))
        if not aps.wait_text(out, "flying the formation policy", 400, agent):
            return {"error": out.read_text()[-500:]}
        log = run / "agent" / f"agent_{ap.uav}.jsonl"
        t_fly = time.monotonic()
        time.sleep(seconds)
        t_stop = time.monotonic()
        aps.interrupt(agent)
        rows = [json.loads(x) for x in log.read_text().splitlines()]
        steps = [r for r in rows if "pos_ned_m" in r]
        ground = next((r["ground_z_m"] for r in rows if "ground_z_m" in r), 0.0)
        p = np.array([r["pos_ned_m"] for r in steps])
        t = np.asarray(target)
        d = np.hypot(*(p[:, :2] - t).T)
        axis = t / max(np.linalg.norm(t), 1e-9)
        along = p[:, :2] @ axis
        # braking: how far past the target along the flight line in the 10 s after first coming within 1 m
        first = int(np.argmax(d < 1.0)) if (d < 1.0).any() else len(d) - 1
        past = along[first:first + 100].max() - np.linalg.norm(t)
        out = {"steps": len(steps), "closest_m": round(float(d.min()), 2), "final_m": round(float(d[-1]), 2),
               "overshoot_after_arrival_m": round(float(max(past, 0.0)), 2),
               "max_alt_err_m": round(float(np.abs(p[:, 2] - (ground - 5.0)).max()), 2),
               "max_alt_err_vs_origin_m": round(float(np.abs(p[:, 2] + 5.0).max()), 2)}
        if truth is not None:
            out["max_true_alt_err_m"] = truth.max_error(t_fly, t_stop, 5.0)
        return out
    finally:
        if truth is not None:
            truth.close()
        ap.close()


class _SihTruth:
    """PX4 SIH's true state (HIL_STATE_QUATERNION, its display link): the true altitude's
    largest error in a wall-time window, above the first (on the ground) sample."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.rows: list[tuple[float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.2)
            if m is not None:
                self.rows.append((time.monotonic(), m.alt / 1000.0))

    def max_error(self, t0: float, t1: float, alt_m: float) -> float | None:
        if not self.rows:
            return None
        ground = self.rows[0][1]
        err = [abs(a - ground - alt_m) for t, a in self.rows if t0 <= t <= t1]
        return round(max(err), 2) if err else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="18,0", help="north,east (m)")
    ap.add_argument("--modes", default="accel,velocity")
    ap.add_argument("--flavours", default="ardupilot,px4")
    ap.add_argument("--seconds", type=float, default=40.0, help="wall s of policy flight before SIGINT")
    a = ap.parse_args()
    target = tuple(float(x) for x in a.target.split(","))
    for flavour in a.flavours.split(","):
        for mode in a.modes.split(","):
            with tempfile.TemporaryDirectory() as d:
                r = fly(flavour, mode, target, Path(d), a.seconds)
            print(f"{flavour:9s} --setpoint {mode:8s} target {a.target}: {r}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
