"""ArduPilot and PX4 as data: the internal mode names and each flavour's custom_mode numbers,
parameter tables, stream groups and stream-rate parameter names, what it streams unasked, the
telemetry this simulator can stream (default intervals) and the SYS_STATUS sensor bits: what
differs between the two flavours as data (the few behavioural differences test the flavour's name)."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["FLAVOURS", "Flavour", "STREAM_GROUPS", "STREAM_PORTS", "stream_param_names", "DEFAULT_INTERVALS_S",
           "NEEDS_POSITION", "PX4_TAKEOFF_REACH_M"]

M = mavlink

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
NEEDS_POSITION = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  M.MAVLINK_MSG_ID_HOME_POSITION)
PX4_TAKEOFF_REACH_M = 1000.0
"""PX4 NAV_TAKEOFF with a finite param5/param6 takes off towards that latitude/longitude; one
farther than this (e.g. 0, 0: what a client sending zeros for "here" asks for) is not flown:
the vehicle rises ~0.5 m, sinks back and is disarmed, as PX4 SIH SITL was seen to do."""
