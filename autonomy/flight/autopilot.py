"""The companion computer's MAVLink link to its flight controller (the simulator, ArduPilot or PX4).

Streams what the agent needs and keeps asking for what does not arrive, checks that the fields
it flies on are finite and bounded (anything else is dropped and counted), tracks the vehicle's
state, and sends commands and setpoints, signed when a key is given.
"""

from __future__ import annotations

import math
import struct
import time
from typing import Any, Callable

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from comms.radio.signing import LINK_AUTOPILOT, Verifier, sign_outgoing

from .config import AgentError

__all__ = ["AutopilotLink", "AutopilotEvent", "autopilot_message_ok", "parse_event_frame", "WANTED_STREAMS",
           "MAX_POSITION_M", "MAX_SPEED_M_S"]

MAX_POSITION_M = 1.0e4
MAX_SPEED_M_S = 100.0


def _finite(*xs, bound: float) -> bool:
    return all(math.isfinite(x) and abs(x) <= bound for x in xs)


def autopilot_message_ok(msg) -> bool:
    """Whether a message from the autopilot has usable fields: the ones the agent flies on
    must be finite and bounded; anything else is dropped and counted, never raised."""
    t = msg.get_type()
    if t == "LOCAL_POSITION_NED":
        return _finite(msg.x, msg.y, msg.z, bound=MAX_POSITION_M) and _finite(msg.vx, msg.vy, msg.vz,
                                                                            bound=MAX_SPEED_M_S)
    if t == "ATTITUDE":
        return _finite(msg.yaw, msg.roll, msg.pitch, bound=100.0)
    if t == "OBSTACLE_DISTANCE":
        return _finite(msg.increment_f, msg.angle_offset, bound=360.0)
    return True


