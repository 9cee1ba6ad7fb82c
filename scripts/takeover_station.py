"""A ground station taking one vehicle over mid-flight: what a safety pilot's script does.

It holds that vehicle's own key (under ``swarm-launch --keys per-vehicle``, derive it from the
run's master key with ``python -m comms.radio.signing derive MASTER --uav I -o uavI.key``; under
one run key, the run key itself), connects to the vehicle's link as a ground station (system id
255) with pymavlink, signs what it sends, and changes the flight mode. The vehicle's agent sees
the mode change, stops commanding the vehicle, and tells the swarm, which flies round it.

    .venv/bin/python scripts/takeover_station.py --connect udpout:127.0.0.1:15763 \
        --key uav3.key --mode LAND

Plain pymavlink, as a user writes it (``mavutil``'s own signing and ``set_mode``); exit status
0 when the vehicle acknowledged the mode and its heartbeat shows it, 1 when it did not, 2 on
bad input.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # signing is MAVLink 2 only: start in it

from pymavlink import mavutil  # noqa: E402

PX4_MODES = {"LAND": (4, 6), "RTL": (4, 5), "HOLD": (4, 3), "LOITER": (4, 3), "POSCTL": (3, 0)}
"""Mode name -> (main mode, AUTO sub mode) of PX4 (its custom_mode is main << 16 | sub << 24)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="takeover_station.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", required=True, help="the vehicle's link, e.g. udpout:127.0.0.1:15763 (sitl: "
                                                     "base port + UAV index)")
    ap.add_argument("--key", help="the vehicle's signing key file (64 hex digits); none: unsigned")
    ap.add_argument("--mode", default="LAND", help="LAND, RTL, or LOITER (ArduPilot) / HOLD (PX4); default LAND")
    ap.add_argument("--sysid", type=int, default=255, help="this station's system id (ArduPilot's SYSID_MYGCS: 255)")
    ap.add_argument("--timeout", type=float, default=20.0, help="wall s to wait for the vehicle at each stage")
    a = ap.parse_args(argv)
    mode = a.mode.upper()
    key = None
    if a.key:
        try:
            key = bytes.fromhex(open(a.key).read().strip())
        except (OSError, ValueError) as e:
            print(f"takeover_station: error: cannot read key {a.key}: {e}", file=sys.stderr)
            return 2
        if len(key) != 32:
            print(f"takeover_station: error: {a.key} holds {len(key)} bytes, a key is 32", file=sys.stderr)
            return 2
    m = mavutil.mavlink_connection(a.connect, source_system=a.sysid, source_component=mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER)
    if key:
        m.setup_signing(key, sign_outgoing=True, link_id=4)
    end = time.monotonic() + a.timeout
    hb = None
    while hb is None and time.monotonic() < end:
        m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if hb is not None and hb.get_srcComponent() != 1:
            hb = None  # the autopilot's heartbeat, not a companion's
    if hb is None:
        print("takeover_station: no heartbeat from the vehicle (wrong port or key?)", file=sys.stderr)
        return 1
    target = hb.get_srcSystem()
    px4 = hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    if px4:
        if mode not in PX4_MODES:
            print(f"takeover_station: error: PX4 modes here are {sorted(PX4_MODES)}", file=sys.stderr)
            return 2
        main_mode, sub = PX4_MODES[mode]
        want = main_mode << 16 | sub << 24
        args = (mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode, sub)
    else:
        mapping = m.mode_mapping() or {}
        if mode not in mapping:
            print(f"takeover_station: error: unknown ArduPilot mode {mode!r}", file=sys.stderr)
            return 2
        want = mapping[mode]
        args = (mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, want, 0)
    print(f"takeover_station: vehicle {target} ({'PX4' if px4 else 'ArduPilot'}), custom mode {hb.custom_mode}: "
          f"switching to {mode}", flush=True)
    acked = False
    while time.monotonic() < end:
        m.mav.command_long_send(target, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, *args, 0, 0, 0, 0)
        t_try = time.monotonic() + 1.0
        while time.monotonic() < t_try:
            msg = m.recv_match(type=["COMMAND_ACK", "HEARTBEAT"], blocking=True, timeout=0.2)
            if msg is None:
                continue
            if msg.get_type() == "COMMAND_ACK" and msg.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE:
                if msg.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
                    print(f"takeover_station: the vehicle refused the mode (result {msg.result})", file=sys.stderr)
                    return 1
                acked = True
            elif (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == target and msg.get_srcComponent() == 1
                  and acked and msg.custom_mode == want):
                print(f"takeover_station: vehicle {target} is in {mode}", flush=True)
                return 0
    print(f"takeover_station: the vehicle did not show {mode} within {a.timeout:g} s", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
