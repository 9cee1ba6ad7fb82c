"""One simulated autopilot as MAVLink sees it: modes, arming, commands, parameters, telemetry.

Transport-free: a :class:`MavVehicle` takes decoded pymavlink messages and returns packed
bytes to send back; sockets and clocks live in ``sitl.server``. The physics of all vehicles
is stepped in one batch by the server; a vehicle only turns its flight state into one row
of setpoints (:meth:`MavVehicle.control`) and reads its kinematics back.

Two flavours share one state machine and differ in data (tables below): mode numbers, the
DO_SET_MODE parameter convention, the take-off convention and parameter names, following
``shared/MAVLINK.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .authorise import command_params_refusal, settle_disarmed
from .dynamics import MODE_ACCEL, MODE_IDLE, MODE_POSITION, MODE_VELOCITY, Airframe

__all__ = [
    "FLAVOURS",
    "Flavour",
    "VehicleConfig",
    "Kinematics",
    "ControlRow",
    "MavVehicle",
    "ned_to_global",
    "COMPANION_COMPONENT_ID",
]

M = mavlink
COMPANION_COMPONENT_ID = 191
EARTH_RADIUS_M = 6_378_137.0
FORCE_DISARM_MAGIC = 21196
FTP_OPCODE_NAK = 129
FTP_ERR_FILE_NOT_FOUND = 10

# Internal navigation modes; each flavour maps them to its own custom_mode numbers.
GUIDED, HOLD, LAND, RTL, BRAKE, TAKEOFF, STABILIZE = "GUIDED", "HOLD", "LAND", "RTL", "BRAKE", "TAKEOFF", "STABILIZE"

# Sensor bits for SYS_STATUS: gyro, accel, mag, baro, GPS, angular rate, attitude, yaw,
# z/altitude control, xy control, motor outputs, AHRS, pre-arm check.
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK  # 0x10000000


@dataclass(frozen=True)
class Flavour:
    """What differs between ArduPilot and PX4 on the wire, as data."""

    name: str
    autopilot: int
    modes: dict  # internal mode -> custom_mode
    # parameter name -> (VehicleConfig / Airframe field, scale from param units to SI, min, max)
    params: dict
    takeoff_param: str  # the parameter that gives the take-off altitude when param7 is NaN
    unasked_s: dict  # message id -> interval (s) streamed before anyone asks (the rest: stream rates)
    estimator_delay_s: float  # boot to a position estimate (EKF using GPS), realistic default

    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def mode_from_custom(self, custom: int) -> str | None:
        for k, v in self.modes.items():
            if v == custom:
                return k
        return None


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


FLAVOURS: dict[str, Flavour] = {
    "ardupilot": Flavour(
        name="ardupilot", autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        modes={STABILIZE: 0, GUIDED: 4, HOLD: 5, RTL: 6, LAND: 9, BRAKE: 17},  # HOLD = LOITER
        params={
            "WPNAV_SPEED": ("max_speed_m_s", 0.01, 10.0, 2000.0),      # cm/s
            "WPNAV_ACCEL": ("max_accel_m_s2", 0.01, 50.0, 1000.0),     # cm/s/s
            "PILOT_SPEED_UP": ("max_climb_m_s", 0.01, 50.0, 500.0),
            "LAND_SPEED": ("max_descent_m_s", 0.01, 30.0, 200.0),
            "GUID_TIMEOUT": ("setpoint_timeout_s", 1.0, 0.1, 5.0),
            "FS_GCS_TIMEOUT": ("link_timeout_s", 1.0, 2.0, 120.0),
            "TKOFF_ALT": ("takeoff_alt_m", 1.0, 0.5, 50.0),
            "SYSID_THISMAV": ("sysid", 1.0, 1.0, 255.0),   # ArduPilot <= 4.6
            "MAV_SYSID": ("sysid", 1.0, 1.0, 255.0),       # ArduPilot 4.7 / master
            # GCS system-id enforcement, ArduCopter 4.5 names (sitl.authorise)
            "SYSID_ENFORCE": ("sysid_enforce", 1.0, 0.0, 1.0),
            "SYSID_MYGCS": ("gcs_sysid", 1.0, 1.0, 255.0),
        },
        takeoff_param="TKOFF_ALT",
        # ArduCopter with stream rates 0 sends HEARTBEAT (and TIMESYNC, GPS_GLOBAL_ORIGIN) and
        # HOME_POSITION once home is set; everything else waits for SRn_*/MAVn_* stream rates,
        # REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL
        unasked_s={M.MAVLINK_MSG_ID_HOME_POSITION: 5.0},
        estimator_delay_s=40.0),  # ArduCopter SITL with copter.parm: EKF uses GPS ~40 s after boot
    "px4": Flavour(
        name="px4", autopilot=M.MAV_AUTOPILOT_PX4,
        # PX4: main mode << 16 | sub mode << 24. POSCTL 3, AUTO 4 (TAKEOFF 2, LOITER 3, RTL 5, LAND 6), OFFBOARD 6
        modes={STABILIZE: _px4(3), GUIDED: _px4(6), HOLD: _px4(4, 3), TAKEOFF: _px4(4, 2), RTL: _px4(4, 5),
               LAND: _px4(4, 6)},
        params={
            "MPC_XY_VEL_MAX": ("max_speed_m_s", 1.0, 0.1, 20.0),
            "MPC_ACC_HOR": ("max_accel_m_s2", 1.0, 0.5, 10.0),
            "MPC_Z_VEL_MAX_UP": ("max_climb_m_s", 1.0, 0.5, 8.0),
            "MPC_Z_VEL_MAX_DN": ("max_descent_m_s", 1.0, 0.3, 4.0),
            "COM_OF_LOSS_T": ("setpoint_timeout_s", 1.0, 0.1, 60.0),
            "COM_DL_LOSS_T": ("link_timeout_s", 1.0, 2.0, 300.0),
            "MIS_TAKEOFF_ALT": ("takeoff_alt_m", 1.0, 0.5, 50.0),
            "MAV_SYS_ID": ("sysid", 1.0, 1.0, 255.0),
        },
        takeoff_param="MIS_TAKEOFF_ALT",
        # PX4's onboard MAVLink mode streams these unasked (faster, for some, than here)
        unasked_s={M.MAVLINK_MSG_ID_SYS_STATUS: 0.2, M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
                   M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
                   M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
                   M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_HOME_POSITION: 2.0},
        estimator_delay_s=5.0),  # PX4 SIH: ready for take-off ~5 s after start
}

# ArduPilot stream groups (GCS_Mavlink.cpp of ArduCopter) as far as this simulator sends
# their messages; the group's rate (Hz) comes from the stream-rate parameter of the port:
# SRn_<name> up to ArduPilot 4.6, MAV(n+1)_<name> since (SERIAL2 = SR2 = MAV3).
STREAM_GROUPS = {
    "RAW_SENS": (M.MAV_DATA_STREAM_RAW_SENSORS, ()),
    "EXT_STAT": (M.MAV_DATA_STREAM_EXTENDED_STATUS, (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                                     M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)),
    "RC_CHAN": (M.MAV_DATA_STREAM_RC_CHANNELS, ()),
    "RAW_CTRL": (M.MAV_DATA_STREAM_RAW_CONTROLLER, ()),
    "POSITION": (M.MAV_DATA_STREAM_POSITION, (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                              M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)),
    "EXTRA1": (M.MAV_DATA_STREAM_EXTRA1, (M.MAVLINK_MSG_ID_ATTITUDE,)),
    "EXTRA2": (M.MAV_DATA_STREAM_EXTRA2, ()),
    "EXTRA3": (M.MAV_DATA_STREAM_EXTRA3, (M.MAVLINK_MSG_ID_SYSTEM_TIME,)),
    "PARAMS": (10, ()),
    "ADSB": (11, ()),
}
STREAM_PORTS = (0, 1, 2)  # SERIAL0..2; the simulator's one link per vehicle is VehicleConfig.serial_port


def stream_param_names(port: int, group: str) -> tuple[str, str]:
    """(current name, ArduPilot <= 4.6 name) of one stream-rate parameter."""
    return f"MAV{port + 1}_{group}", f"SR{port}_{group}"


for _port in STREAM_PORTS:
    for _g in STREAM_GROUPS:
        for _name in stream_param_names(_port, _g):
            FLAVOURS["ardupilot"].params[_name] = (f"stream:{_port}:{_g}", 1.0, 0.0, 50.0)

# The physical limits a parameter can change live on the Airframe.
_AIRFRAME_FIELDS = ("max_speed_m_s", "max_accel_m_s2", "max_climb_m_s", "max_descent_m_s")


@dataclass(frozen=True)
class VehicleConfig:
    sysid: int
    flavour: str = "ardupilot"
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    setpoint_timeout_s: float = 1.0
    """Offboard/guided setpoints older than this: brake and hold. PX4: COM_OF_LOSS_T, which
    decides both OFFBOARD entry (the latest setpoint younger than this) and its loss;
    ArduPilot: GUID_TIMEOUT."""
    link_timeout_s: float = 5.0
    """No message at all from any controller for this long while flying: land."""
    takeoff_alt_m: float = 5.0
    estimator_delay_s: float | None = None
    """Simulated s from boot until the estimator has a position (LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT, HOME_POSITION, GPS health and the pre-arm bit); None: the flavour's
    realistic figure (ArduPilot 40 s, PX4 5 s)."""
    serial_port: int = 2
    """ArduPilot: the SERIALn port this link stands for (its SRn_* / MAV(n+1)_* stream rates)."""
    sysid_enforce: float = 0.0
    """ArduPilot SYSID_ENFORCE: 1 = obey only the GCS system id and our own (sitl.authorise)."""
    gcs_sysid: float = 255.0
    """ArduPilot SYSID_MYGCS: the ground station's system id."""

    def __post_init__(self) -> None:
        if self.flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {sorted(FLAVOURS)}, got {self.flavour!r}")
        if not 1 <= self.sysid <= 250:
            raise ValueError(f"sysid must be in 1..250, got {self.sysid}")
        if not self.link_timeout_s > self.setpoint_timeout_s > 0:
            raise ValueError("need link_timeout_s > setpoint_timeout_s > 0")
        if self.estimator_delay_s is not None and not 0 <= self.estimator_delay_s <= 600:
            raise ValueError(f"estimator_delay_s must be in 0..600 s, got {self.estimator_delay_s}")
        if self.serial_port not in STREAM_PORTS:
            raise ValueError(f"serial_port must be one of {STREAM_PORTS}, got {self.serial_port}")

    @property
    def estimator_ready_s(self) -> float:
        d = self.estimator_delay_s
        return FLAVOURS[self.flavour].estimator_delay_s if d is None else d


