"""The follower's obstacle map: one Kalman filter per obstacle track, gating, assignment, lifecycle.

Owns the estimator that turns per-frame localised detections into a smoothed, persistent
list of obstacles: each track is a filterpy ``KalmanFilter`` on ``x = (n, e, r)`` (static
model) or ``x = (n, e, v_n, v_e, r)`` (slowly drifting, constant velocity); a frame's
observations are gated by the Mahalanobis distance of their position innovation, assigned
to tracks by ``scipy.optimize.linear_sum_assignment``, and the leftovers start tentative
tracks. A track is confirmed after ``birth_hits`` hits in its first ``birth_window`` in-view
frames and deleted after ``max_misses`` consecutive in-view misses. Frames that never arrive
(lost payloads) only advance the filters (:meth:`ObstacleMap.predict`): no evidence, no miss.

Why a linear filter, though the issue says EKF: after localisation the measurement
``z = (n, e, r)`` is linear in the state (``H`` selects), and even in pixels the nadir
camera's map is affine for a known pose, so the EKF's Jacobian is exact and the EKF *is*
this Kalman filter. Radius rides in the state so that one filter smooths both.

Pure pieces (tested on their own): :func:`mahalanobis_sq`, :func:`associate`,
:func:`step_lifecycle`, :func:`motion_model`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from comms.dataclass_config import dataclass_from_mapping

__all__ = [
    "ObstacleMapConfig",
    "Track",
    "Lifecycle",
    "ObstacleMap",
    "motion_model",
    "mahalanobis_sq",
    "associate",
    "step_lifecycle",
    "lifecycle_dead",
    "MOTION_MODELS",
]

MOTION_MODELS = ("static", "drift")


@dataclass(frozen=True)
class ObstacleMapConfig:
    """Estimator settings. Defaults: static obstacles seen by the shipped detector at 5 m."""

    motion_model: str = "static"
    """'static' (x = n, e, r) or 'drift' (x = n, e, v_n, v_e, r, constant velocity)."""
    position_random_walk_m2_s: float = 1e-4
    """Static model: position process noise (m^2 per s); keeps the filter from freezing
    so a slightly wrong early estimate can still move (1 cm/sqrt(s))."""
    drift_accel_std_m_s2: float = 0.02
    """Drift model: white-noise acceleration std (slowly drifting obstacles)."""
    initial_velocity_std_m_s: float = 0.2
    """Drift model: prior std of a new track's velocity."""
    radius_random_walk_m2_s: float = 1e-5
    default_position_std_m: float = 0.08
    """Measurement std used when update() gets no covariance (~0.5 px at 0.16 m/px)."""
    default_radius_std_m: float = 0.08
    gate_chi2: float = 13.8
    """Position-innovation Mahalanobis^2 gate; 13.8 = chi^2(2 dof) at 99.9 %: the detector's
    error has heavier tails than a Gaussian (partly visible discs), so a loose gate."""
    birth_hits: int = 3
    """M: hits needed ..."""
    birth_window: int = 5
    """... within the first N in-view frames of a track, or the tentative track is dropped."""
    max_misses: int = 4
    """A confirmed track dies after this many consecutive in-view misses."""
    view_margin_m: float = 0.6
    """A frame counts as a miss only for tracks at least this far inside its footprint:
    discs cut by the image border are detected unreliably (about one obstacle radius)."""
    min_score: float = 0.0
    """Observations with a lower detector score are ignored."""
    max_tracks: int = 64

    def __post_init__(self) -> None:
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"obstacle map: motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}")
        for name in ("position_random_walk_m2_s", "drift_accel_std_m_s2", "radius_random_walk_m2_s", "view_margin_m",
                     "min_score"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"obstacle map: {name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("initial_velocity_std_m_s", "default_position_std_m", "default_radius_std_m", "gate_chi2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"obstacle map: {name} must be > 0, got {getattr(self, name)!r}")
        if not 1 <= self.birth_hits <= self.birth_window:
            raise ValueError(f"obstacle map: need 1 <= birth_hits <= birth_window, got {self.birth_hits}, {self.birth_window}")
        if self.max_misses < 1 or self.max_tracks < 1:
            raise ValueError("obstacle map: max_misses and max_tracks must be >= 1")

    @property
    def dim_x(self) -> int:
        return 3 if self.motion_model == "static" else 5

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ObstacleMapConfig":
        return dataclass_from_mapping(cls, d, "obstacle map config")


