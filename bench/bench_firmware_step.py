"""The horizontal velocity step response of one real ArduCopter over our physics.

Boots one stock ArduCopter SITL over sitl.ardupilot_json (empty world), takes off in GUIDED to
5 m, then commands velocity steps north 0 -> +1 -> -1 -> 0 m/s (4 s each, 10 Hz SET_POSITION_
TARGET_LOCAL_NED, velocity only, as the agents send them) and prints, from the world's truth
log, the time to 63 % of each step and its peak: what the agents' shield is told
(``swarm-launch --firmware ardupilot`` passes ``--vehicle-response``). sitl's airframe: 0.25 s.

    .venv/bin/python bench/bench_firmware_step.py [--parm EXTRA.parm] [--out DIR] [--quick]

``--quick``: 2 s steps (the smoke test; the EKF's ~40 s boot stays). Without the firmware it
says why and exits 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VEL_ONLY = 0x0DC7


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/bench_firmware_step.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--parm", help="a .parm loaded after copter.parm and quadx_json.parm (a tuning to try)")
    ap.add_argument("--out", help="run folder (default: a fresh temporary one)")
    ap.add_argument("--step-s", type=float, default=4.0, help="seconds of each velocity step")
    ap.add_argument("--quick", action="store_true", help="2 s steps (smoke test)")
    a = ap.parse_args(argv)
    if a.quick:
        a.step_s = 2.0
    from pymavlink import mavutil

    from sitl.firmware_launch import find_ardupilot, start_firmware_swarm
    found = find_ardupilot()
    if isinstance(found, str):
        print(json.dumps({"skipped": found}))
        return 0
    run = Path(a.out or tempfile.mkdtemp(prefix="fw_step_"))
    sw = start_firmware_swarm(run, 1, scenario="empty", extra_parm=a.parm)
    marks = []
    try:
        sw.wait_ready(150)
        m = mavutil.mavlink_connection(sw.vehicles[0].link(2), source_system=1, source_component=191)
        m.wait_heartbeat(timeout=10)
        m.mav.set_mode_send(1, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
        time.sleep(1)
        for _ in range(20):
            m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb and hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                break
        m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5)
        time.sleep(12)
        for vn in (0.0, 1.0, -1.0, 0.0):
            marks.append((time.monotonic(), vn))
            end = time.monotonic() + a.step_s
            while time.monotonic() < end:
                m.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, vn, 0, 0, 0, 0, 0, 0, 0)
                time.sleep(0.1)
    finally:
        sw.close()
    rows = [json.loads(line) for line in open(run / "truth.jsonl")]
    w = [(r["wall_s"], r["vel_ned_m_s"][0][0]) for r in rows]
    out = []
    for (ta, va), (tb, _) in zip(marks[1:], marks[2:] + [(marks[-1][0] + a.step_s, None)]):
        seg = [(t, v) for t, v in w if ta <= t < tb]
        if not seg:
            continue
        v0 = seg[0][1]
        up = va > v0
        target = v0 + 0.63 * (va - v0)
        t63 = next((t - ta for t, v in seg if (v - target) * (1 if up else -1) >= 0), None)
        peak = max(v for _, v in seg) if up else min(v for _, v in seg)
        out.append({"step_to_m_s": va, "from_m_s": round(v0, 3), "t63_s": None if t63 is None else round(t63, 3),
                    "peak_m_s": round(peak, 3)})
        print(f"step to {va:+.1f} m/s from {v0:+.2f}: 63 % after "
              f"{'-' if t63 is None else f'{t63:.2f}'} s, peak {peak:+.2f} m/s")
    print(json.dumps({"parm": a.parm, "steps": out, "run": str(run)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
