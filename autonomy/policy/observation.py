"""The formation policy's observation: ONE function for training (batched) and flight (one UAV).

:func:`build_observation` turns vehicle states and an obstacle list into the policy input.
The batched training environment calls it with leading axes ``[B, N]``; the flying agent
calls it from MAVLink telemetry with no leading axes (or ``[1]``). Every normalisation
constant lives in :class:`ObservationConfig`, so there is one truth for both.

Frame: local NED, north/east only, metres and m/s. Layout of the returned vector (named by
:class:`ObservationLayout`, never by magic indices)::

    self        own velocity / max_speed (2), target direction (2),
                min(target distance, clip) / clip (1), swarm size / n_uavs_scale (1)
    neighbours  max_neighbours rows, nearest first, each: relative position / observation
                distance (2), relative velocity / (2 max_speed) (2), valid (1)
    obstacles   max_obstacles rows, nearest surface first, each: direction to centre (2),
                min(surface distance, clip) / clip (1), radius / radius_scale (1), valid (1)

The formation part of the policy reads ``self + neighbours``; the avoidance part reads all.
Rows past the valid ones are zeros. Only neighbours within ``observation_distance_m``
(the analogue's 3 m) enter. Which obstacles the caller passes (ground truth through a
perception error model, local sensing, or the live perception map) is the caller's choice:
this function only keeps the ``max_obstacles`` nearest valid ones.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass, fields

import numpy as np

from comms.dataclass_config import dataclass_from_mapping
from sitl.dynamics import DEFAULT_AIRFRAME

__all__ = [
    "ObservationConfig",
    "ObservationError",
    "ObservationLayout",
    "build_observation",
]


class ObservationError(ValueError):
    """Observation inputs are malformed (shape, NaN, swarm size); the message says what to fix."""


@dataclass(frozen=True)
class ObservationConfig:
    """Sizes and normalisation constants of the observation (defined once, here)."""

    observation_distance_m: float = 3.0
    """Neighbours farther than this are not seen (the analogue's 3 m)."""
    max_neighbours: int = 6
    """Neighbour rows M in the vector (nearest first); more neighbours in range are dropped."""
    max_obstacles: int = 6
    """Obstacle rows K in the vector (nearest surface first)."""
    max_speed_m_s: float = DEFAULT_AIRFRAME.max_speed_m_s
    """Velocity scale: the airframe's horizontal speed limit (paper: [-1, 1] m/s)."""
    target_distance_clip_m: float = 6.0
    """Target distance saturates here: far away only the direction matters."""
    obstacle_distance_clip_m: float = 4.0
    """Obstacle surface distance saturates here."""
    obstacle_radius_scale_m: float = 1.0
    """Obstacle radius scale."""
    n_uavs_scale: float = 16.0
    """Swarm-size scale (the largest trained swarm)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("max_neighbours", "max_obstacles"):
                if not (isinstance(v, int) and 0 <= v <= 64):
                    raise ObservationError(f"ObservationConfig.{f.name} must be an integer in 0..64, got {v!r}")
            elif not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ObservationError(f"ObservationConfig.{f.name} must be a finite positive number, got {v!r}")

    @classmethod
    def from_dict(cls, data: dict) -> "ObservationConfig":
        return dataclass_from_mapping(cls, data, "ObservationConfig", ObservationError)

    @property
    def layout(self) -> "ObservationLayout":
        return ObservationLayout(self.max_neighbours, self.max_obstacles)

    @property
    def obs_dim(self) -> int:
        return self.layout.obs_dim


@dataclass(frozen=True)
class ObservationLayout:
    """Where each block sits in the observation vector."""

    max_neighbours: int
    max_obstacles: int
    self_dim: int = 6
    neighbour_row: int = 5
    obstacle_row: int = 5

    @property
    def neighbours_start(self) -> int:
        return self.self_dim

    @property
    def obstacles_start(self) -> int:
        return self.self_dim + self.max_neighbours * self.neighbour_row

    @property
    def formation_dim(self) -> int:
        """Inputs of the formation part: self + neighbours (no obstacles)."""
        return self.obstacles_start

    @property
    def obs_dim(self) -> int:
        return self.obstacles_start + self.max_obstacles * self.obstacle_row


def _arr(name: str, x, trailing: tuple, lead: tuple | None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    nt = len(trailing)
    if a.ndim < nt or any(t is not None and a.shape[a.ndim - nt + i] != t for i, t in enumerate(trailing)):
        raise ObservationError(f"{name} must have shape [..., {', '.join('*' if t is None else str(t) for t in trailing)}], got {a.shape}")
    if lead is not None and a.shape[: a.ndim - nt] != lead:
        raise ObservationError(f"{name} has leading shape {a.shape[: a.ndim - nt]}, expected {lead} like own_pos_ne")
    return a


def _unique_view(a: np.ndarray) -> np.ndarray:
    """Drop broadcast (stride 0) axes: the batched caller passes broadcast views, whose
    repeated entries need checking once."""
    return a[tuple(slice(0, 1) if st == 0 and n > 1 else slice(None) for st, n in zip(a.strides, a.shape))]


def _check_finite(name: str, a: np.ndarray, valid: np.ndarray | None = None) -> None:
    if np.isfinite(_unique_view(a)).all():  # fast path; the masked count below only runs on bad input
        return
    bad = ~np.isfinite(a)
    if valid is not None:
        bad &= valid.reshape(valid.shape + (1,) * (a.ndim - valid.ndim))
    if bad.any():
        raise ObservationError(f"{name} holds NaN/inf at {int(bad.sum())} entr{'y' if bad.sum() == 1 else 'ies'}"
                               f"{'' if valid is None else ' of valid rows'}; drop stale telemetry or mark the row invalid")


def build_observation(own_pos_ne: np.ndarray, own_vel_ne: np.ndarray,
                      neighbour_pos_ne: np.ndarray, neighbour_vel_ne: np.ndarray, neighbour_valid: np.ndarray,
                      target_ne: np.ndarray,
                      obstacle_ne: np.ndarray, obstacle_radius: np.ndarray, obstacle_valid: np.ndarray,
                      n_uavs: int | np.ndarray, cfg: ObservationConfig) -> np.ndarray:
    """The policy input, float32 ``[..., cfg.obs_dim]``.

    Shapes (``...`` is any leading shape, e.g. ``[B, N]`` in training, ``[]`` in flight):
    ``own_pos_ne``/``own_vel_ne``/``target_ne`` ``[..., 2]``; ``neighbour_*`` ``[..., M_in, 2]``
    with ``neighbour_valid`` ``[..., M_in]`` (the other UAVs; the caller excludes itself);
    ``obstacle_ne`` ``[..., K_in, 2]``, ``obstacle_radius`` and ``obstacle_valid`` ``[..., K_in]``;
    ``n_uavs`` the swarm size (int or ``[...]``). Invalid rows may hold anything, even NaN
    (they are ignored); NaN in a valid row or in own state raises :class:`ObservationError`.
    """
    own_pos = _arr("own_pos_ne", own_pos_ne, (2,), None)
    lead = own_pos.shape[:-1]
    own_vel = _arr("own_vel_ne", own_vel_ne, (2,), lead)
    target = _arr("target_ne", target_ne, (2,), lead)
    nb_pos = _arr("neighbour_pos_ne", neighbour_pos_ne, (None, 2), lead)
    nb_vel = _arr("neighbour_vel_ne", neighbour_vel_ne, (nb_pos.shape[-2], 2), lead)
    nb_valid = np.asarray(neighbour_valid, dtype=bool)
    if nb_valid.shape != nb_pos.shape[:-1]:
        raise ObservationError(f"neighbour_valid must have shape {nb_pos.shape[:-1]}, got {nb_valid.shape}")
    ob_pos = _arr("obstacle_ne", obstacle_ne, (None, 2), lead)
    ob_rad = np.asarray(obstacle_radius, dtype=np.float64)
    ob_valid = np.asarray(obstacle_valid, dtype=bool)
    if ob_rad.shape != ob_pos.shape[:-1] or ob_valid.shape != ob_pos.shape[:-1]:
        raise ObservationError(f"obstacle_radius and obstacle_valid must have shape {ob_pos.shape[:-1]}, "
                               f"got {ob_rad.shape} and {ob_valid.shape}")
    n = np.asarray(n_uavs)
    if not np.issubdtype(n.dtype, np.number) or np.any(n < 1):
        raise ObservationError(f"n_uavs must be a positive swarm size, got {n_uavs!r}")
    for name, a in (("own_pos_ne", own_pos), ("own_vel_ne", own_vel), ("target_ne", target)):
        _check_finite(name, a)
    _check_finite("neighbour_pos_ne", nb_pos, nb_valid)
    _check_finite("neighbour_vel_ne", nb_vel, nb_valid)
    _check_finite("obstacle_ne", ob_pos, ob_valid)
    _check_finite("obstacle_radius", ob_rad, ob_valid)

    lay = cfg.layout
    size = int(np.prod(lead, dtype=np.int64))
    if _COMPILED and size >= _COMPILED_FROM:  # the batched caller: the compiled rows (the same numbers)
        return _observation_compiled(own_pos, own_vel, target, nb_pos, nb_vel, nb_valid, ob_pos, ob_rad, ob_valid, n,
                                     cfg, lead, size)
    out = np.zeros(lead + (lay.obs_dim,), dtype=np.float32)
    own_pos32, own_vel32 = own_pos.astype(np.float32), own_vel.astype(np.float32)
    nb_valid = np.broadcast_to(nb_valid, nb_pos.shape[:-1])

    # self block
    out[..., 0:2] = own_vel / cfg.max_speed_m_s
    rel_t = target - own_pos
    dist_t = np.sqrt(rel_t[..., 0] ** 2 + rel_t[..., 1] ** 2)
    out[..., 2:4] = rel_t / np.maximum(dist_t, 1e-6)[..., None]
    out[..., 4] = np.minimum(dist_t, cfg.target_distance_clip_m) / cfg.target_distance_clip_m
    out[..., 5] = np.broadcast_to(n, lead) / cfg.n_uavs_scale

    # neighbours: in range, nearest first. Sorting gives a canonical row order the MLP can use.
    # Features are built as separate contiguous [..., R] arrays and interleaved once at the
    # end: strided [..., R, 5] arithmetic was most of an environment step.
    m = lay.max_neighbours
    if m and nb_pos.shape[-2]:
        rn = (nb_pos[..., 0] - own_pos32[..., 0, None]).astype(np.float32)
        re = (nb_pos[..., 1] - own_pos32[..., 1, None]).astype(np.float32)
        d2 = rn * rn + re * re
        seen = nb_valid & (d2 <= np.float32(cfg.observation_distance_m ** 2))
        zero = np.float32(0)
        inv_d, inv_v = np.float32(1.0 / cfg.observation_distance_m), np.float32(0.5 / cfg.max_speed_m_s)
        cols = (np.where(seen, rn * inv_d, zero), np.where(seen, re * inv_d, zero),
                np.where(seen, (nb_vel[..., 0] - own_vel32[..., 0, None]) * inv_v, zero),
                np.where(seen, (nb_vel[..., 1] - own_vel32[..., 1, None]) * inv_v, zero),
                seen.astype(np.float32))
        rows, take = _nearest_rows(cols, np.where(seen, d2, np.inf))
        take = min(take, m)
        s = lay.neighbours_start
        out[..., s:s + take * lay.neighbour_row] = rows[..., :take, :].reshape(lead + (take * lay.neighbour_row,))

    # obstacles: nearest surface first
    k = lay.max_obstacles
    if k and ob_pos.shape[-2]:
        rn = (ob_pos[..., 0] - own_pos32[..., 0, None]).astype(np.float32)
        re = (ob_pos[..., 1] - own_pos32[..., 1, None]).astype(np.float32)
        dc = np.sqrt(rn * rn + re * re)
        rad = ob_rad.astype(np.float32)
        surf = dc - rad
        inv = 1.0 / np.maximum(dc, np.float32(1e-6))
        clip = np.float32(cfg.obstacle_distance_clip_m)
        zero = np.float32(0)
        cols = (np.where(ob_valid, rn * inv, zero), np.where(ob_valid, re * inv, zero),
                np.where(ob_valid, np.clip(surf, zero, clip) / clip, zero),
                np.where(ob_valid, rad / np.float32(cfg.obstacle_radius_scale_m), zero),
                ob_valid.astype(np.float32))
        rows, take = _nearest_rows(cols, np.where(ob_valid, surf, np.inf))
        take = min(take, k)
        s = lay.obstacles_start
        out[..., s:s + take * lay.obstacle_row] = rows[..., :take, :].reshape(lead + (take * lay.obstacle_row,))
    return out


def _nearest_rows(cols: tuple[np.ndarray, ...], key: np.ndarray) -> tuple[np.ndarray, int]:
    """Rows ``[..., R, F]`` of the features ``cols`` (each ``[..., R]``) sorted by ``key``.

    One flat gather per feature instead of ``take_along_axis`` (which builds index grids).
    """
    r = key.shape[-1]
    order = np.argsort(key, axis=-1)  # ties only among absent rows, which are all zeros
    flat_idx = (np.arange(order.size // r)[:, None] * r + order.reshape(-1, r)).ravel()
    rows = np.stack([np.ascontiguousarray(c, dtype=np.float32).reshape(-1)[flat_idx] for c in cols], axis=-1)
    return rows.reshape(key.shape + (len(cols),)), r


# ---- the same rows, compiled (the batched environment's call) -----------------------------------

_COMPILED_FROM = 64
"""Leading sizes from which build_observation takes the compiled rows (below: the numpy ones)."""


def _observation_rows(own_pos, own_vel, target, nb_pos, nb_vel, nb_valid, ob_pos, ob_rad, ob_valid, n, consts,
                      m_rows, k_rows, out):
    """:func:`build_observation`'s numbers for rows ``[A, I, ...]`` into ``out [A, I, obs_dim]``
    (zeros), float32 where the numpy path is float32 and float64 where it is: the velocity
    rows' difference is float64 (own velocity rounded to float32 first), then rounded."""
    max_speed, clip_t, n_scale, obs_d2, inv_d, inv_v, clip_o, rad_scale = consts
    big = np.float32(np.inf)
    zero = np.float32(0.0)
    r_nb, r_ob = nb_pos.shape[2], ob_pos.shape[2]
    key_nb = np.empty(r_nb, np.float32)
    key_ob = np.empty(r_ob, np.float32)
    s_nb = 6
    s_ob = 6 + 5 * m_rows
    for a, i in np.ndindex(own_pos.shape[0], own_pos.shape[1]):
        out[a, i, 0] = own_vel[a, i, 0] / max_speed
        out[a, i, 1] = own_vel[a, i, 1] / max_speed
        t0, t1 = target[a, i, 0] - own_pos[a, i, 0], target[a, i, 1] - own_pos[a, i, 1]
        dt = math.sqrt(t0 ** 2 + t1 ** 2)
        out[a, i, 2] = t0 / max(dt, 1e-6)
        out[a, i, 3] = t1 / max(dt, 1e-6)
        out[a, i, 4] = min(dt, clip_t) / clip_t
        out[a, i, 5] = n[a, i] / n_scale
        p0, p1 = np.float64(np.float32(own_pos[a, i, 0])), np.float64(np.float32(own_pos[a, i, 1]))
        v0, v1 = np.float64(np.float32(own_vel[a, i, 0])), np.float64(np.float32(own_vel[a, i, 1]))
        if m_rows > 0 and r_nb > 0:
            for j in range(r_nb):
                key_nb[j] = big
                if nb_valid[a, i, j]:
                    rn, re = np.float32(nb_pos[a, i, j, 0] - p0), np.float32(nb_pos[a, i, j, 1] - p1)
                    d2 = rn * rn + re * re
                    if d2 <= obs_d2:
                        key_nb[j] = d2
            for t in range(min(m_rows, r_nb)):
                best, jb = big, -1
                for j in range(r_nb):
                    if key_nb[j] < best:
                        best, jb = key_nb[j], j
                if jb < 0:
                    break
                key_nb[jb] = big
                rn, re = np.float32(nb_pos[a, i, jb, 0] - p0), np.float32(nb_pos[a, i, jb, 1] - p1)
                c = s_nb + 5 * t
                out[a, i, c] = rn * inv_d
                out[a, i, c + 1] = re * inv_d
                out[a, i, c + 2] = (nb_vel[a, i, jb, 0] - v0) * np.float64(inv_v)
                out[a, i, c + 3] = (nb_vel[a, i, jb, 1] - v1) * np.float64(inv_v)
                out[a, i, c + 4] = 1.0
        if k_rows > 0 and r_ob > 0:
            for j in range(r_ob):
                key_ob[j] = big
                if ob_valid[a, i, j]:
                    rn, re = np.float32(ob_pos[a, i, j, 0] - p0), np.float32(ob_pos[a, i, j, 1] - p1)
                    dc = np.float32(math.sqrt(np.float64(rn * rn + re * re)))
                    key_ob[j] = dc - np.float32(ob_rad[a, i, j])
            for t in range(min(k_rows, r_ob)):
                best, jb = big, -1
                for j in range(r_ob):
                    if key_ob[j] < best:
                        best, jb = key_ob[j], j
                if jb < 0:
                    break
                surf = key_ob[jb]
                key_ob[jb] = big
                rn, re = np.float32(ob_pos[a, i, jb, 0] - p0), np.float32(ob_pos[a, i, jb, 1] - p1)
                dc = np.float32(math.sqrt(np.float64(rn * rn + re * re)))
                inv = np.float32(1.0) / max(dc, np.float32(1e-6))
                rad = np.float32(ob_rad[a, i, jb])
                c = s_ob + 5 * t
                out[a, i, c] = rn * inv
                out[a, i, c + 1] = re * inv
                out[a, i, c + 2] = min(max(surf, zero), clip_o) / clip_o
                out[a, i, c + 3] = rad / rad_scale
                out[a, i, c + 4] = 1.0


_COMPILED = importlib.util.find_spec("numba") is not None
_compiled = False


def _compile() -> None:
    """numba on first use (the flying agent, one UAV a call, never needs it; ~0.7 s, ~65 MB)."""
    global _compiled, _observation_rows
    if not _compiled:
        from numba import njit

        _observation_rows = njit(cache=True)(_observation_rows)
        _compiled = True


def _observation_compiled(own_pos, own_vel, target, nb_pos, nb_vel, nb_valid, ob_pos, ob_rad, ob_valid, n, cfg,
                          lead, size):
    lay = cfg.layout
    out = np.zeros((size, lay.obs_dim), np.float32)
    f32 = np.float32
    consts = (float(cfg.max_speed_m_s), float(cfg.target_distance_clip_m), float(cfg.n_uavs_scale),
              f32(cfg.observation_distance_m ** 2), f32(1.0 / cfg.observation_distance_m), f32(0.5 / cfg.max_speed_m_s),
              f32(cfg.obstacle_distance_clip_m), f32(cfg.obstacle_radius_scale_m))
    # two leading axes as they come (the env's [B, N] broadcast views, never copied); others folded
    two = lead if len(lead) == 2 else (1, size)

    def fold(x, trailing):
        return x if len(lead) == 2 else x.reshape(two + trailing)

    rnb, rob = nb_pos.shape[-2], ob_pos.shape[-2]
    _compile()
    _observation_rows(fold(own_pos, (2,)), fold(own_vel, (2,)), fold(target, (2,)), fold(nb_pos, (rnb, 2)),
                      fold(nb_vel, (rnb, 2)), fold(nb_valid, (rnb,)), fold(ob_pos, (rob, 2)), fold(ob_rad, (rob,)),
                      fold(ob_valid, (rob,)), fold(np.broadcast_to(np.asarray(n, np.float64), lead), ()), consts,
                      lay.max_neighbours, lay.max_obstacles, out.reshape(two + (lay.obs_dim,)))
    return out.reshape(lead + (lay.obs_dim,))
