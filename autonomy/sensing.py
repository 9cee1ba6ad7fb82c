"""Local obstacle sensing from a 360-degree proximity sensor (MAVLink OBSTACLE_DISTANCE).

The DecAF baseline, and every UAV whose broadcast map is stale, sees obstacles only through
its own short-range sensor. OBSTACLE_DISTANCE gives ranges to the first surface in equal
sectors; this module turns them back into obstacle discs (centre, radius) the observation
function takes, by fitting a circle to each run of adjacent hits (Kasa's algebraic fit),
or, for a run too short to fit, placing a disc of ``default_radius_m`` behind the nearest
hit. Pure functions of arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ranges_from_obstacle_distance", "discs_from_ranges"]


def ranges_from_obstacle_distance(distances_cm, *, increment_deg: float, angle_offset_deg: float,
                                  max_distance_cm: int) -> tuple[np.ndarray, np.ndarray]:
    """OBSTACLE_DISTANCE fields -> (bearing_rad [S], range_m [S] with inf for no hit).

    ``distances`` of ``max_distance + 1`` mean "nothing in range", ``UINT16_MAX`` "unknown"
    (both become inf); bearings are clockwise from north in the message's frame.
    """
    d = np.asarray(distances_cm, np.float64)
    valid = (d <= max_distance_cm) & (d < 65535)
    bearing = np.deg2rad(angle_offset_deg + increment_deg * np.arange(len(d)))
    return bearing, np.where(valid, d / 100.0, np.inf)


def _fit_circle(pts: np.ndarray) -> tuple[np.ndarray, float] | None:
    # Kasa: x^2 + y^2 + D x + E y + F = 0, linear least squares in (D, E, F)
    a = np.column_stack((pts, np.ones(len(pts))))
    b = -(pts ** 2).sum(-1)
    try:
        (dd, ee, ff), *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    c = np.array([-dd / 2, -ee / 2])
    r2 = c @ c - ff
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return c, float(np.sqrt(r2))


def discs_from_ranges(pos_ne_m: np.ndarray, bearing_rad: np.ndarray, range_m: np.ndarray, *,
                      sensing_radius_m: float, default_radius_m: float = 0.6,
                      radius_bounds_m: tuple[float, float] = (0.2, 1.5)) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle discs (centres [k, 2], radii [k]) seen within ``sensing_radius_m`` (surface distance)."""
    hit = np.isfinite(range_m)
    if not hit.any():
        return np.zeros((0, 2)), np.zeros(0)
    reach = np.where(hit, range_m, 0.0)  # misses (inf) would give inf * 0 = NaN on the axes
    pts = np.asarray(pos_ne_m, np.float64)[None, :] + reach[:, None] * np.stack((np.cos(bearing_rad), np.sin(bearing_rad)), -1)
    s = len(range_m)
    # runs of adjacent hit sectors, wrapping around north
    runs, cur = [], []
    start = int(np.flatnonzero(~hit)[0]) + 1 if (~hit).any() else 0
    for j in range(s):
        k = (start + j) % s
        if hit[k]:
            cur.append(k)
        elif cur:
            runs.append(cur)
            cur = []
    if cur:
        runs.append(cur)
    centres, radii = [], []
    for run in runs:
        near = run[int(np.argmin(range_m[run]))]
        fit = _fit_circle(pts[run]) if len(run) >= 3 else None
        if fit is not None and radius_bounds_m[0] <= fit[1] <= radius_bounds_m[1]:
            c, r = fit
        else:
            r = default_radius_m
            u = pts[near] - pos_ne_m
            c = pts[near] + r * u / max(np.linalg.norm(u), 1e-9)
        if np.linalg.norm(c - pos_ne_m) - r <= sensing_radius_m:
            centres.append(c)
            radii.append(r)
    if not centres:
        return np.zeros((0, 2)), np.zeros(0)
    return np.array(centres), np.array(radii)