@dataclass
class Kinematics:
    """One vehicle's truth as read from the batched physics."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    yaw_rad: float


@dataclass
class ControlRow:
    mode: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    yaw_rad: float


def global_to_ned(cfg: VehicleConfig, lat_deg: float, lon_deg: float) -> np.ndarray:
    """North, east (m) of a latitude/longitude from home (flat earth; far points are far)."""
    n = math.radians(lat_deg - cfg.home_lat_deg) * EARTH_RADIUS_M
    e = math.radians(lon_deg - cfg.home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(cfg.home_lat_deg))
    return np.array([n, e])


def ned_to_global(cfg: VehicleConfig, pos_ned_m: np.ndarray) -> tuple[int, int, int, int]:
    """(lat e7, lon e7, alt AMSL mm, relative alt mm) for a local NED position (flat earth)."""
    lat = cfg.home_lat_deg + math.degrees(pos_ned_m[0] / EARTH_RADIUS_M)
    lon = cfg.home_lon_deg + math.degrees(pos_ned_m[1] / (EARTH_RADIUS_M * math.cos(math.radians(cfg.home_lat_deg))))
    rel_mm = int(round(-pos_ned_m[2] * 1000))
    return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(cfg.home_alt_m * 1000)) + rel_mm, rel_mm


# The telemetry this simulator can stream, with the interval (s) SET_MESSAGE_INTERVAL's
# "default rate" (interval 0) restores where the flavour has no rate of its own for it.
DEFAULT_INTERVALS_S = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
}
# Messages that exist only once the estimator has a position (and home is set).
NEEDS_POSITION = _NEEDS_POSITION = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                    M.MAVLINK_MSG_ID_HOME_POSITION)
PX4_TAKEOFF_REACH_M = 1000.0
"""PX4 NAV_TAKEOFF with a finite param5/param6 takes off towards that latitude/longitude; one
farther than this (e.g. 0, 0: what a client sending zeros for "here" asks for) is not flown:
the vehicle rises ~0.5 m, sinks back and is disarmed, as PX4 SIH SITL was seen to do."""


@dataclass
class _Setpoint:
    kind: int               # MODE_POSITION / MODE_VELOCITY / MODE_ACCEL
    vec_ned: np.ndarray     # position, velocity or acceleration, NED
    z_hold_m: float         # altitude to hold when z is not commanded
    yaw_rad: float | None
    t_sim_s: float
    hold_z: bool = False    # PX4 per-axis setpoint: altitude from z_hold_m, not from the vector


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


class MavVehicle:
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

    def _initial_params(self) -> dict[str, float]:
        out = {}
        for name, (fld, scale, _lo, _hi) in self.flavour.params.items():
            if fld.startswith("stream:"):
                out[name] = 0.0  # stock stream rates: nothing until a client asks
                continue
            src = self.airframe if fld in _AIRFRAME_FIELDS else self.cfg
            out[name] = float(getattr(src, fld)) / scale
        return out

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

    def _set_param(self, name: str, value: float) -> bool:
        spec = self.flavour.params.get(name)
        if spec is None or not math.isfinite(value):
            return False
        fld, scale, lo, hi = spec
        if not lo <= value <= hi:
            return False
        if fld.startswith("stream:"):
            _, port, group = fld.split(":")
            for n in stream_param_names(int(port), group):  # one value, both names
                self.params[n] = float(value)
            self._refresh_streams()
            return True
        if fld == "sysid":
            return value == self.cfg.sysid  # changing identity live would orphan the link
        self.params[name] = float(value)
        si = value * scale
        if fld in _AIRFRAME_FIELDS:
            self.airframe = replace(self.airframe, **{fld: si})
        else:
            try:
                self.cfg = replace(self.cfg, **{fld: si})
            except ValueError:
                self.params[name] = float(getattr(self.cfg, fld)) / scale
                return False
        return True

    @property
    def airborne(self) -> bool:
        return self.landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING)

    @property
    def link_alive(self) -> bool:
        return self.last_heard_wall_s is not None

    def _statustext(self, severity: int, text: str) -> None:
        self.pending.append(self._pack(self.mav.statustext_encode(severity, text.encode()[:50])))

    def _set_mode(self, mode: str, kin: Kinematics) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self.braking = False
        if mode in (HOLD, BRAKE) or (mode == GUIDED and self.setpoint is None):
            self.hold_ned_m = kin.pos_ned_m.copy()
            self.hold_yaw_rad = kin.yaw_rad
        if mode == GUIDED:
            self.setpoint = None  # a fresh GUIDED/OFFBOARD session starts from a hold
            self.hold_ned_m = kin.pos_ned_m.copy()
        if mode in (LAND, RTL) and self.airborne:
            self.landed_state = M.MAV_LANDED_STATE_LANDING if mode == LAND else M.MAV_LANDED_STATE_IN_AIR
        self.pending.append(self.heartbeat())  # clients read the new mode from the next heartbeat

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
        if msg_id in _NEEDS_POSITION and not self.estimator_ready:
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

    # ---- flight logic ----------------------------------------------------------------------

    def armable(self) -> bool:
        return self.estimator_ready and not self.armed and not self.airborne and self.mode not in (LAND, RTL)

    def control(self, t_sim_s: float, now_wall_s: float, kin: Kinematics) -> ControlRow:
        """This vehicle's setpoint row for the next physics step; runs failsafes and phases."""
        self.t_now_s = t_sim_s
        z = np.zeros(3)
        if not self.armed:
            settle_disarmed(self, float(kin.pos_ned_m[2]))  # a forced disarm must not leave it "airborne" for good
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        self._failsafes(t_sim_s, now_wall_s, kin)
        if self.landed_state == M.MAV_LANDED_STATE_ON_GROUND and self.takeoff_target_m is None:
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        if self.takeoff_target_m is not None:
            target = np.array([self.hold_ned_m[0], self.hold_ned_m[1], -self.takeoff_target_m])
            if abs(kin.pos_ned_m[2] - target[2]) < 0.1:
                self.takeoff_target_m = None
                self.landed_state = M.MAV_LANDED_STATE_IN_AIR
                self.hold_ned_m = target
                if self.takeoff_abort:
                    self.hold_ned_m = kin.pos_ned_m.copy()
                    self._set_mode(LAND, kin)  # sinks back; disarmed on the ground
                    return self._descend_or_return(kin)
                if self.mode == TAKEOFF:
                    self._set_mode(HOLD, kin)
                self._statustext(M.MAV_SEVERITY_INFO, "Takeoff complete")
            return ControlRow(MODE_POSITION, target, z, z.copy(), self.hold_yaw_rad)
        if self.mode in (LAND, RTL):
            return self._descend_or_return(kin)
        if self.mode == GUIDED and self.setpoint is not None and not self.braking:
            sp = self.setpoint
            yaw = self.hold_yaw_rad if sp.yaw_rad is None else sp.yaw_rad
            pos = np.array([kin.pos_ned_m[0], kin.pos_ned_m[1], sp.z_hold_m])
            if sp.kind == MODE_POSITION:
                return ControlRow(MODE_POSITION, sp.vec_ned.copy(), z, z.copy(), yaw)
            if sp.kind == MODE_VELOCITY:
                vel = sp.vec_ned.copy()
                if sp.hold_z:
                    vel[2] = (sp.z_hold_m - kin.pos_ned_m[2]) * self.airframe.pos_gain_per_s
                return ControlRow(MODE_VELOCITY, pos, vel, z.copy(), yaw)
            return ControlRow(MODE_ACCEL, pos, z, sp.vec_ned.copy(), yaw)
        return ControlRow(MODE_POSITION, self.hold_ned_m.copy(), z, z.copy(), self.hold_yaw_rad)

    def _descend_or_return(self, kin: Kinematics) -> ControlRow:
        z = np.zeros(3)
        if self.mode == RTL:
            home = np.array([self.home_ned_m[0], self.home_ned_m[1], min(kin.pos_ned_m[2], -2.0)])
            if np.hypot(*(kin.pos_ned_m[:2] - home[:2])) > 0.3:
                return ControlRow(MODE_POSITION, home, z, z.copy(), self.hold_yaw_rad)
            self.hold_ned_m = home
            self.landed_state = M.MAV_LANDED_STATE_LANDING
        if kin.pos_ned_m[2] > -0.05:  # touchdown: both stacks disarm after landing
            self.landed_state = M.MAV_LANDED_STATE_ON_GROUND
            self.armed = False
            self.setpoint = None
            self._statustext(M.MAV_SEVERITY_INFO, "Disarmed by auto preflight disarming" if self.takeoff_abort
                             else "Landed, disarmed")
            self.takeoff_abort = False
            self.pending.append(self.heartbeat())
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        self.landed_state = M.MAV_LANDED_STATE_LANDING
        vel = np.array([0.0, 0.0, self.airframe.max_descent_m_s])
        pos = np.array([self.hold_ned_m[0], self.hold_ned_m[1], 0.0])
        # horizontal position hold while descending: velocity from the position error
        vel[:2] = (pos[:2] - kin.pos_ned_m[:2]) * self.airframe.pos_gain_per_s
        return ControlRow(MODE_VELOCITY, pos, vel, z, self.hold_yaw_rad)

    def _failsafes(self, t_sim_s: float, now_wall_s: float, kin: Kinematics) -> None:
        if not self.airborne or self.mode in (LAND, RTL):
            return
        if self.last_heard_wall_s is not None and now_wall_s - self.last_heard_wall_s > self.cfg.link_timeout_s:
            self.counters.failsafe_land += 1
            self.hold_ned_m = kin.pos_ned_m.copy()
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe: link lost, landing")
            self._set_mode(LAND, kin)
            return
        sp = self.setpoint
        if self.mode == GUIDED and sp is not None and not self.braking and t_sim_s - sp.t_sim_s > self.cfg.setpoint_timeout_s:
            self.counters.failsafe_brake += 1
            self.hold_ned_m = kin.pos_ned_m.copy()
            self.hold_ned_m[2] = sp.z_hold_m if sp.kind != MODE_POSITION else sp.vec_ned[2]
            self.hold_yaw_rad = kin.yaw_rad
            self._statustext(M.MAV_SEVERITY_WARNING, "Setpoint timeout: brake and hold")
            if self.flavour.name == "px4":
                self._set_mode(HOLD, kin)  # PX4 leaves OFFBOARD on setpoint loss
            else:
                self.braking = True        # ArduPilot stays in GUIDED and stops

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

    def _ack(self, msg, command: int, result: int) -> None:
        if result != M.MAV_RESULT_ACCEPTED:
            self.counters.commands_refused += 1
        self.pending.append(self._pack(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                                   msg.get_srcComponent())))

    def _on_command(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        self.counters.commands += 1
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]  # x, y: deg E7
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        before = len(self.pending)
        refusal = command_params_refusal(int(msg.command), [float(x) for x in p])
        result = refusal if refusal is not None else self._command(int(msg.command), p, t_sim_s, kin)
        self._ack(msg, msg.command, result)
        # the ACK goes first, then whatever the command produced (the requested message)
        self.pending.insert(before, self.pending.pop())

    def _command(self, cmd: int, p: list[float], t_sim_s: float, kin: Kinematics) -> int:
        R = M
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                if self.armed:
                    return R.MAV_RESULT_ACCEPTED  # idempotent under retries
                if not self.armable():
                    if not self.estimator_ready:
                        self._statustext(R.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate"
                                         if self.flavour.name == "ardupilot" else "Arming denied: no position estimate")
                    return R.MAV_RESULT_FAILED
                self.armed = True
                self.hold_ned_m = kin.pos_ned_m.copy()
                self.hold_yaw_rad = kin.yaw_rad
                self._statustext(R.MAV_SEVERITY_INFO, "Armed")
                self.pending.append(self.heartbeat())
                return R.MAV_RESULT_ACCEPTED
            if p[0] == 0:
                if not self.armed:
                    return R.MAV_RESULT_ACCEPTED
                if self.airborne and int(p[1]) != FORCE_DISARM_MAGIC:
                    return R.MAV_RESULT_DENIED
                self.armed, self.takeoff_target_m, self.setpoint = False, None, None
                self.pending.append(self.heartbeat())
                return R.MAV_RESULT_ACCEPTED
            return R.MAV_RESULT_DENIED
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], kin, lat_deg=p[4], lon_deg=p[5])
        if cmd == R.MAV_CMD_NAV_LAND:
            if not self.armed:
                return R.MAV_RESULT_DENIED
            self.hold_ned_m = kin.pos_ned_m.copy()
            self._set_mode(LAND, kin)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                return R.MAV_RESULT_DENIED
            self._set_mode(RTL, kin)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_SET_MODE:
            if self.flavour.name == "px4":
                if not (math.isfinite(p[1]) and math.isfinite(p[2])):
                    return R.MAV_RESULT_DENIED
                custom = _px4(int(p[1]), int(p[2]))
            else:
                if not math.isfinite(p[1]):
                    return R.MAV_RESULT_DENIED
                custom = int(p[1])
            return self._request_mode(custom, t_sim_s, kin)
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return R.MAV_RESULT_DENIED
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in DEFAULT_INTERVALS_S:
                return R.MAV_RESULT_UNSUPPORTED
            if interval_us < -1:
                return R.MAV_RESULT_DENIED
            if interval_us == -1:
                self.interval_override[msg_id] = 0.0
            elif interval_us == 0:
                self.interval_override.pop(msg_id, None)  # back to the flavour's own rate
            else:
                self.interval_override[msg_id] = max(interval_us * 1e-6, 0.002)
            self._refresh_streams()
            self.next_due_s[msg_id] = t_sim_s
            self._next_any_due_s = -math.inf
            return R.MAV_RESULT_ACCEPTED
        if cmd in (R.MAV_CMD_REQUEST_MESSAGE, R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, R.MAV_CMD_GET_HOME_POSITION):
            msg_id = {R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: R.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                      R.MAV_CMD_GET_HOME_POSITION: R.MAVLINK_MSG_ID_HOME_POSITION}.get(cmd, p[0])
            if not math.isfinite(msg_id):
                return R.MAV_RESULT_DENIED
            msg = self._message(int(msg_id), t_sim_s, kin)
            if msg is None:
                # known but not available yet (no position estimate, no home): FAILED
                return R.MAV_RESULT_FAILED if int(msg_id) in _NEEDS_POSITION else R.MAV_RESULT_UNSUPPORTED
            self.pending.append(self._pack(msg))
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED

    def _takeoff(self, alt_param: float, kin: Kinematics, *, lat_deg: float = math.nan,
                 lon_deg: float = math.nan) -> int:
        R = M
        px4 = self.flavour.name == "px4"
        if not self.armed:
            return R.MAV_RESULT_DENIED
        alt = self.cfg.takeoff_alt_m if math.isnan(alt_param) else alt_param
        if not (math.isfinite(alt) and 0.5 <= alt <= 100.0):
            return R.MAV_RESULT_DENIED
        if self.takeoff_target_m is not None:
            if px4 or kin.pos_ned_m[2] > self.home_ned_m[2] - 0.25:
                return R.MAV_RESULT_ACCEPTED  # a retry of the take-off in progress
            return R.MAV_RESULT_FAILED  # ArduCopter: no take-off once off the ground (land_complete false)
        if self.airborne:
            return R.MAV_RESULT_DENIED if px4 else R.MAV_RESULT_FAILED
        if not px4 and self.mode != GUIDED:
            return R.MAV_RESULT_FAILED  # ArduCopter takes off from GUIDED
        self.hold_ned_m = kin.pos_ned_m.copy()
        self.hold_yaw_rad = kin.yaw_rad
        self.takeoff_abort = False
        if px4 and math.isfinite(lat_deg) and math.isfinite(lon_deg):
            # PX4 reads param5/param6 literally: a take-off towards that latitude/longitude
            # (only NaN means "here")
            ne = global_to_ned(self.cfg, lat_deg, lon_deg)
            if math.hypot(*(ne - kin.pos_ned_m[:2])) > PX4_TAKEOFF_REACH_M:
                self.takeoff_abort = True
                alt = 0.5
            else:
                self.hold_ned_m[:2] = ne
        self.takeoff_target_m = float(alt)
        self.landed_state = M.MAV_LANDED_STATE_TAKEOFF
        if px4:
            self._set_mode(TAKEOFF, kin)
        return R.MAV_RESULT_ACCEPTED

    def _request_mode(self, custom: int, t_sim_s: float, kin: Kinematics) -> int:
        mode = self.flavour.mode_from_custom(custom)
        if mode is None:
            return M.MAV_RESULT_DENIED
        if mode == self.mode:
            return M.MAV_RESULT_ACCEPTED
        if mode == GUIDED and self.flavour.name == "px4" and not self.offboard_available(t_sim_s):
            # PX4 (commander's offboardCheck): OFFBOARD is available while the latest offboard
            # setpoint that controls something is younger than COM_OF_LOSS_T; one is enough
            self._statustext(M.MAV_SEVERITY_WARNING, "Switching to Offboard is currently not available")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == TAKEOFF:
            return self._takeoff(float("nan"), kin)
        if mode in (LAND, RTL) and not self.airborne:
            return M.MAV_RESULT_DENIED
        keep_setpoint = self.setpoint if (mode == GUIDED and self.flavour.name == "px4") else None
        self._set_mode(mode, kin)
        if keep_setpoint is not None:
            self.setpoint = keep_setpoint  # PX4 flies the setpoint that was streaming
        return M.MAV_RESULT_ACCEPTED

    def offboard_available(self, t_sim_s: float) -> bool:
        t = self.last_offboard_sp_s
        return t is not None and t_sim_s - t <= self.cfg.setpoint_timeout_s

    def _on_set_mode(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        self._request_mode(int(msg.custom_mode), t_sim_s, kin)

    def _on_setpoint(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED) or mask & 512:
            self.counters.bad_setpoints += 1  # other frames, and force setpoints, are not supported
            return
        pos_used, vel_used, acc_used = (mask & 0x7) != 0x7, (mask & 0x38) != 0x38, (mask & 0x1C0) != 0x1C0
        z_only = None
        if self.flavour.name == "px4" and (mask & 0x3) == 0x3 and not mask & 0x4 and (vel_used or acc_used):
            # PX4 takes each axis on its own (NaN where ignored): north/east from the velocity or
            # acceleration, altitude from z. ArduPilot takes position as all three or none.
            z_only, pos_used = float(msg.z), False
        if pos_used:
            kind, vec = MODE_POSITION, np.array([msg.x, msg.y, msg.z], np.float64)
        elif vel_used:
            kind, vec = MODE_VELOCITY, np.array([msg.vx, msg.vy, msg.vz], np.float64)
        elif acc_used:
            kind, vec = MODE_ACCEL, np.array([msg.afx, msg.afy, msg.afz], np.float64)
        else:
            kind, vec = None, None
        yaw = None if mask & 1024 else float(msg.yaw)
        if (vec is not None and not np.all(np.isfinite(vec))) or (yaw is not None and not math.isfinite(yaw)):
            self.counters.bad_setpoints += 1
            return
        if kind is not None or yaw is not None:
            self.last_offboard_sp_s = t_sim_s
        if kind is None:
            if self.setpoint is not None and yaw is not None:
                self.setpoint.yaw_rad, self.setpoint.t_sim_s = yaw, t_sim_s
            return
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            c, s = math.cos(kin.yaw_rad), math.sin(kin.yaw_rad)
            vec = np.array([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2]])
        if kind == MODE_POSITION and frame != M.MAV_FRAME_LOCAL_NED:
            vec = vec + kin.pos_ned_m
        if self.setpoint is not None:
            z_hold = self.setpoint.z_hold_m
        elif self.takeoff_target_m is not None:
            z_hold = -self.takeoff_target_m  # a setpoint during the climb: hold the take-off altitude
        else:
            z_hold = float(kin.pos_ned_m[2])  # velocity/acceleration setpoints keep the current altitude
        if kind == MODE_POSITION:
            z_hold = float(vec[2])
        if z_only is not None:
            if not math.isfinite(z_only):
                self.counters.bad_setpoints += 1
                return
            z_hold = z_only
        if self.flavour.name == "ardupilot" and (self.mode != GUIDED or not self.armed):
            return  # ArduPilot ignores guided setpoints outside GUIDED
        self.setpoint = _Setpoint(kind, vec, z_hold, yaw, t_sim_s, hold_z=z_only is not None)
        if self.braking:
            self.braking = False
            self._statustext(M.MAV_SEVERITY_INFO, "Setpoint stream resumed")

    def _on_param_request_list(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        for i, name in enumerate(self.params):
            self.pending.append(self._param_value(name, i))

    def _param_value(self, name: str, index: int) -> bytes:
        return self._pack(self.mav.param_value_encode(name.encode(), self.params[name], M.MAV_PARAM_TYPE_REAL32,
                                                      len(self.params), index))

    def _on_param_request_read(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        names = list(self.params)
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.pending.append(self._param_value(names[msg.param_index], msg.param_index))
        elif name in self.params:
            self.pending.append(self._param_value(name, names.index(name)))

    def _on_param_set(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            return  # both stacks stay silent on unknown names; the client times out
        if not self._set_param(name, float(msg.param_value)):
            self._statustext(M.MAV_SEVERITY_WARNING, f"Param {name} out of range")
        self.pending.append(self._param_value(name, list(self.params).index(name)))

    def _on_request_data_stream(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        sid = msg.req_stream_id
        groups = [g for g, (gid, _ids) in STREAM_GROUPS.items() if sid in (gid, M.MAV_DATA_STREAM_ALL)]
        rate = 0.0 if msg.start_stop == 0 else float(min(msg.req_message_rate, 50))
        for g in groups:
            if self.flavour.name == "ardupilot":
                # ArduPilot sets the port's stream-rate parameter of the group
                for n in stream_param_names(self.cfg.serial_port, g):
                    self.params[n] = rate
            else:
                for msg_id in STREAM_GROUPS[g][1]:
                    self.interval_override[msg_id] = 1.0 / rate if rate > 0 else 0.0
        self._refresh_streams()

    def _on_timesync(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        if msg.tc1 == 0:
            self.pending.append(self._pack(self.mav.timesync_encode(int(t_sim_s * 1e9), msg.ts1)))

    def _on_ftp(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        # NAK every FTP request at once, so ground stations fall back to the PARAM protocol
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little") if len(req) >= 2 else 0
        session = req[2] if len(req) > 2 else 0
        req_opcode = req[3] if len(req) > 3 else 0
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2], reply[3], reply[4], reply[5] = session, FTP_OPCODE_NAK, 1, req_opcode
        reply[12] = FTP_ERR_FILE_NOT_FOUND
        self.pending.append(self._pack(self.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(),
                                                                              msg.get_srcComponent(), reply)))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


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


# ---- batched telemetry: one message type for many vehicles at once -----------------------------

_NP_CODES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
             "f": "<f4", "d": "<f8", "c": "S1"}


def _payload_dtype(msg_cls) -> np.dtype:
    """The packed little-endian wire layout of a pymavlink message class as a numpy dtype (fields in
    wire order, extensions included; arrays as sub-arrays, char arrays as bytes)."""
    import re
    fmt = msg_cls.unpacker.format
    codes = re.findall(r"(\d*)([a-zA-Z])", fmt.lstrip("<"))
    names = list(msg_cls.ordered_fieldnames)
    if len(codes) != len(names):
        raise ValueError(f"{msg_cls.msgname}: format {fmt!r} does not match {names}")
    formats = []
    for count, code in codes:
        k = int(count) if count else 1
        if code == "s":
            formats.append(f"S{k}")
        else:
            formats.append((_NP_CODES[code], (k,)) if k > 1 else _NP_CODES[code])
    return np.dtype({"names": names, "formats": formats})


class FrameBatch:
    """MAVLink 2 framing of one message type for many senders at once, byte for byte what
    pymavlink's ``msg.pack(mav)`` gives (unsigned; trailing zeros of the payload stripped): the
    header and payload are laid out with numpy for all rows, the CRC (C, pymavlink's) per row."""

    def __init__(self, msg_cls) -> None:
        self.msg_id = int(msg_cls.id)
        self.crc_extra = bytes([msg_cls.crc_extra])
        self.dtype = _payload_dtype(msg_cls)
        self.size = self.dtype.itemsize

    def empty(self, k: int) -> np.ndarray:
        return np.zeros(k, self.dtype)

    def frames(self, payload: np.ndarray, seq: np.ndarray, sysid: np.ndarray, compid: int = 1) -> list[bytes]:
        k, size = len(payload), self.size
        if k == 0:
            return []
        pl = payload.view(np.uint8).reshape(k, size)
        nz = pl != 0
        plen = np.where(nz.any(1), size - np.argmax(nz[:, ::-1], axis=1), 1)
        width = 10 + size
        buf = np.zeros((k, width), np.uint8)
        buf[:, 0] = 0xFD
        buf[:, 1] = plen
        buf[:, 4] = seq
        buf[:, 5] = sysid
        buf[:, 6] = compid
        buf[:, 7] = self.msg_id & 0xFF
        buf[:, 8] = (self.msg_id >> 8) & 0xFF
        buf[:, 9] = self.msg_id >> 16
        buf[:, 10:] = pl
        raw = buf.tobytes()
        extra, crc = self.crc_extra, mavlink.x25crc
        out = []
        for r, n in enumerate(plen.tolist()):
            f = raw[r * width:r * width + 10 + n]
            c = crc(f[1:])
            c.accumulate(extra)
            out.append(f + c.crc.to_bytes(2, "little"))
        return out


_G = 9.80665
_BATCH = {mid: FrameBatch(mavlink.mavlink_map[mid]) for mid in (
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)}
BATCHED_MSG_IDS = frozenset(_BATCH)
_OBSTACLE_DISTANCE = FrameBatch(mavlink.MAVLink_obstacle_distance_message)
"""Streamed messages :func:`telemetry_frames` encodes for many vehicles at once; the rest go
through :meth:`MavVehicle._message` one by one (rare: SYSTEM_TIME, HOME_POSITION)."""


def _ned_to_global_arrays(vs: list["MavVehicle"], p: np.ndarray):
    """:func:`ned_to_global` over rows (the same operations, in the same order)."""
    home_lat = np.array([v.cfg.home_lat_deg for v in vs])
    home_lon = np.array([v.cfg.home_lon_deg for v in vs])
    home_alt = np.array([v.cfg.home_alt_m for v in vs])
    lat = home_lat + np.degrees(p[:, 0] / EARTH_RADIUS_M)
    lon = home_lon + np.degrees(p[:, 1] / (EARTH_RADIUS_M * np.cos(np.radians(home_lat))))
    rel_mm = np.round(-p[:, 2] * 1000).astype(np.int64)
    return (np.round(lat * 1e7).astype(np.int64), np.round(lon * 1e7).astype(np.int64),
            np.round(home_alt * 1000).astype(np.int64) + rel_mm, rel_mm)


def telemetry_frames(msg_id: int, vs: list["MavVehicle"], t_sim_s: float, pos: np.ndarray, vel: np.ndarray,
                     acc: np.ndarray, yaw: np.ndarray) -> list[bytes]:
    """Packed ``msg_id`` frames of vehicles ``vs`` (rows of pos/vel/acc [K, 3], yaw [K]), each with
    its vehicle's system id and next sequence number (advanced), as ``v._pack(v._message(...))``
    gives them one by one. ``msg_id`` must be in :data:`BATCHED_MSG_IDS`; callers leave out
    vehicles whose message needs a position estimate they do not have yet."""
    fb = _BATCH[msg_id]
    k = len(vs)
    pl = fb.empty(k)
    boot_ms = int(t_sim_s * 1000) & 0xFFFFFFFF
    if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        pl["time_boot_ms"] = boot_ms
        for j, name in enumerate(("x", "y", "z")):
            pl[name] = pos[:, j]
        for j, name in enumerate(("vx", "vy", "vz")):
            pl[name] = vel[:, j]
    elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
        c, s = np.cos(yaw), np.sin(yaw)
        fwd, right = c * acc[:, 0] + s * acc[:, 1], -s * acc[:, 0] + c * acc[:, 1]
        pl["time_boot_ms"] = boot_ms
        pl["roll"] = np.arctan2(right, _G)
        pl["pitch"] = -np.arctan2(fwd, _G)
        pl["yaw"] = yaw
    elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        lat, lon, alt, rel = _ned_to_global_arrays(vs, pos)
        pl["time_boot_ms"] = boot_ms
        pl["lat"], pl["lon"], pl["alt"], pl["relative_alt"] = lat, lon, alt, rel
        for j, name in enumerate(("vx", "vy", "vz")):
            pl[name] = np.round(vel[:, j] * 100).astype(np.int64)
        pl["hdg"] = np.round(np.degrees(yaw) % 360 * 100).astype(np.int64)
    elif msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
        lat, lon, alt, _ = _ned_to_global_arrays(vs, pos)
        speed = np.round(np.hypot(vel[:, 0], vel[:, 1]) * 100).astype(np.int64)
        cog = np.round(np.degrees(np.arctan2(vel[:, 1], vel[:, 0])) % 360 * 100).astype(np.int64)
        pl["time_usec"] = int(t_sim_s * 1e6)
        pl["fix_type"] = M.GPS_FIX_TYPE_3D_FIX
        pl["lat"], pl["lon"], pl["alt"] = lat, lon, alt
        pl["eph"], pl["epv"], pl["vel"], pl["satellites_visible"] = 80, 120, speed, 14
        pl["cog"] = np.where(speed != 0, cog, 0)
    elif msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
        ready = np.array([v.estimator_ready for v in vs])
        armable = np.array([v.armable() for v in vs])
        health = np.where(ready, _SENSORS, _SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS) | np.where(armable, _PREARM, 0)
        pl["onboard_control_sensors_present"] = _SENSORS | _PREARM
        pl["onboard_control_sensors_enabled"] = _SENSORS | _PREARM
        pl["onboard_control_sensors_health"] = health
        pl["load"], pl["voltage_battery"], pl["current_battery"], pl["battery_remaining"] = 200, 12600, 1000, 95
    elif msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        pl["vtol_state"] = M.MAV_VTOL_STATE_UNDEFINED
        pl["landed_state"] = [v.landed_state for v in vs]
    else:
        raise ValueError(f"message {msg_id} is not batched")
    return _framed(fb, pl, vs)


def _framed(fb: FrameBatch, pl: np.ndarray, vs: list["MavVehicle"]) -> list[bytes]:
    seq = np.array([v.mav.seq for v in vs], np.uint8)
    sysid = np.array([v.cfg.sysid for v in vs], np.uint8)
    for v in vs:
        v.mav.seq = (v.mav.seq + 1) % 256
    return fb.frames(pl, seq, sysid)


def obstacle_distance_frames(vs: list["MavVehicle"], t_sim_s: float, distances_cm: np.ndarray, *, sensor_type: int,
                             increment_deg: int, min_cm: int, max_cm: int, increment_f_deg: float,
                             angle_offset_deg: float, frame: int) -> list[bytes]:
    """OBSTACLE_DISTANCE frames for vehicles ``vs`` (distances_cm [K, 72]), as
    ``v._pack(v.mav.obstacle_distance_encode(...))`` one by one."""
    pl = _OBSTACLE_DISTANCE.empty(len(vs))
    pl["time_usec"] = int(t_sim_s * 1e6)
    pl["distances"] = distances_cm
    pl["min_distance"], pl["max_distance"] = min_cm, max_cm
    pl["sensor_type"], pl["increment"], pl["increment_f"] = sensor_type, increment_deg, increment_f_deg
    pl["angle_offset"], pl["frame"] = angle_offset_deg, frame
    return _framed(_OBSTACLE_DISTANCE, pl, vs)