# What the agent needs from a stock autopilot, and at what rate (Hz). ArduPilot streams none
# of it on a port whose stream rates are 0, so it is asked for before anything waits for it.
WANTED_STREAMS = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
# REQUEST_DATA_STREAM fallback (autopilots without SET_MESSAGE_INTERVAL): stream id, Hz
_LEGACY_STREAM = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (M.MAV_DATA_STREAM_POSITION, 10),
    M.MAVLINK_MSG_ID_ATTITUDE: (M.MAV_DATA_STREAM_EXTRA1, 10),
    M.MAVLINK_MSG_ID_SYS_STATUS: (M.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (M.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
    M.MAVLINK_MSG_ID_HOME_POSITION: (M.MAV_DATA_STREAM_EXTRA3, 2),
}
REQUEST_EVERY_S = 2.0
"""Re-request a wanted message not heard for this long (autopilot busy, rebooted, or a lost request)."""

# MAVLink EVENT (id 410, the events interface PX4 reports many refusals with, e.g. arming checks
# and mode changes, some of them never as STATUSTEXT). pymavlink 2.4.50 has it in no dialect:
# its parser hands the frame over as MAVLink_unknown ("UNKNOWN_410") whose header fields are
# left at 0, so it used to be dropped as "not from our autopilot". The frame is read here.
# Payload in wire order: id u32, event_time_boot_ms u32, sequence u16, destination_component
# u8, destination_system u8, log_levels u8, arguments u8[40]; MAVLink 2 trims trailing zeros.
EVENT_MSG_ID = 410
EVENT_CRC_EXTRA = 160  # from the message definition (checked in tests against a PX4 frame)
_EVENT_LEN = 53
_EVENT = struct.Struct("<IIHBBB")
EVENT_LEVELS = ("emergency", "alert", "critical", "error", "warning", "notice", "info", "debug", "protocol", "disabled")


class AutopilotEvent:
    """One EVENT frame from the autopilot. Its text needs the autopilot's event metadata
    (PX4: component metadata, ``all_events.json``), which the agent does not have: the
    numeric id, level and arguments are what it can report."""

    __slots__ = ("sysid", "compid", "id", "time_boot_ms", "sequence", "log_levels", "arguments")

    def __init__(self, sysid, compid, id_, time_boot_ms, sequence, log_levels, arguments) -> None:
        self.sysid, self.compid, self.id, self.time_boot_ms = sysid, compid, id_, time_boot_ms
        self.sequence, self.log_levels, self.arguments = sequence, log_levels, arguments

    @property
    def level(self) -> int:
        """The external log level (0 emergency .. 7 debug, 8 protocol)."""
        return self.log_levels & 0x0F

    def describe(self) -> str:
        level = EVENT_LEVELS[self.level] if self.level < len(EVENT_LEVELS) else str(self.level)
        args = self.arguments.rstrip(b"\0").hex()
        return (f"EVENT id 0x{self.id:08x} ({level}, seq {self.sequence}"
                + (f", arguments {args}" if args else "") + ")")


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        t = b ^ (crc & 0xFF)
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return crc


def parse_event_frame(frame: bytes) -> AutopilotEvent | None:
    """An EVENT from a raw MAVLink 2 frame (header, payload, CRC, optional signature), or
    None if it is not one or its checksum is wrong."""
    if len(frame) < 12 or frame[0] != 0xFD:
        return None
    n, sysid, compid = frame[1], frame[5], frame[6]
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if msg_id != EVENT_MSG_ID or len(frame) < 12 + n:
        return None
    crc = _x25(bytes(frame[1:10 + n]) + bytes([EVENT_CRC_EXTRA]))
    if crc != (frame[10 + n] | (frame[11 + n] << 8)):
        return None
    payload = bytes(frame[10:10 + n]).ljust(_EVENT_LEN, b"\0")[:_EVENT_LEN]
    id_, t_ms, seq, _dst_comp, _dst_sys, levels = _EVENT.unpack_from(payload)
    return AutopilotEvent(sysid, compid, id_, t_ms, seq, levels, payload[_EVENT.size:])


class AutopilotLink:
    """The companion computer's MAVLink connection to its flight controller."""

    def __init__(self, conn: str, *, sysid: int, baud: int = 57600, signing_key: bytes | None = None,
                 sensors: str = "", sensors_key: bytes | None = None,
                 local_origin_ne_m: tuple[float, float] = (0.0, 0.0)) -> None:
        """``sensors``: a second MAVLink link to the world's sensors (``swarm-launch --firmware``:
        camera frames and proximity, sitl.world_sensors), signed with ``sensors_key``; its
        messages come out of :meth:`recv` with the autopilot's. ``local_origin_ne_m``: where the
        autopilot's local origin lies in the swarm's frame (a real firmware's EKF origin is its
        own home): positions in are shifted by it, position setpoints out shifted back."""
        if signing_key and mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
            # mavutil starts in MAVLink 1 (which cannot be signed) and swaps its parser for a new,
            # unsigned one when the first MAVLink 2 frame arrives: pick MAVLink 2 from the start
            import os
            os.environ["MAVLINK20"] = "1"
            mavutil.set_dialect(mavutil.current_dialect)
        try:
            self.m = mavutil.mavlink_connection(conn, baud=baud, source_system=sysid,
                                                source_component=M.MAV_COMP_ID_ONBOARD_COMPUTER, autoreconnect=False)
        except Exception as e:  # pymavlink raises OSError, SerialException, ValueError...
            raise AgentError(f"cannot open autopilot connection {conn!r}: {e}") from None
        # signed both ways: we sign what we send; only frames the autopilot signed correctly count
        self.verifier = Verifier(signing_key) if signing_key else None
        if signing_key:
            sign_outgoing(self.m.mav, signing_key, LINK_AUTOPILOT)
        self.origin = np.array([float(local_origin_ne_m[0]), float(local_origin_ne_m[1]), 0.0])
        self.sensors = None
        self.sensors_verifier = Verifier(sensors_key) if sensors_key else None
        if sensors:
            try:
                self.sensors = mavutil.mavlink_connection(sensors, source_system=sysid,
                                                          source_component=M.MAV_COMP_ID_ONBOARD_COMPUTER,
                                                          autoreconnect=False)
            except Exception as e:
                raise AgentError(f"cannot open sensors connection {sensors!r}: {e}") from None
            if sensors_key:
                sign_outgoing(self.sensors.mav, sensors_key, LINK_AUTOPILOT)
        self.refused: dict[str, int] = {}
        self.target = sysid
        self.flavour: str | None = None
        self.armed = False
        self.custom_mode: int | None = None
        self.landed_state: int | None = None
        self.prearm_ok = False
        self.gps_ok = False
        self.pos = None
        self.vel = None
        self.yaw = 0.0
        self.t_boot_s = 0.0
        self.acks: dict[int, int] = {}
        self.proximity: Any = None
        self.texts: list[str] = []
        """STATUSTEXTs and EVENTs (described) in arrival order: the autopilot's last word on a refusal."""
        self.events: list[AutopilotEvent] = []
        self.on_notice: Callable[[str, str], None] | None = None
        """Called with (text, level) for every STATUSTEXT of severity warning or worse and
        every EVENT of level warning or worse, so that the agent's log shows refusals."""
        self.next_hb = 0.0
        self.streams_on = False
        self.heard_s: dict[int, float] = {}     # message id -> wall time last heard
        self.asked: dict[int, int] = {}          # message id -> how many times requested
        self.next_ask_s = 0.0
        self.home_seen = False
        self.home_z: float | None = None
        self.params: dict[str, float] = {}
        """PARAM_VALUEs heard (the autopilot's answers to PARAM_SET and PARAM_REQUEST_READ)."""

    def request_streams(self) -> None:
        """Ask for every wanted message now and keep asking (from :meth:`recv`) for any that
        does not arrive: SET_MESSAGE_INTERVAL, then also REQUEST_DATA_STREAM from the second
        round on. Fire-and-forget: an autopilot that refuses still gets the legacy request."""
        self.streams_on = True
        self.next_ask_s = 0.0
        self._ask()

    def missing_streams(self, max_age_s: float = 3.0) -> list[int]:
        now = time.monotonic()
        return [i for i in WANTED_STREAMS if now - self.heard_s.get(i, -1e9) > max_age_s]

    def _ask(self) -> None:
        now = time.monotonic()
        if not self.streams_on or now < self.next_ask_s:
            return
        self.next_ask_s = now + REQUEST_EVERY_S
        legacy = set()
        for msg_id in self.missing_streams(REQUEST_EVERY_S + 1.0):
            self.m.mav.command_long_send(self.target, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                         1e6 / WANTED_STREAMS[msg_id], 0, 0, 0, 0, 0)
            if self.asked.get(msg_id, 0) >= 1:
                legacy.add(_LEGACY_STREAM[msg_id])
            self.asked[msg_id] = self.asked.get(msg_id, 0) + 1
        for stream_id, hz in sorted(legacy):
            self.m.mav.request_data_stream_send(self.target, 1, stream_id, hz, 1)

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
        if self.sensors is not None:  # the world's sensors answer whoever speaks to them
            self.sensors.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                            M.MAV_STATE_ACTIVE)

    def _accept(self, msg, verifier: "Verifier | None | bool" = True) -> bool:
        """Whether ``msg`` is the autopilot's and may be acted on: from its system, correctly
        signed (on a signed link), fields finite and bounded; refusals counted. EVENTs (PX4's
        refusals) go to :meth:`_event_frame` once accepted, and are not returned."""
        if msg.get_type() == "UNKNOWN_410":
            self._event_frame(msg)  # checks its own sender and signature
            return False
        if msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != self.target:
            return False
        verifier = self.verifier if verifier is True else verifier
        reason = verifier.check(msg) if verifier is not None else None
        if reason is None and not autopilot_message_ok(msg):
            reason = "bad_field"
        if reason is not None:
            self.refused[reason] = self.refused.get(reason, 0) + 1
            return False
        self._track(msg)
        return True

    def recv(self, timeout_s: float) -> list:
        """Messages from the autopilot (its component 1) within ``timeout_s``; keeps state."""
        now = time.monotonic()
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self.heartbeat()
        self._ask()
        out = []
        end = now + timeout_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(end - time.monotonic(), 0.0))
            if msg is None:
                break
            if self._accept(msg):
                out.append(msg)
            if msg.get_type() == "LOCAL_POSITION_NED" and out and out[-1] is msg:
                # a control step is due, on the newest state: what queued up behind this one
                # (the agent fell behind: a loaded CPU, an autopilot faster than real time) is
                # read now, or every later step would act on stale positions (seen diverge in
                # altitude against ArduCopter SITL at --speedup 5 on a loaded machine); through
                # the same checks (a drain that skipped them acted on unsigned frames: fuzz_cov)
                while (more := self.m.recv_match(blocking=False)) is not None:
                    if self._accept(more):
                        out.append(more)
                break
            if time.monotonic() >= end:
                break
        if self.sensors is not None:  # what the world's sensors sent meanwhile (camera, proximity)
            while (more := self.sensors.recv_match(blocking=False)) is not None:
                if self._accept(more, self.sensors_verifier):
                    out.append(more)
        return out

    def _event_frame(self, msg) -> None:
        frame = bytes(msg.get_msgbuf())
        ev = parse_event_frame(frame)
        if ev is None:
            self.refused["bad_event"] = self.refused.get("bad_event", 0) + 1
            return
        if ev.sysid != self.target or ev.compid != 1:
            return
        if self.verifier is not None and self.verifier.check_frame(frame, EVENT_MSG_ID, ev.sysid, ev.compid) is not None:
            self.refused["unsigned_event"] = self.refused.get("unsigned_event", 0) + 1
            return
        self.heard_s[EVENT_MSG_ID] = time.monotonic()
        self.events.append(ev)
        del self.events[:-100]
        text = ev.describe()
        self.texts.append(text)
        del self.texts[:-100]
        if ev.level <= 4:
            self._notice(text, "WARN")

    def _notice(self, text: str, level: str) -> None:
        if self.on_notice is not None:
            self.on_notice(text, level)

    def _track(self, msg) -> None:
        t = msg.get_type()
        self.heard_s[msg.get_msgId()] = time.monotonic()
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.flavour = {M.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", M.MAV_AUTOPILOT_PX4: "px4"}.get(msg.autopilot)
            self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = msg.custom_mode
        elif t == "LOCAL_POSITION_NED":
            self.pos = np.array([msg.x, msg.y, msg.z]) + self.origin
            self.vel = np.array([msg.vx, msg.vy, msg.vz])
            self.t_boot_s = msg.time_boot_ms / 1000.0
        elif t == "ATTITUDE":
            self.yaw = msg.yaw
        elif t == "SYS_STATUS":
            h = msg.onboard_control_sensors_health
            self.prearm_ok = bool(h & M.MAV_SYS_STATUS_PREARM_CHECK)
            self.gps_ok = bool(h & msg.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_GPS)
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "HOME_POSITION":
            self.home_seen = True
            self.home_z = float(msg.z)
        elif t == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif t == "PARAM_VALUE":
            self.params[msg.param_id] = float(msg.param_value)
        elif t == "OBSTACLE_DISTANCE":
            self.proximity = msg
        elif t == "STATUSTEXT":
            self.texts.append(msg.text)
            del self.texts[:-100]
            if msg.severity <= M.MAV_SEVERITY_WARNING:
                self._notice(f"autopilot says: {msg.text.strip()}", "WARN")

    def command(self, cmd: int, *params: float, timeout_s: float = 0.5, retries: int = 3) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries + 1):
            self.acks.pop(cmd, None)
            self.m.mav.command_long_send(self.target, 1, cmd, confirmation, *p)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                self.recv(0.05)
                if cmd in self.acks:
                    return self.acks[cmd]
        raise AgentError(f"autopilot did not acknowledge command {cmd} after {retries + 1} tries")

    def set_param(self, name: str, value: float, *, timeout_s: float = 1.0, retries: int = 2) -> bool:
        """PARAM_SET (a float), and whether the autopilot's PARAM_VALUE echoed the value."""
        self.params.pop(name, None)
        for _ in range(retries + 1):
            self.m.mav.param_set_send(self.target, 1, name.encode(), float(value), M.MAV_PARAM_TYPE_REAL32)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                self.recv(0.05)
                if name in self.params and abs(self.params[name] - value) <= 1e-3 * max(1.0, abs(value)):
                    return True
        return False

    def request_param(self, name: str) -> None:
        """PARAM_REQUEST_READ by name, not waited for: the answer lands in :attr:`params`."""
        self.m.mav.param_request_read_send(self.target, 1, name.encode(), -1)

    def get_param(self, name: str, *, timeout_s: float = 1.0, retries: int = 1) -> float | None:
        """PARAM_REQUEST_READ by name: the value, or None where the autopilot did not answer
        (it has no such parameter, or speaks no parameter protocol)."""
        self.params.pop(name, None)
        for _ in range(retries + 1):
            self.request_param(name)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                self.recv(0.05)
                if name in self.params:
                    return self.params[name]
        return None

    def set_interval(self, msg_id: int, hz: float) -> None:
        try:
            self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, timeout_s=0.3, retries=1)
        except AgentError:
            pass  # an autopilot that ignores it keeps its default rates; we adapt to them

    def setpoint(self, mask: int, *, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        pos = np.asarray(pos, np.float64) - self.origin  # back into the autopilot's own local frame
        self.m.mav.set_position_target_local_ned_send(int(self.t_boot_s * 1000) & 0xFFFFFFFF, self.target, 1,
                                                      M.MAV_FRAME_LOCAL_NED, mask, *map(float, pos), *map(float, vel),
                                                      *map(float, acc), 0.0, 0.0)

    @property
    def airborne(self) -> bool:
        """Armed and in the air: EXTENDED_SYS_STATE's landed state, else 1 m above the origin."""
        if not self.armed:
            return False
        if self.landed_state not in (None, M.MAV_LANDED_STATE_UNDEFINED):
            return self.landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF,
                                         M.MAV_LANDED_STATE_LANDING)
        return self.pos is not None and self.pos[2] < -1.0

    _ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                         7: "CIRCLE", 9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS", 21: "SMART_RTL"}
    _PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
    _PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                 9: "PRECLAND"}

    def mode_name(self) -> str:
        """The vehicle's flight mode by name (ArduCopter's numbers; PX4's main and AUTO sub mode)."""
        m = self.custom_mode
        if m is None:
            return "unknown"
        if self.flavour == "ardupilot":
            return self._ARDUCOPTER_MODES.get(m, f"mode {m}")
        main, sub = (m >> 16) & 0xFF, (m >> 24) & 0xFF
        name = self._PX4_MAIN.get(main, f"main mode {main}")
        return f"AUTO.{self._PX4_AUTO.get(sub, sub)}" if main == 4 else name

    def in_offboard_mode(self) -> bool:
        if self.flavour == "ardupilot":
            return self.custom_mode == 4
        return self.custom_mode is not None and (self.custom_mode >> 16) & 0xFF == 6

    def close(self) -> None:
        self.m.close()
        if self.sensors is not None:
            self.sensors.close()