@dataclass(frozen=True)
class Track:
    """One obstacle as the map believes it (a snapshot; the map keeps its own state)."""

    id: int
    ne_m: np.ndarray
    """[2] north, east position estimate, metres."""
    radius_m: float
    cov: np.ndarray
    """[2, 2] position covariance, m^2."""
    confidence: float
    """Share of hits over the track's last ``birth_window`` in-view frames, in [0, 1]."""
    confirmed: bool
    vel_ne_m_s: np.ndarray | None = None
    """[2] velocity estimate (drift model only)."""


# --------------------------------------------------------------------------------------
# pure pieces
def motion_model(cfg: ObstacleMapConfig, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) for a step of ``dt_s`` seconds; state order (n, e, [v_n, v_e,] r)."""
    dt = max(float(dt_s), 0.0)
    if cfg.motion_model == "static":
        F = np.eye(3)
        Q = np.diag([cfg.position_random_walk_m2_s * dt] * 2 + [cfg.radius_random_walk_m2_s * dt])
        return F, Q
    F = np.eye(5)
    F[0, 2] = F[1, 3] = dt
    # Q_discrete_white_noise orders (position, velocity) per axis; scatter it into ours
    q1 = Q_discrete_white_noise(dim=2, dt=dt, var=cfg.drift_accel_std_m_s2 ** 2) if dt > 0 else np.zeros((2, 2))
    Q = np.zeros((5, 5))
    for p, v in ((0, 2), (1, 3)):
        Q[np.ix_([p, v], [p, v])] = q1
    Q[4, 4] = cfg.radius_random_walk_m2_s * dt
    return F, Q


def measurement_matrix(cfg: ObstacleMapConfig) -> np.ndarray:
    """H [3, dim_x]: the observation is (n, e, r)."""
    H = np.zeros((3, cfg.dim_x))
    H[0, 0] = H[1, 1] = H[2, cfg.dim_x - 1] = 1.0
    return H


def mahalanobis_sq(y: np.ndarray, S: np.ndarray) -> np.ndarray:
    """y^T S^-1 y for innovations ``y`` [T, M, d] against per-track covariances ``S`` [T, M, d, d]."""
    sol = np.linalg.solve(S, y[..., None])[..., 0]
    return np.einsum("...i,...i->...", y, sol)


def associate(d2: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assign observations to tracks from gated costs ``d2`` [T, M] (Mahalanobis^2).

    Pairs beyond the gate are forbidden; among the rest the total cost is minimised.
    Returns (pairs [p, 2] of (track, observation), unmatched tracks, unmatched observations).
    """
    d2 = np.asarray(d2, np.float64)
    if d2.ndim != 2:
        raise ValueError(f"associate wants a [tracks, observations] cost matrix, got shape {d2.shape}")
    t, m = d2.shape
    pairs = np.zeros((0, 2), np.int64)
    if t and m:
        ok = d2 <= gate
        # forbidden pairs get a cost so large no feasible assignment would take them
        cost = np.where(ok, d2, 1e9)
        rows, cols = linear_sum_assignment(cost)
        keep = ok[rows, cols]
        pairs = np.stack((rows[keep], cols[keep]), axis=1).astype(np.int64)
    return (pairs, np.setdiff1d(np.arange(t), pairs[:, 0]).astype(np.int64),
            np.setdiff1d(np.arange(m), pairs[:, 1]).astype(np.int64))


@dataclass(frozen=True)
class Lifecycle:
    """A track's bookkeeping, updated once per frame in which the track was in view."""

    history: tuple[bool, ...] = (True,)
    """Hit (True) / miss (False) per in-view frame, oldest first; starts with the birth hit."""
    consecutive_misses: int = 0
    confirmed: bool = False


def step_lifecycle(state: Lifecycle, hit: bool, *, birth_hits: int, birth_window: int) -> Lifecycle:
    """Record one in-view frame. Confirm on ``birth_hits`` hits within the first ``birth_window`` frames."""
    history = state.history + (bool(hit),)
    misses = 0 if hit else state.consecutive_misses + 1
    confirmed = state.confirmed or (len(history) <= birth_window and sum(history) >= birth_hits)
    return Lifecycle(history=history[-birth_window:] if confirmed else history, consecutive_misses=misses,
                     confirmed=confirmed)


def lifecycle_dead(state: Lifecycle, *, birth_hits: int, birth_window: int, max_misses: int) -> bool:
    """A tentative track dies once it can no longer reach M hits in N frames; a confirmed one
    after ``max_misses`` consecutive misses."""
    if state.confirmed:
        return state.consecutive_misses >= max_misses
    remaining = birth_window - len(state.history)
    return sum(state.history) + remaining < birth_hits


def confidence(state: Lifecycle, birth_window: int) -> float:
    h = state.history[-birth_window:]
    return float(sum(h)) / len(h)


