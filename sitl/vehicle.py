"""One simulated autopilot as MAVLink sees it: modes, arming, commands, parameters, telemetry.

Transport-free: a :class:`MavVehicle` takes decoded pymavlink messages and returns packed
bytes to send back; sockets and clocks live in ``sitl.server``. The physics of all vehicles
is stepped in one batch by the server; a vehicle only turns its flight state into one row
of setpoints (:meth:`MavVehicle.control`) and reads its kinematics back.

Two flavours share one state machine and differ in data (``sitl.flavours``): mode numbers, the
DO_SET_MODE parameter convention, the take-off convention and parameter names, following
``shared/MAVLINK.md``.

This module owns the vehicle's state, its telemetry streams (schedule and encoding) and the
dispatch of inbound messages; the handlers live in ``sitl.vehicle_commands`` (commands, modes,
parameters) and ``sitl.vehicle_flight`` (setpoints, phases, failsafes), the value types in
``sitl.vehicle_types`` and the many-vehicle encoder in ``sitl.telemetry_batch``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .dynamics import MODE_ACCEL, MODE_POSITION, MODE_VELOCITY, Airframe
from .flavours import (_PREARM, _SENSORS, DEFAULT_INTERVALS_S, FLAVOURS, GUIDED, HOLD, LAND, NEEDS_POSITION,
                       STREAM_GROUPS, stream_param_names)
from .vehicle_commands import CommandsMixin
from .vehicle_flight import FlightMixin, _Setpoint
from .vehicle_types import Kinematics, VehicleConfig, ned_to_global

__all__ = ["MavVehicle", "Counters"]

M = mavlink


@dataclass
class Counters:
    messages_in: int = 0
    bad_datagrams: int = 0
    ignored_other_system: int = 0
    bad_setpoints: int = 0
    commands: int = 0
    commands_refused: int = 0
    failsafe_brake: int = 0
    failsafe_land: int = 0


class MavVehicle(CommandsMixin, FlightMixin):
    """The autopilot of vehicle ``cfg.sysid``; see the module docstring."""

    def __init__(self, cfg: VehicleConfig, airframe: Airframe, start_ned_m: np.ndarray, *, start_wall_s: float,
                 unix_epoch_s: float) -> None:
        self.cfg = cfg
        self.flavour = FLAVOURS[cfg.flavour]
        self.airframe = airframe
        self.mav = mavlink.MAVLink(None, srcSystem=cfg.sysid, srcComponent=1)
        self.armed = False
        self.mode = GUIDED if cfg.flavour == "ardupilot" else HOLD
        self.landed_state = M.MAV_LANDED_STATE_ON_GROUND
        self.home_ned_m = np.asarray(start_ned_m, np.float64).copy()
        self.hold_ned_m = self.home_ned_m.copy()
        self.hold_yaw_rad = 0.0
        self.takeoff_target_m: float | None = None
        self.setpoint: _Setpoint | None = None
        self.last_offboard_sp_s: float | None = None  # latest setpoint that controls something (PX4 rule)
        self.takeoff_abort = False  # PX4: a take-off towards an unreachable lat/lon
        self.braking = False
        self.t_now_s = 0.0  # simulated time of the latest call in (estimator readiness)
        self.unasked_s = dict(self.flavour.unasked_s)
        self.interval_override: dict[int, float] = {}  # SET_MESSAGE_INTERVAL (0: off)
        self.intervals_s: dict[int, float] = {}
        self.next_due_s = {k: 0.0 for k in DEFAULT_INTERVALS_S}
        self._next_any_due_s = 0.0  # earliest of next_due_s over the streams on (-inf: look again)
        self.stream_phase_s: float | None = None
        """Offset (simulated s) of this vehicle's stream schedule on its interval grid; the real-time
        server staggers vehicles across physics ticks with it, so that 250 vehicles' telemetry does
        not all leave on one tick. None: a stream runs from the moment it is on (and re-bases there)."""
        self.last_heard_wall_s: float | None = None
        self.next_heartbeat_wall_s = start_wall_s
        self.unix_epoch_s = unix_epoch_s
        self.pending: list[bytes] = []
        self.counters = Counters()
        self.collided = False
        self.params = self._initial_params()
        self._refresh_streams()

    # ---- small helpers ----------------------------------------------------------------

    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    # ---- streams ------------------------------------------------------------------------

    @property
    def estimator_ready(self) -> bool:
        return self.t_now_s >= self.cfg.estimator_ready_s

    def stream_rate_hz(self, group: str) -> float:
        """ArduPilot: the stream rate of ``group`` on this vehicle's port."""
        return self.params.get(stream_param_names(self.cfg.serial_port, group)[0], 0.0)

    def set_default_interval(self, msg_id: int, interval_s: float) -> None:
        """Change the rate of a message the flavour streams unasked (the server's --telemetry-hz);
        one it does not stream unasked stays off until a client asks."""
        if msg_id in self.unasked_s:
            self.unasked_s[msg_id] = interval_s
            self._refresh_streams()

    def _refresh_streams(self) -> None:
        eff = {}
        for msg_id in DEFAULT_INTERVALS_S:
            if msg_id in self.interval_override:
                eff[msg_id] = self.interval_override[msg_id]
                continue
            interval = self.unasked_s.get(msg_id, 0.0)
            if self.flavour.name == "ardupilot":
                rates = [self.stream_rate_hz(g) for g, (_sid, ids) in STREAM_GROUPS.items() if msg_id in ids]
                rate = max(rates, default=0.0)
                if rate > 0:
                    interval = 1.0 / rate
            eff[msg_id] = interval
        for msg_id, interval in eff.items():
            if interval > 0 and self.intervals_s.get(msg_id, 0.0) <= 0:
                self.next_due_s[msg_id] = 0.0  # newly on: due at once
        self.intervals_s = eff
        self._next_any_due_s = -math.inf

    @property
    def airborne(self) -> bool:
        return self.landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING)

    @property
    def link_alive(self) -> bool:
        return self.last_heard_wall_s is not None

    def _statustext(self, severity: int, text: str) -> None:
        self.pending.append(self._pack(self.mav.statustext_encode(severity, text.encode()[:50])))

    # ---- telemetry ----------------------------------------------------------------------

    def heartbeat(self) -> bytes:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.mode == LAND and self.counters.failsafe_land and self.armed:
            status = M.MAV_STATE_CRITICAL
        return self._pack(self.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.flavour.autopilot, base,
                                                    self.flavour.custom_mode(self.mode), status, 3))

    def _message(self, msg_id: int, t_sim_s: float, kin: Kinematics):
        boot_ms = int(t_sim_s * 1000) & 0xFFFFFFFF
        if msg_id in NEEDS_POSITION and not self.estimator_ready:
            return None
        p, v, a = kin.pos_ned_m, kin.vel_ned_m_s, kin.accel_ned_m_s2
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return self.mav.local_position_ned_encode(boot_ms, *map(float, p), *map(float, v))
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            # a multirotor tilts into its horizontal acceleration
            c, s = math.cos(kin.yaw_rad), math.sin(kin.yaw_rad)
            fwd, right = c * a[0] + s * a[1], -s * a[0] + c * a[1]
            g = 9.80665
            return self.mav.attitude_encode(boot_ms, math.atan2(right, g), -math.atan2(fwd, g), float(kin.yaw_rad),
                                            0.0, 0.0, 0.0)
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt, rel = ned_to_global(self.cfg, p)
            hdg = int(round(math.degrees(kin.yaw_rad) % 360 * 100))
            return self.mav.global_position_int_encode(boot_ms, lat, lon, alt, rel, *(int(round(x * 100)) for x in v), hdg)
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt, _ = ned_to_global(self.cfg, p)
            speed = int(round(math.hypot(v[0], v[1]) * 100))
            cog = int(round(math.degrees(math.atan2(v[1], v[0])) % 360 * 100)) if speed else 0
            return self.mav.gps_raw_int_encode(int(t_sim_s * 1e6), M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120,
                                               speed, cog, 14)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS & ~(0 if self.estimator_ready else M.MAV_SYS_STATUS_SENSOR_GPS)
            health |= _PREARM if self.armable() else 0
            return self.mav.sys_status_encode(_SENSORS | _PREARM, _SENSORS | _PREARM, health, 200, 12600, 1000, 95,
                                              0, 0, 0, 0, 0, 0)
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return self.mav.system_time_encode(int((self.unix_epoch_s + t_sim_s) * 1e6), boot_ms)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt, _ = ned_to_global(self.cfg, self.home_ned_m)
            return self.mav.home_position_encode(lat, lon, alt - int(round(-self.home_ned_m[2] * 1000)),
                                                 *map(float, self.home_ned_m), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                 int(t_sim_s * 1e6))
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
            version = (4 << 24) | (5 << 16) | (0 << 8) | 255 if self.flavour.name == "ardupilot" else (1 << 24) | (15 << 16) | 255
            return self.mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                     self.cfg.sysid)
        if msg_id == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED and self.setpoint is not None:
            sp = self.setpoint
            vals = [0.0] * 9
            off = {MODE_POSITION: 0, MODE_VELOCITY: 3, MODE_ACCEL: 6}[sp.kind]
            vals[off:off + 3] = list(map(float, sp.vec_ned))
            mask = {MODE_POSITION: 0x0DF8, MODE_VELOCITY: 0x0DC7, MODE_ACCEL: 0x0C3F}[sp.kind]
            return self.mav.position_target_local_ned_encode(boot_ms, M.MAV_FRAME_LOCAL_NED, mask, *vals,
                                                             float(sp.yaw_rad or 0.0), 0.0)
        return None

    def periodic(self, t_sim_s: float, now_wall_s: float, kin: Kinematics, *, connected: bool) -> list[bytes]:
        """Telemetry due at ``t_sim_s`` (and the wall-clock heartbeat). Empty when nobody listens."""
        out = self.pending_and_heartbeat(t_sim_s, now_wall_s)
        if not connected:
            return out
        for msg_id in self.due_streams(t_sim_s):
            msg = self._message(msg_id, t_sim_s, kin)
            if msg is not None:
                out.append(self._pack(msg))
        return out

    def pending_and_heartbeat(self, t_sim_s: float, now_wall_s: float) -> list[bytes]:
        """What :meth:`periodic` sends before the streams: queued output, the 1 Hz heartbeat."""
        self.t_now_s = t_sim_s
        out, self.pending = self.pending, []
        if now_wall_s >= self.next_heartbeat_wall_s:
            # 1 Hz in wall time: clients drop a system after ~3 s of wall time without one
            self.next_heartbeat_wall_s = max(self.next_heartbeat_wall_s + 1.0, now_wall_s + 0.5)
            out.append(self.heartbeat())
        return out

    def due_streams(self, t_sim_s: float) -> list[int]:
        """Ids of the streamed messages due at ``t_sim_s``, in sending order; their schedules advance.
        (A message that needs a position estimate is due, and skipped, before there is one.)"""
        if t_sim_s + 1e-9 < self._next_any_due_s:
            return []  # the common tick: nothing due (checked once, not per message)
        out, nxt = [], math.inf
        phase = self.stream_phase_s
        for msg_id, interval in self.intervals_s.items():
            if interval <= 0:
                continue
            due = self.next_due_s.get(msg_id, 0.0)
            if t_sim_s + 1e-9 >= due:
                due = due + interval
                if due < t_sim_s + 0.5 * interval:  # fell behind (or newly on): re-base, never burst
                    due = t_sim_s + 0.5 * interval
                if phase is not None:  # onto this vehicle's own phase grid (a no-op once on it)
                    due = phase + math.ceil((due - phase) / interval - 1e-6) * interval
                self.next_due_s[msg_id] = due
                out.append(msg_id)
            nxt = min(nxt, due)
        self._next_any_due_s = nxt
        return out

    # ---- inbound ---------------------------------------------------------------------------

    def handle(self, msg, t_sim_s: float, now_wall_s: float, kin: Kinematics) -> list[bytes]:
        """Process one decoded message from a peer; returns replies (pending output included)."""
        self.counters.messages_in += 1
        self.t_now_s = t_sim_s
        self.last_heard_wall_s = now_wall_s
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.cfg.sysid):
            self.counters.ignored_other_system += 1
            return self._flush()
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is not None:
            handler(self, msg, t_sim_s, kin)
        return self._flush()

    def _flush(self) -> list[bytes]:
        out, self.pending = self.pending, []
        return out


_HANDLERS = {
    "COMMAND_LONG": MavVehicle._on_command,
    "COMMAND_INT": MavVehicle._on_command,
    "SET_MODE": MavVehicle._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": MavVehicle._on_setpoint,
    "PARAM_REQUEST_LIST": MavVehicle._on_param_request_list,
    "PARAM_REQUEST_READ": MavVehicle._on_param_request_read,
    "PARAM_SET": MavVehicle._on_param_set,
    "REQUEST_DATA_STREAM": MavVehicle._on_request_data_stream,
    "TIMESYNC": MavVehicle._on_timesync,
    "FILE_TRANSFER_PROTOCOL": MavVehicle._on_ftp,
}
