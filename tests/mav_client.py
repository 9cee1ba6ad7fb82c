"""A small single-threaded pymavlink client for the tests: a ground station on one vehicle link."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl.ports import free_port_block  # noqa: F401 - the tests import it from here


def start_sitl(n: int, *args: str) -> tuple[subprocess.Popen, int]:
    base = free_port_block(n)
    if "--estimator-delay" not in args:
        args = ("--estimator-delay", "0", *args)  # tests not about the estimator's start-up skip it
    p = subprocess.Popen([sys.executable, "-m", "sitl", "-n", str(n), "--base-port", str(base), "--quiet", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if "ready" in line:
            return p, base
        if not line and p.poll() is not None:
            break
    p.kill()
    raise RuntimeError("sitl did not start")


def stop(p: subprocess.Popen) -> int:
    p.terminate()
    try:
        return p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        return -9


class Gcs:
    """Ground station on one vehicle link: heartbeats at 1 Hz, commands with retries."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190, target: int = 1, *, key: bytes | None = None):
        from comms.radio.signing import LINK_STATION, Verifier, sign_outgoing

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        # with a key: sign what we send, and keep only what the vehicle signed correctly
        self.verifier = Verifier(key) if key else None
        if key:
            sign_outgoing(self.mav, key, LINK_STATION)
        self.target = target
        self.next_hb = 0.0
        self.seen: list = []
        self.texts: list[str] = []
        self.last: dict = {}
        self.backlog: list = []  # messages received while waiting for something else
        self.heartbeats = True  # off: nothing is sent unless the test sends it (lockstep tests)

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def pump(self, duration_s: float = 0.0, *, heartbeat: bool = True) -> list:
        """Receive for duration_s; returns the messages; keeps the link alive. Older messages
        held for :meth:`wait` are dropped: time has moved on."""
        self.backlog.clear()
        return self._recv(duration_s, heartbeat)

    def _recv(self, duration_s: float, heartbeat: bool = True) -> list:
        out = []
        end = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            if heartbeat and self.heartbeats and now >= self.next_hb:
                self.next_hb = now + 1.0
                self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            try:
                data, _ = self.sock.recvfrom(65535)
                out.extend(self._ingest(data))
            except socket.timeout:
                pass
            if time.monotonic() >= end:
                return out

    def _ingest(self, data: bytes) -> list:
        out = []
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            if self.verifier is not None and self.verifier.check(m) is not None:
                continue
            out.append(m)
            self.last[m.get_type()] = m
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
        return out

    def drain(self) -> None:
        """Read and drop what the socket already holds: all of it was sent before now."""
        self.sock.setblocking(False)
        try:
            while True:
                self._ingest(self.sock.recvfrom(65535)[0])
        except (BlockingIOError, InterruptedError):
            pass
        finally:
            self.sock.settimeout(0.05)

    def wait(self, mtype: str, cond=lambda m: True, timeout_s: float = 5.0, *, fresh: bool = False):
        """First message of mtype meeting cond; from the backlog too unless ``fresh``. Fresh
        skips only what was already parsed: call :meth:`drain` first for a state report sent
        after some event (an unread heartbeat queued before an ARM's ACK still says disarmed)."""
        if not fresh:
            for k, m in enumerate(self.backlog):
                if m.get_type() == mtype and cond(m):
                    del self.backlog[: k + 1]
                    return m
        self.backlog.clear()
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msgs = self._recv(0.05)
            for k, m in enumerate(msgs):
                if m.get_type() == mtype and cond(m):
                    self.backlog = msgs[k + 1:][-200:]
                    return m
        return None

    def connect(self, timeout_s: float = 5.0, *, streams: bool = True):
        """First heartbeat; then (``streams``) ask for the telemetry the tests read, as any
        client of a stock ArduPilot must (it streams none of it unasked)."""
        hb = self.wait("HEARTBEAT", timeout_s=timeout_s)
        if hb is not None and streams:
            self.request_streams()
        return hb

    STREAMS_HZ = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0, mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
                  mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
                  mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
                  mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.2}

    def request_streams(self) -> None:
        for msg_id, hz in self.STREAMS_HZ.items():
            self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, retries=1)

    def command(self, cmd: int, *params: float, retries: int = 3, use_int: bool = False):
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries + 1):
            if use_int:
                self.send(self.mav.command_int_encode(self.target, 1, 1, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6]))
            else:
                self.send(self.mav.command_long_encode(self.target, 1, cmd, confirmation, *p))
            ack = self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s=0.5)
            if ack is not None:
                return ack
        return None

    def setpoint(self, type_mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0,
                 frame: int = mavlink.MAV_FRAME_LOCAL_NED) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(0, self.target, 1, frame, type_mask, *pos, *vel, *acc,
                                                                 yaw, 0.0))

    def take_off(self, flavour: str, alt_m: float = 3.0):
        if flavour == "ardupilot":
            assert self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        alt = alt_m if flavour == "ardupilot" else math.nan
        if flavour == "px4":
            self.send(self.mav.param_set_encode(self.target, 1, b"MIS_TAKEOFF_ALT", alt_m, mavlink.MAV_PARAM_TYPE_REAL32))
        nan = math.nan  # latitude/longitude "here", yaw "keep": PX4 reads 0, 0 as latitude 0, longitude 0
        assert self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt).result == 0
        return self.wait("LOCAL_POSITION_NED", lambda m: m.z < -alt_m + 0.15, timeout_s=15)