# --------------------------------------------------------------------------------------
# the map
class _TrackState:
    __slots__ = ("id", "kf", "life", "t_s")

    def __init__(self, id_: int, kf: KalmanFilter, t_s: float):
        self.id, self.kf, self.life, self.t_s = id_, kf, Lifecycle(), t_s


class ObstacleMap:
    """Per-follower obstacle map. Call :meth:`update` per received frame, :meth:`predict` per lost one.

    Times are seconds on any monotonic clock (sim time in SITL). :meth:`predict` refuses to go
    back in time; :meth:`update` with an older time (a late frame) is folded in at the map's
    current time and counted in ``late_frames``.
    """

    def __init__(self, config: ObstacleMapConfig | None = None):
        self.config = config or ObstacleMapConfig()
        self._tracks: list[_TrackState] = []
        self._next_id = 1
        self._t_s: float | None = None
        self._H = measurement_matrix(self.config)
        self.late_frames = 0
        """Frames whose time was older than the map's (folded in at the map's time)."""

    # -- time ------------------------------------------------------------------------
    def predict(self, t_s: float) -> None:
        """Advance every track to ``t_s`` (a frame that never arrived: covariances grow, nothing else)."""
        t_s = float(t_s)
        if self._t_s is not None and t_s < self._t_s - 1e-9:
            raise ValueError(f"obstacle map time went back from {self._t_s} s to {t_s} s")
        models: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # tracks mostly share their time
        for tr in self._tracks:
            dt = t_s - tr.t_s
            if dt == 0.0:
                continue  # F = I, Q = 0: the predict would leave x and P as they are (bit for bit)
            if dt not in models:
                models[dt] = motion_model(self.config, dt)
            F, Q = models[dt]
            tr.kf.predict(F=F, Q=Q)
            tr.t_s = t_s
        self._t_s = t_s

    # -- measurements ----------------------------------------------------------------
    def _cov_per_obs(self, measurement_cov, m: int) -> np.ndarray:
        c = self.config
        if measurement_cov is None:
            return np.broadcast_to(np.diag([c.default_position_std_m ** 2] * 2 + [c.default_radius_std_m ** 2]), (m, 3, 3))
        R = np.asarray(measurement_cov, np.float64)
        if R.shape == (2, 2):
            R3 = np.zeros((3, 3))
            R3[:2, :2], R3[2, 2] = R, c.default_radius_std_m ** 2
            R = R3
        if R.shape == (3, 3):
            return np.broadcast_to(R, (m, 3, 3))
        if R.shape == (m, 3, 3):
            return R
        raise ValueError(f"measurement_cov must be [3, 3], [2, 2] or [m, 3, 3] for z = (n, e, r); got {R.shape}")

    def update(self, obs: tuple[np.ndarray, np.ndarray, np.ndarray], t_s: float,
               measurement_cov: np.ndarray | None = None, *, footprint_ne_m: np.ndarray | None = None) -> None:
        """Fold in one received frame's observations ``(ne_m [m,2], radius_m [m], score [m])``.

        ``measurement_cov`` is the covariance of z = (n, e, r): [3, 3] for all, [m, 3, 3]
        per observation, [2, 2] for position only, or None (config default).
        ``footprint_ne_m`` [4, 2] is the frame's ground footprint: only tracks inside it
        (by ``view_margin_m``) count a miss when unobserved; None = every track was in view.
        """
        from .localise import points_in_footprint

        c = self.config
        ne, rad, score = (np.asarray(a, np.float64) for a in obs)
        ne = ne.reshape(-1, 2)
        rad, score = rad.reshape(-1), score.reshape(-1)
        if not (len(ne) == len(rad) == len(score)):
            raise ValueError(f"obs arrays disagree in length: ne {len(ne)}, radius {len(rad)}, score {len(score)}")
        keep = score >= c.min_score
        ne, rad = ne[keep], rad[keep]
        R_all = self._cov_per_obs(measurement_cov, len(keep))[keep]
        z = np.concatenate((ne, rad[:, None]), axis=1)
        if self._t_s is not None and float(t_s) < self._t_s:
            # a frame that arrives after the map has moved on (radio latency): fold it in at the
            # map's time; for static obstacles it carries the same information, and a filter
            # cannot be rolled back without keeping its history
            self.late_frames += 1
            t_s = self._t_s
        self.predict(t_s)

        # gate on position only: radius errors (partly visible discs) should not split tracks
        T, M = len(self._tracks), len(z)
        d2 = np.full((T, M), np.inf)
        if T and M:
            x = np.stack([tr.kf.x[:, 0] for tr in self._tracks])               # [T, dim_x]
            P = np.stack([tr.kf.P for tr in self._tracks])                     # [T, dim_x, dim_x]
            Hx = x @ self._H.T                                                  # [T, 3]
            HPHt = np.einsum("ij,tjk,lk->til", self._H, P, self._H)             # [T, 3, 3]
            y = z[None, :, :2] - Hx[:, None, :2]                                # [T, M, 2]
            S = HPHt[:, None, :2, :2] + R_all[None, :, :2, :2]                  # [T, M, 2, 2]
            d2 = mahalanobis_sq(y, S)
        pairs, lost, fresh = associate(d2, c.gate_chi2)

        for ti, mi in pairs:
            tr = self._tracks[ti]
            tr.kf.update(z[mi][:, None], R=R_all[mi], H=self._H)
            tr.life = step_lifecycle(tr.life, True, birth_hits=c.birth_hits, birth_window=c.birth_window)
        if len(lost):
            centres = np.stack([self._tracks[i].kf.x[:2, 0] for i in lost])
            seen = (np.ones(len(lost), bool) if footprint_ne_m is None
                    else points_in_footprint(centres, footprint_ne_m, margin_m=c.view_margin_m))
            for i, s in zip(lost, seen):
                if s:
                    tr = self._tracks[i]
                    tr.life = step_lifecycle(tr.life, False, birth_hits=c.birth_hits, birth_window=c.birth_window)
        self._tracks = [tr for tr in self._tracks if not lifecycle_dead(
            tr.life, birth_hits=c.birth_hits, birth_window=c.birth_window, max_misses=c.max_misses)]
        for mi in fresh:
            # an unassigned observation inside a known obstacle is a poor measurement of it,
            # not a new obstacle (two obstacles cannot overlap)
            if any(np.hypot(*(tr.kf.x[:2, 0] - z[mi, :2])) < tr.kf.x[-1, 0] for tr in self._tracks):
                continue
            self._birth(z[mi], R_all[mi])

    def _birth(self, z: np.ndarray, R: np.ndarray) -> None:
        c = self.config
        if len(self._tracks) >= c.max_tracks:
            worst = min(range(len(self._tracks)), key=lambda i: (self._tracks[i].life.confirmed,
                                                                 confidence(self._tracks[i].life, c.birth_window)))
            if self._tracks[worst].life.confirmed:
                return  # a full map of confirmed obstacles keeps them
            del self._tracks[worst]
        kf = KalmanFilter(dim_x=c.dim_x, dim_z=3)
        x = np.zeros(c.dim_x)
        x[:2], x[-1] = z[:2], z[2]
        kf.x = x[:, None]
        P = self._H.T @ R @ self._H  # the first measurement is the prior on what it observes
        if c.motion_model == "drift":
            P[2, 2] = P[3, 3] = c.initial_velocity_std_m_s ** 2
        kf.P = P
        kf.H = self._H
        tr = _TrackState(self._next_id, kf, float(self._t_s))
        tr.life = Lifecycle(confirmed=c.birth_hits <= 1)
        self._tracks.append(tr)
        self._next_id += 1

    # -- outputs ---------------------------------------------------------------------
    def tracks(self, *, include_tentative: bool = False) -> list[Track]:
        """Snapshot of the (confirmed) tracks, by id."""
        out = []
        for tr in self._tracks:
            if not (tr.life.confirmed or include_tentative):
                continue
            x = tr.kf.x[:, 0]
            out.append(Track(id=tr.id, ne_m=x[:2].copy(), radius_m=float(x[-1]), cov=tr.kf.P[:2, :2].copy(),
                             confidence=confidence(tr.life, self.config.birth_window), confirmed=tr.life.confirmed,
                             vel_ne_m_s=x[2:4].copy() if self.config.motion_model == "drift" else None))
        return out

    def as_arrays(self, k_max: int, *, reference_ne_m: np.ndarray | None = None,
                  include_tentative: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fixed-size form for the observation function: (centres [K,2], radii [K], valid [K] bool).

        Nearest to ``reference_ne_m`` first when given (so truncation drops the far ones),
        otherwise by id; rows beyond the track count are zeros with valid False.
        """
        trs = self.tracks(include_tentative=include_tentative)
        if reference_ne_m is not None:
            ref = np.asarray(reference_ne_m, np.float64).reshape(2)
            trs.sort(key=lambda t: float(np.hypot(*(t.ne_m - ref))))
        trs = trs[:k_max]
        centres, radii, valid = np.zeros((k_max, 2)), np.zeros(k_max), np.zeros(k_max, bool)
        for i, t in enumerate(trs):
            centres[i], radii[i], valid[i] = t.ne_m, t.radius_m, True
        return centres, radii, valid

    @property
    def time_s(self) -> float | None:
        return self._t_s

    def __len__(self) -> int:
        return len(self._tracks)
