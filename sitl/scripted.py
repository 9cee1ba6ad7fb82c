"""A scripted pymavlink controller for one vehicle: arm, take off, fly waypoints, land.

It is what a simple offboard program looks like (GUIDED on ArduPilot, OFFBOARD on PX4),
used by the scripted-flight demo and the lockstep benchmark, and a reference for how a
controller answers each lockstep step: one velocity setpoint per LOCAL_POSITION_NED.

    python -m sitl.scripted --port 15760 --flavour ardupilot --waypoints "3,0;3,3;0,3;0,0"
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import time

from pymavlink.dialects.v20 import common as M

__all__ = ["ScriptedController", "main"]

VEL_ONLY = 0x0DC7
_GCS_COMPONENT = 191  # a companion computer


class ScriptedController:
    def __init__(self, port: int, *, host: str = "127.0.0.1", sysid: int = 1, flavour: str = "ardupilot",
                 alt_m: float = 3.0, waypoints_ne_m: list[tuple[float, float]], speed_m_s: float = 0.8,
                 timeout_s: float = 120.0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.2)
        self.addr = (host, port)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=_GCS_COMPONENT)
        self.mav.robust_parsing = True
        self.target = sysid
        self.flavour, self.alt_m, self.speed = flavour, alt_m, speed_m_s
        self.waypoints = list(waypoints_ne_m)
        self.deadline = time.monotonic() + timeout_s
        self.next_hb = 0.0
        self.pos = None
        self.armed = False
        self.custom_mode = None
        self.acks: dict[int, int] = {}

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def _poll(self) -> list:
        now = time.monotonic()
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self._send(self.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        try:
            data, _ = self.sock.recvfrom(65535)
        except socket.timeout:
            return []
        msgs = [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        for m in msgs:
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                self.pos = (m.x, m.y, m.z)
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = m.custom_mode
            elif t == "COMMAND_ACK":
                self.acks[m.command] = m.result
        return msgs

    def _check_time(self) -> None:
        if time.monotonic() > self.deadline:
            raise TimeoutError("scripted flight did not finish in time")

    def command(self, cmd: int, *p: float) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        for confirmation in range(4):  # 3 retries, as SDKs do
            self.acks.pop(cmd, None)
            self._send(self.mav.command_long_encode(self.target, 1, cmd, confirmation, *p))
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                self._poll()
                if cmd in self.acks:
                    return self.acks[cmd]
        raise TimeoutError(f"no COMMAND_ACK for command {cmd}")

    def _velocity(self, vn: float, ve: float, vd: float) -> None:
        self._send(self.mav.set_position_target_local_ned_encode(0, self.target, 1, M.MAV_FRAME_LOCAL_NED, VEL_ONLY,
                                                                  0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))

    def _ask_streams(self) -> None:
        # a stock ArduPilot streams none of this unasked: ask (fire and forget; asked again
        # until it comes, the position only once the estimator is ready)
        for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_SYS_STATUS):
            self._send(self.mav.command_long_encode(self.target, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                                    100_000, 0, 0, 0, 0, 0))

    def fly(self) -> dict:
        next_ask = 0.0
        while self.custom_mode is None or self.pos is None:
            self._check_time()
            if time.monotonic() >= next_ask:
                next_ask = time.monotonic() + 2.0
                self._ask_streams()
            if self._poll():  # answer the lockstep step while the estimator starts
                self._send(self.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        if self.flavour == "ardupilot" and self.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
            raise RuntimeError("GUIDED refused")
        if self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            raise RuntimeError("arming refused")
        if self.flavour == "px4":
            self._send(self.mav.param_set_encode(self.target, 1, b"MIS_TAKEOFF_ALT", self.alt_m,
                                                 M.MAV_PARAM_TYPE_REAL32))
        alt = self.alt_m if self.flavour == "ardupilot" else math.nan
        # NaN latitude, longitude, yaw: "here", "keep heading" (PX4 reads 0, 0 as latitude 0, longitude 0)
        if self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt) != 0:
            raise RuntimeError("take-off refused")
        home = self.pos
        offboard = self.flavour == "ardupilot"
        streamed = 0
        for wn, we in self.waypoints:
            target = (home[0] + wn, home[1] + we)
            while True:
                self._check_time()
                msgs = self._poll()
                if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                    continue
                if self.pos[2] > -self.alt_m + 0.15 and streamed == 0:
                    self._send(self.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, 0))  # answer the lockstep while climbing
                    continue
                dn, de = target[0] - self.pos[0], target[1] - self.pos[1]
                dist = math.hypot(dn, de)
                v = min(self.speed, dist)
                vn, ve = (dn / dist * v, de / dist * v) if dist > 1e-6 else (0.0, 0.0)
                self._velocity(vn, ve, (-self.alt_m - self.pos[2]))
                streamed += 1
                if not offboard and streamed >= 12:
                    offboard = self.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0  # OFFBOARD once streaming
                if dist < 0.15 and offboard:
                    break
        if self.command(M.MAV_CMD_NAV_LAND) != 0:
            raise RuntimeError("land refused")
        while self.armed:
            self._check_time()
            self._poll()
            self._send(self.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        return {"sysid": self.target, "landed_at_ned_m": [round(x, 3) for x in self.pos]}


def parse_waypoints(text: str) -> list[tuple[float, float]]:
    try:
        pts = [tuple(float(x) for x in p.split(",")) for p in text.split(";") if p.strip()]
    except ValueError:
        raise SystemExit(f"--waypoints: expected 'n,e;n,e;...' in metres, got {text!r}") from None
    if not pts or any(len(p) != 2 for p in pts):
        raise SystemExit(f"--waypoints: expected 'n,e;n,e;...' in metres, got {text!r}")
    return pts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sitl-scripted", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True, help="the vehicle's UDP port")
    ap.add_argument("--sysid", type=int, default=1, help="the vehicle's system id")
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--alt", type=float, default=3.0, help="take-off altitude, m")
    ap.add_argument("--speed", type=float, default=0.8, help="cruise speed, m/s")
    ap.add_argument("--waypoints", default="3,0;3,3;0,3;0,0", help="'n,e;...' relative to take-off, metres")
    ap.add_argument("--timeout", type=float, default=120.0, help="wall seconds before giving up")
    a = ap.parse_args(argv)
    c = ScriptedController(a.port, host=a.host, sysid=a.sysid, flavour=a.flavour, alt_m=a.alt,
                           waypoints_ne_m=parse_waypoints(a.waypoints), speed_m_s=a.speed, timeout_s=a.timeout)
    try:
        result = c.fly()
    except (TimeoutError, RuntimeError) as e:
        print(f"sitl-scripted[{a.sysid}]: {e}", file=sys.stderr)
        return 1
    print(f"sitl-scripted[{a.sysid}]: done {result}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
