"""Local obstacle sensing from a 360-degree proximity sensor (MAVLink OBSTACLE_DISTANCE).

The DecAF baseline, and every UAV whose broadcast map is stale, sees obstacles only through
its own short-range sensor. OBSTACLE_DISTANCE gives ranges to the first surface in equal
sectors; this module turns them back into obstacle discs (centre, radius) the observation
function takes: each run of adjacent hits is split into objects (at the cusps where touching
obstacles meet), a circle is fitted to each (Kasa's algebraic fit), or,
for an object too short or too flat to fit, a disc of ``default_radius_m`` goes behind its
nearest hit. Pure functions of arrays.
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


def _segments(run: list[int], range_m: np.ndarray, *, cusp_m: float) -> list[list[int]]:
    """Split a run of adjacent hit sectors into one segment per object at each cusp: the
    range maximum where two convex obstacles meet, or where a nearer one hides part of a
    farther one. A row of touching discs is one run but many objects, and one circle fitted
    across them lands between them, nearer than either. (Not at every depth jump: the range
    also rises steeply towards a single disc's edges.)"""
    r = range_m[run]
    cuts = set()
    # a cusp: the range rises then falls (with hysteresis, so that noise on a flat face does not cut it)
    j, n = 1, len(run)
    while j < n - 1:
        if r[j] - r[j - 1] > cusp_m:
            k = j
            while k + 1 < n and abs(r[k + 1] - r[k]) <= cusp_m:  # a plateau at the top
                k += 1
            if k + 1 < n and r[k] - r[k + 1] > cusp_m:
                cuts.add(int(np.argmax(r[j:k + 1])) + j + 1 if k > j else j + 1)
            j = k + 1
        else:
            j += 1
    out, last = [], 0
    for c in sorted(cuts):
        out.append(run[last:c])
        last = c
    out.append(run[last:])
    return [seg for seg in out if seg]


def _first_hit(pos: np.ndarray, u: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Distance along each unit ray ``u`` [S, 2] from ``pos`` to the circle (c, r): inf for a miss, 0 inside."""
    d = pos - c
    b = u @ d
    q = float(d @ d) - r * r
    if q <= 0:
        return np.zeros(len(u))
    disc = b * b - q
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def _consistent(pos, u, seen_m, c, r, tol_m: float) -> bool:
    """No ray passed through the disc: each sector's first hit on it is no nearer than what the
    sector measured (a miss measured out to the sensor's range)."""
    return bool((_first_hit(pos, u, c, r) >= seen_m - tol_m).all())


def discs_from_ranges(pos_ne_m: np.ndarray, bearing_rad: np.ndarray, range_m: np.ndarray, *,
                      sensing_radius_m: float, default_radius_m: float = 0.6,
                      radius_bounds_m: tuple[float, float] = (0.2, 1.5),
                      cusp_m: float = 0.01, fit_rms_m: float = 0.03, max_range_m: float | None = None,
                      ray_tol_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle discs (centres [k, 2], radii [k]) seen within ``sensing_radius_m`` (surface distance).

    Each run of adjacent hits is split into objects (:func:`_segments`); a circle is fitted
    to each object's hits where it has four or more, lies behind them and fits them within
    ``fit_rms_m``; otherwise (a flat face, a sliver) a disc of ``default_radius_m`` goes
    behind the object's nearest hit. Every disc must agree with every ray: one that a sector
    saw through (its first hit nearer than that sector's range, or than ``max_range_m`` for a
    miss: by default the farthest range measured) is a wrong fit, and a default disc shrinks
    (down to the lower radius bound) until no ray passes through it."""
    hit = np.isfinite(range_m)
    if not hit.any():
        return np.zeros((0, 2)), np.zeros(0)
    pos = np.asarray(pos_ne_m, np.float64)
    reach = np.where(hit, range_m, 0.0)  # misses (inf) would give inf * 0 = NaN on the axes
    u = np.stack((np.cos(bearing_rad), np.sin(bearing_rad)), -1)
    pts = pos[None, :] + reach[:, None] * u
    seen = np.where(hit, range_m, float(np.max(range_m[hit])) if max_range_m is None else max_range_m)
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
        for seg in _segments(run, range_m, cusp_m=cusp_m):
            near = seg[int(np.argmin(range_m[seg]))]
            fit = _fit_circle(pts[seg]) if len(seg) >= 4 else None  # three points fit any circle exactly
            if fit is not None:
                c, r = fit
                rms = float(np.sqrt(np.mean((np.linalg.norm(pts[seg] - c, axis=-1) - r) ** 2)))
                behind = np.linalg.norm(c - pos) > range_m[near]
                if not (radius_bounds_m[0] <= r <= radius_bounds_m[1] and rms <= fit_rms_m and behind
                        and _consistent(pos, u, seen, c, r, ray_tol_m)):
                    fit = None
            if fit is None:
                for r in np.linspace(default_radius_m, radius_bounds_m[0], 5):
                    c = pts[near] + r * u[near]
                    if _consistent(pos, u, seen, c, r, ray_tol_m):
                        break
            if np.linalg.norm(c - pos) - r <= sensing_radius_m:
                centres.append(c)
                radii.append(r)
    if not centres:
        return np.zeros((0, 2)), np.zeros(0)
    return np.array(centres), np.array(radii)
