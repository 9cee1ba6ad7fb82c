"""A last-line collision shield between the formation policy and the autopilot.

Flying code should not trust a learned policy alone near obstacles and neighbours: like
ArduPilot's simple avoidance or PX4's collision prevention, this filter only acts inside a
warning band and otherwise passes the policy's acceleration through unchanged. For every
obstacle surface or neighbour closer than ``warning_m`` it removes the part of the
acceleration that pushes towards it, brakes the closing speed so that the vehicle can stop
before the safety distance, and adds a push away that grows as the gap shrinks. Pure: arrays
in, arrays out; the agent counts how often it intervenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl.dynamics import DEFAULT_AIRFRAME

__all__ = ["ShieldConfig", "shield_acceleration"]


@dataclass(frozen=True)
class ShieldConfig:
    enabled: bool = True
    safety_m: float = 0.2
    """Gap never to be crossed (the paper's minimum safety distance, UAV to UAV)."""
    warning_m: float = 0.5
    """Gap below which the shield acts (the paper's warning distance)."""
    obstacle_margin_m: float = 0.15
    """Extra gap kept from obstacle surfaces (the vehicle's body radius and some)."""
    neighbour_margin_m: float = 0.1
    """Extra gap kept from neighbours: their positions come over the radio at 10 Hz with
    latency, so they are up to ~0.1 s (0.1-0.2 m at closing speed) old."""
    max_accel_m_s2: float = DEFAULT_AIRFRAME.max_accel_m_s2
    """The airframe's horizontal acceleration limit (sitl.dynamics, not a copy)."""
    push_gain_m_s2: float = 2.0
    """Push away at the safety distance; zero at the warning distance."""

    def __post_init__(self) -> None:
        if not 0 < self.safety_m < self.warning_m:
            raise ValueError(f"need 0 < safety_m < warning_m, got {self.safety_m}, {self.warning_m}")
        if not (self.max_accel_m_s2 > 0 and self.push_gain_m_s2 >= 0 and self.obstacle_margin_m >= 0
                and self.neighbour_margin_m >= 0):
            raise ValueError("max_accel_m_s2 must be > 0; push_gain_m_s2 and the margins >= 0")


def shield_acceleration(accel_ne: np.ndarray, pos_ne: np.ndarray, vel_ne: np.ndarray, *,
                        neighbour_ne: np.ndarray, neighbour_vel_ne: np.ndarray,
                        obstacle_ne: np.ndarray, obstacle_radius_m: np.ndarray,
                        fence_ne_m: tuple[float, float, float, float] | None = None,
                        cfg: ShieldConfig = ShieldConfig()) -> tuple[np.ndarray, int]:
    """Return (the shielded acceleration [2], the number of contacts it acted on).

    ``fence_ne_m`` = (north_min, north_max, east_min, east_max) adds the geofence's four walls,
    each as a contact at the nearest point of the wall.
    """
    a = np.asarray(accel_ne, np.float64).copy()
    if not cfg.enabled:
        return a, 0
    pos, vel = np.asarray(pos_ne, np.float64), np.asarray(vel_ne, np.float64)
    if fence_ne_m is not None:
        n0, n1, e0, e1 = fence_ne_m
        walls = np.array([[n0, pos[1]], [n1, pos[1]], [pos[0], e0], [pos[0], e1]])
        obstacle_ne = np.concatenate((np.asarray(obstacle_ne, np.float64).reshape(-1, 2), walls))
        obstacle_radius_m = np.concatenate((np.asarray(obstacle_radius_m, np.float64).reshape(-1), np.zeros(4)))
    # contacts: (unit vector towards it, gap, closing speed)
    rel_n = np.asarray(neighbour_ne, np.float64).reshape(-1, 2) - pos
    dist_n = np.linalg.norm(rel_n, axis=-1)
    gap_n = dist_n - cfg.neighbour_margin_m
    rv_n = vel - np.asarray(neighbour_vel_ne, np.float64).reshape(-1, 2)
    rel_o = np.asarray(obstacle_ne, np.float64).reshape(-1, 2) - pos
    dist_o = np.linalg.norm(rel_o, axis=-1)
    gap_o = dist_o - np.asarray(obstacle_radius_m, np.float64).reshape(-1) - cfg.obstacle_margin_m
    rel = np.concatenate((rel_n, rel_o))
    dist = np.concatenate((dist_n, dist_o))
    gap = np.concatenate((gap_n, gap_o))
    rv = np.concatenate((rv_n, np.repeat(vel[None], len(rel_o), axis=0)))
    acted = 0
    for k in np.flatnonzero(gap < cfg.warning_m):
        u = rel[k] / max(dist[k], 1e-6)
        closing = float(rv[k] @ u)
        room = max(gap[k] - cfg.safety_m, 0.0)
        # stop within the room left: v^2 = 2 a d  ->  the deceleration this closing speed needs
        brake = closing * closing / (2.0 * max(room, 0.02)) if closing > 0 else 0.0
        towards = float(a @ u)
        a -= max(towards, 0.0) * u                      # no acceleration into the contact
        a -= min(brake, cfg.max_accel_m_s2) * u          # cancel the closing speed in time
        a -= cfg.push_gain_m_s2 * (cfg.warning_m - gap[k]) / (cfg.warning_m - cfg.safety_m) * u
        acted += 1
    n = np.linalg.norm(a)
    if n > cfg.max_accel_m_s2:
        a *= cfg.max_accel_m_s2 / n
    return a, acted
