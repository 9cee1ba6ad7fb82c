"""The values a vehicle is made of and trades with the server: :class:`VehicleConfig` (validated
against the flavour tables), :class:`Kinematics` (truth read from the batched physics) and
:class:`ControlRow` (one row of setpoints for it), and the flat-earth conversion between local
NED and latitude/longitude."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .flavours import FLAVOURS, STREAM_PORTS

__all__ = ["VehicleConfig", "Kinematics", "ControlRow", "global_to_ned", "ned_to_global", "COMPANION_COMPONENT_ID",
           "EARTH_RADIUS_M"]

COMPANION_COMPONENT_ID = 191
EARTH_RADIUS_M = 6_378_137.0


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
