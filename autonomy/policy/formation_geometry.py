"""The adaptive formation's geometry: the sunflower-disc template scaled to N, the Hausdorff
formation error, and each UAV's distance to the template laid on the target (nearest point,
or under the optimal one-to-one assignment).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["template_ne_m", "template_radius_m", "formation_error", "anchored_template_distance",
           "assigned_template_distance"]

_TEMPLATES: dict[tuple[int, float], np.ndarray] = {}
_GOLDEN_ANGLE_RAD = np.pi * (3.0 - np.sqrt(5.0))


def template_ne_m(n_uavs: int, spacing_m: float) -> np.ndarray:
    """The formation template for N UAVs, centred, ``[N, 2]`` metres: a sunflower (Vogel)
    disc, point k at radius ~sqrt(k + 1/2) and angle k x golden angle, scaled so that the
    median nearest-neighbour spacing is ``spacing_m``. Evenly spaced and compact for any N,
    so it scales with the swarm instead of assigning slots."""
    key = (int(n_uavs), float(spacing_m))
    if key not in _TEMPLATES:
        k = np.arange(n_uavs) + 0.5
        p = np.stack((np.sqrt(k) * np.cos(k * _GOLDEN_ANGLE_RAD), np.sqrt(k) * np.sin(k * _GOLDEN_ANGLE_RAD)), -1)
        p -= p.mean(0)
        if n_uavs > 1:
            d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n_uavs) * 1e9
            p *= spacing_m / np.median(d.min(1))
        _TEMPLATES[key] = p
    return _TEMPLATES[key]


def template_radius_m(n_uavs: int, spacing_m: float) -> float:
    """Outer radius of the template: within it of the target, a UAV has arrived."""
    return float(np.linalg.norm(template_ne_m(n_uavs, spacing_m), axis=-1).max())


def _nearest_template(pos_ne_m: np.ndarray, template_ne_m_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared distances [..., N uav, N template] reduced both ways: (per UAV, per template point)."""
    dn = pos_ne_m[..., :, None, 0] - template_ne_m_[..., None, :, 0]
    de = pos_ne_m[..., :, None, 1] - template_ne_m_[..., None, :, 1]
    d2 = dn * dn + de * de
    return d2.min(-1), d2.min(-2)


def formation_error(pos_ne_m: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Hausdorff distance between the centred swarm and the template scaled to N.

    ``pos_ne_m`` ``[..., N, 2]``. Returns ``(hausdorff_m [...], own_m [..., N])`` where
    ``own_m`` is each UAV's distance to its nearest template point (the directed part). No
    UAV owns a slot (Hausdorff is assignment free). The template keeps a fixed orientation in
    NED, so every UAV knows it from its own frame; searching rotations would cost more than
    the rest of an environment step.
    """
    p = np.asarray(pos_ne_m, dtype=np.float64)
    c = p - p.mean(axis=-2, keepdims=True)
    per_uav, per_point = _nearest_template(c, template_ne_m(p.shape[-2], spacing_m))
    return np.sqrt(np.maximum(per_uav.max(-1), per_point.max(-1))), np.sqrt(per_uav)


def assigned_template_distance(pos_ne_m: np.ndarray, target_ne_m: np.ndarray, spacing_m: float,
                               active: np.ndarray | None = None) -> np.ndarray:
    """Each UAV's distance to its point of the template laid on the target under the optimal
    one-to-one assignment (Hungarian, recomputed at every call: no fixed slots), ``[B, N]``.

    A reward-side signal (training is centralised): unlike the nearest point, an assignment
    leaves no template point uncovered, which is the half of the Hausdorff distance a
    nearest-point pull cannot teach. Worlds where ``active`` [B] is False get +inf (skipped:
    far from the target the capped term is constant anyway).
    """
    p = np.asarray(pos_ne_m, dtype=np.float64)
    b, n, _ = p.shape
    t = template_ne_m(n, spacing_m)
    out = np.full((b, n), np.inf)
    idx = np.arange(b) if active is None else np.flatnonzero(active)
    if idx.size == 0:
        return out
    pts = t[None] + np.asarray(target_ne_m)[idx, None, :]
    d = np.linalg.norm(p[idx, :, None, :] - pts[:, None, :, :], axis=-1)  # [b', N uav, N point]
    for row, w in enumerate(idx):
        r, c = linear_sum_assignment(d[row])
        out[w, r] = d[row, r, c]
    return out


def anchored_template_distance(pos_ne_m: np.ndarray, target_ne_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Each UAV's distance to the nearest point of the template laid on the target, ``[..., N]``.

    Unlike the centred error, a UAV can compute this from its own observation (relative
    target, swarm size), which makes it a per-agent signal a decentralised policy can learn.
    """
    p = np.asarray(pos_ne_m, dtype=np.float64)
    t = template_ne_m(p.shape[-2], spacing_m) + np.asarray(target_ne_m)[..., None, :]
    return np.sqrt(_nearest_template(p, t)[0])
