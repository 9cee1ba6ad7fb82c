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
    """Squared distances [..., N uav, N template] reduced both ways: (per UAV, per template point).

    Big batches (``_COMPILED_MIN_PAIRS`` pairs and more) run the compiled loop
    :func:`_nearest_loop` (numba, loaded on first use); it gives what
    :func:`_nearest_template_reference` gives, bit for bit."""
    p, t = np.asarray(pos_ne_m), np.asarray(template_ne_m_)
    lead = np.broadcast_shapes(p.shape[:-2], t.shape[:-2])
    n, m = p.shape[-2], t.shape[-2]
    if (int(np.prod(lead)) * n * m < _COMPILED_MIN_PAIRS or p.dtype != np.float64 or t.dtype != np.float64
            or not _numba_available()):
        return _nearest_template_reference(p, t)
    # a side without the batch axes (the bare template) is passed once, not copied per world
    pf = p.reshape(1, n, 2) if p.ndim == 2 else np.ascontiguousarray(np.broadcast_to(p, lead + (n, 2))).reshape(-1, n, 2)
    tf = t.reshape(1, m, 2) if t.ndim == 2 else np.ascontiguousarray(np.broadcast_to(t, lead + (m, 2))).reshape(-1, m, 2)
    rows = int(np.prod(lead))
    per_uav, per_point = np.empty((rows, n)), np.empty((rows, m))
    _compiled_nearest()(np.ascontiguousarray(pf), np.ascontiguousarray(tf), per_uav, per_point)
    return per_uav.reshape(lead + (n,)), per_point.reshape(lead + (m,))


def _nearest_template_reference(pos_ne_m: np.ndarray, template_ne_m_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_nearest_template` in array operations over [..., N, N]: the reference of the loop."""
    dn = pos_ne_m[..., :, None, 0] - template_ne_m_[..., None, :, 0]
    de = pos_ne_m[..., :, None, 1] - template_ne_m_[..., None, :, 1]
    d2 = dn * dn + de * de
    return d2.min(-1), d2.min(-2)


_COMPILED_MIN_PAIRS = 1 << 14


def _nearest_loop(p, t, per_uav, per_point):
    """Row r: per_uav[r, i] = min_j |p_i - t_j|^2, per_point[r, j] = min_i (the reference's sums;
    a NaN wins, as in numpy's min). ``p`` or ``t`` with one row serves every row."""
    rows, n = per_uav.shape
    m = per_point.shape[1]
    for r in range(rows):
        rp = r if p.shape[0] > 1 else 0
        rt = r if t.shape[0] > 1 else 0
        for j in range(m):
            per_point[r, j] = np.inf
        for i in range(n):
            best = np.inf
            for j in range(m):
                dn = p[rp, i, 0] - t[rt, j, 0]
                de = p[rp, i, 1] - t[rt, j, 1]
                d2 = dn * dn + de * de
                if d2 < best or d2 != d2:
                    best = d2
                if d2 < per_point[r, j] or d2 != d2:
                    per_point[r, j] = d2
            per_uav[r, i] = best


_nearest_jit = None


def _numba_available() -> bool:
    from .field_kernel import COMPILED

    return COMPILED


def _compiled_nearest():
    """:func:`_nearest_loop` compiled (``cache=True``) on first use, not at import."""
    global _nearest_jit
    if _nearest_jit is None:
        from numba import njit

        _nearest_jit = njit(cache=True)(_nearest_loop)
    return _nearest_jit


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
