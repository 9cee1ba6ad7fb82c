"""Batched telemetry: MAVLink 2 frames of one message type for many vehicles at once, byte for
byte what each vehicle's own ``_pack(_message(...))`` gives (the streamed position, attitude,
GPS and status messages, and the proximity sensor's OBSTACLE_DISTANCE)."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .fastmav import crc16
from .flavours import _PREARM, _SENSORS
from .vehicle_types import EARTH_RADIUS_M

if TYPE_CHECKING:
    from .vehicle import MavVehicle

__all__ = ["FrameBatch", "BATCHED_MSG_IDS", "telemetry_frames", "obstacle_distance_frames"]

M = mavlink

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
    payloads are laid out with numpy for all rows, then each frame is one header ``struct`` and one
    CRC call (C, pymavlink's), which beats whole-array framing from a handful of rows to hundreds."""

    def __init__(self, msg_cls) -> None:
        self.msg_id = int(msg_cls.id)
        self.crc_extra = bytes([msg_cls.crc_extra])
        self.dtype = _payload_dtype(msg_cls)
        self.size = self.dtype.itemsize

    def empty(self, k: int) -> np.ndarray:
        return np.zeros(k, self.dtype)

    def frames(self, payload: np.ndarray, seq, sysid, compid: int = 1) -> list[bytes]:
        size, extra, hdr = self.size, self.crc_extra, _HEADER.pack
        raw = payload.tobytes()
        lo, hi = self.msg_id & 0xFFFF, self.msg_id >> 16
        out = []
        for r, (sq, sid) in enumerate(zip(np.asarray(seq).tolist(), np.asarray(sysid).tolist())):
            pl = raw[r * size:(r + 1) * size].rstrip(b"\0") or b"\0"  # MAVLink 2 keeps at least one byte
            f = hdr(0xFD, len(pl), 0, 0, sq, sid, compid, lo, hi) + pl
            out.append(f + crc16(extra, crc16(f[1:])).to_bytes(2, "little"))
        return out


_HEADER = struct.Struct("<BBBBBBBHB")
"""MAVLink 2 header: magic, payload length, incompat and compat flags, seq, system, component,
message id (24 bits, little-endian)."""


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
    seq = [v.mav.seq for v in vs]
    for v in vs:
        v.mav.seq = (v.mav.seq + 1) % 256
    return fb.frames(pl, seq, [v.cfg.sysid for v in vs])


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
