"""Many worlds' obstacle maps in one pass: the training environment's form of :class:`ObstacleMap`.

Owns :class:`BatchedObstacleMaps`, B independent obstacle maps held as arrays (tracks in
birth order, the world axis first) and :func:`fold_frames`, which folds a list of frames
(each one world's received observations, or a lost frame that only advances the filters)
into them in one call. Per frame it computes what :meth:`ObstacleMap.update` /
:meth:`ObstacleMap.predict` compute for that world, in the same order:

1. every track predicted to the frame's time (``t = max(t_frame, map time)``, F and Q of
   :func:`motion_model`; a track already at ``t`` is left as it is);
2. position-innovation Mahalanobis^2 of each (track, observation) pair, gated at
   ``gate_chi2``; the min-cost assignment over the gated pairs (forbidden pairs cost 1e9,
   as :func:`associate` gives them to ``linear_sum_assignment``), here by the shortest
   augmenting path (Hungarian) method;
3. the Kalman update of each matched track in Joseph form, as filterpy's ``KalmanFilter.update``;
4. the M-of-N lifecycle (:func:`step_lifecycle`, :func:`lifecycle_dead`; the history kept
   as a bit mask, newest hit in bit 0): a hit for matched tracks, a miss for unmatched ones
   inside the footprint by ``view_margin_m``; dead tracks dropped, order kept;
5. births from the unassigned observations that lie outside every known disc, the
   lowest-(confirmed, confidence) tentative track making room when ``max_tracks`` are held.

:class:`ObstacleMap` (filterpy, textbook notation) stays the reference: the twin test
(``tests/test_obstacle_map_batched.py``) runs both on seeded worlds and finds the same tracks
(ids, births, deaths) with states within 1e-9; the arithmetic differs from LAPACK's only in
rounding (a 3x3 inverse by Gaussian elimination, products as plain sums). The kernel runs
compiled by numba (``cache=True``) once :func:`compile_kernels` has run (on first use), or
as plain Python without numba.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np

from .obstacle_map import ObstacleMapConfig, Track

COMPILED = importlib.util.find_spec("numba") is not None
"""numba compiles the kernel (a locked dependency); without it the plain Python runs."""

__all__ = ["BatchedObstacleMaps", "fold_frames", "compile_kernels", "COMPILED"]

_FORBIDDEN = 1e9  # the cost associate() gives a pair beyond the gate


# ---- the kernel (plain Python; numba compiles it on first use) -------------------------------

def _popcount(m):
    c = 0
    while m:
        c += m & 1
        m >>= 1
    return c


def _assign(cost, t, m, row_of_col):
    """Min-cost assignment of the ``t`` rows to the ``m`` columns of ``cost`` (t <= m): the
    shortest augmenting path method with row and column potentials; ``row_of_col[j]`` gets
    the row assigned to column j, or -1."""
    inf = np.inf
    u = np.zeros(t + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, np.int64)  # p[j]: row (1-based) on column j (1-based); column 0 is the root
    way = np.zeros(m + 1, np.int64)
    minv = np.empty(m + 1)
    used = np.zeros(m + 1, np.bool_)
    for i in range(1, t + 1):
        p[0] = i
        j0 = 0
        minv[:] = inf
        used[:] = False
        while True:
            used[j0] = True
            i0 = p[j0]
            delta = inf
            j1 = -1
            for j in range(1, m + 1):
                if not used[j]:
                    cur = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(m + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    for j in range(m):
        row_of_col[j] = p[j + 1] - 1


def _inv3(S, out):
    """out = S^-1 for a 3x3 S: Gauss-Jordan with partial pivoting."""
    a = np.empty((3, 6))
    for i in range(3):
        for j in range(3):
            a[i, j] = S[i, j]
            a[i, 3 + j] = 1.0 if i == j else 0.0
    for c in range(3):
        piv = c
        for r in range(c + 1, 3):
            if abs(a[r, c]) > abs(a[piv, c]):
                piv = r
        if piv != c:
            for j in range(6):
                a[c, j], a[piv, j] = a[piv, j], a[c, j]
        d = a[c, c]
        for j in range(6):
            a[c, j] /= d
        for r in range(3):
            if r != c:
                f = a[r, c]
                if f != 0.0:
                    for j in range(6):
                        a[r, j] -= f * a[c, j]
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 3 + j]


def _matmul(a, b, out):
    """out = a @ b, summed in index order (the same rounding every call)."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[k, j]
            out[i, j] = s


def _kf_update(x, P, z, R, sel, d):
    """Kalman update of one track (x [d], P [d, d] in place) with z [3] = H x + noise(R),
    H selecting the state entries ``sel``; P in Joseph form, as filterpy computes it."""
    PHT = np.empty((d, 3))
    for i in range(d):
        for k in range(3):
            PHT[i, k] = P[i, sel[k]]
    S = np.empty((3, 3))
    for k in range(3):
        for l in range(3):
            S[k, l] = PHT[sel[k], l] + R[k, l]
    SI = np.empty((3, 3))
    _inv3(S, SI)
    K = np.empty((d, 3))
    _matmul(PHT, SI, K)
    y = np.empty(3)
    for k in range(3):
        y[k] = z[k] - x[sel[k]]
    for i in range(d):
        s = 0.0
        for l in range(3):
            s += K[i, l] * y[l]
        x[i] += s
    IKH = np.zeros((d, d))
    for i in range(d):
        IKH[i, i] = 1.0
        for k in range(3):
            IKH[i, sel[k]] -= K[i, k]
    A = np.empty((d, d))
    _matmul(IKH, P, A)
    KR = np.empty((d, 3))
    _matmul(K, R, KR)
    for i in range(d):
        for j in range(d):
            s = 0.0
            for k in range(d):
                s += A[i, k] * IKH[j, k]
            s2 = 0.0
            for l in range(3):
                s2 += KR[i, l] * K[j, l]
            P[i, j] = s + s2


def _predict_world(w, t, x, P, tt, n, d, drift, q_pos, q_rad, q_acc_var):
    for j in range(n[w]):
        dt = t - tt[w, j]
        if dt == 0.0:
            continue
        dt = max(dt, 0.0)
        if drift:
            # x = F x, P = F P F^T + Q with F = I + dt (position <- velocity)
            for a in range(2):
                x[w, j, a] += dt * x[w, j, 2 + a]
            Pj = P[w, j]
            FP = np.empty((d, d))
            for i in range(d):
                for k in range(d):
                    FP[i, k] = Pj[i, k] + (dt * Pj[i + 2, k] if i < 2 else 0.0)
            for i in range(d):
                for k in range(d):
                    Pj[i, k] = FP[i, k] + (dt * FP[i, k + 2] if k < 2 else 0.0)
            q11, q12, q22 = 0.25 * dt ** 4 * q_acc_var, 0.5 * dt ** 3 * q_acc_var, dt ** 2 * q_acc_var
            for a in range(2):
                Pj[a, a] += q11
                Pj[a, 2 + a] += q12
                Pj[2 + a, a] += q12
                Pj[2 + a, 2 + a] += q22
            Pj[4, 4] += q_rad * dt
        else:
            P[w, j, 0, 0] += q_pos * dt
            P[w, j, 1, 1] += q_pos * dt
            P[w, j, 2, 2] += q_rad * dt
        tt[w, j] = t


def _in_footprint(pn, pe, fp, margin):
    area2 = 0.0
    for k in range(4):
        k1 = (k + 1) % 4
        area2 += fp[k, 0] * fp[k1, 1] - fp[k1, 0] * fp[k, 1]
    sgn = 1.0 if area2 > 0 else (-1.0 if area2 < 0 else 0.0)
    for k in range(4):
        k1 = (k + 1) % 4
        en, ee = fp[k1, 0] - fp[k, 0], fp[k1, 1] - fp[k, 1]
        signed = (en * (pe - fp[k, 1]) - ee * (pn - fp[k, 0])) / math.hypot(en, ee)
        if not sgn * signed >= margin:
            return False
    return True


def _alive(hist, hlen, miss, conf, hits, window, max_misses):
    if conf:
        return miss < max_misses
    return _popcount(hist) + (window - hlen) >= hits


def _step_life(hist, hlen, miss, conf, w, j, hit, hits, window):
    h = (hist[w, j] << 1) | (1 if hit else 0)
    ln = hlen[w, j] + 1
    miss[w, j] = 0 if hit else miss[w, j] + 1
    c = conf[w, j] or (ln <= window and _popcount(h) >= hits)
    if c:
        h &= (1 << window) - 1
        ln = min(ln, window)
    hist[w, j], hlen[w, j], conf[w, j] = h, ln, c


def _move_track(w, src, dst, x, P, tt, ids, hist, hlen, miss, conf):
    x[w, dst] = x[w, src]
    P[w, dst] = P[w, src]
    tt[w, dst], ids[w, dst], hist[w, dst] = tt[w, src], ids[w, src], hist[w, src]
    hlen[w, dst], miss[w, dst], conf[w, dst] = hlen[w, src], miss[w, src], conf[w, src]


def _fold(worlds, t_frame, has_obs, z_all, m_all, R_all, fp_all, has_fp,
          x, P, tt, ids, hist, hlen, miss, conf, n, next_id, t_map, late,
          drift, q_pos, q_rad, q_acc_var, init_vel_var, gate, hits, window, max_misses, margin, max_tracks):
    d = x.shape[2]
    sel = np.array([0, 1, d - 1], np.int64)
    for f in range(len(worlds)):
        w = worlds[f]
        t = t_frame[f]
        tm = t_map[w]
        if has_obs[f] and not math.isnan(tm) and t < tm:
            late[w] += 1  # a late frame is folded in at the map's time
        if not math.isnan(tm) and tm > t:
            t = tm
        _predict_world(w, t, x, P, tt, n, d, drift, q_pos, q_rad, q_acc_var)
        t_map[w] = t
        if not has_obs[f]:
            continue
        T, M = n[w], m_all[f]
        z, R = z_all[f], R_all[f]
        # gate and assign on position only
        cost = np.empty((T, M))
        for i in range(T):
            for k in range(M):
                y0, y1 = z[k, 0] - x[w, i, 0], z[k, 1] - x[w, i, 1]
                s00, s01 = P[w, i, 0, 0] + R[0, 0], P[w, i, 0, 1] + R[0, 1]
                s10, s11 = P[w, i, 1, 0] + R[1, 0], P[w, i, 1, 1] + R[1, 1]
                det = s00 * s11 - s01 * s10
                d2 = y0 * (s11 * y0 - s01 * y1) / det + y1 * (s00 * y1 - s10 * y0) / det
                cost[i, k] = d2 if d2 <= gate else _FORBIDDEN
        obs_of = np.full(T, -1, np.int64)
        track_of = np.full(M, -1, np.int64)
        if T and M:
            if T <= M:
                rows = np.empty(M, np.int64)
                _assign(cost, T, M, rows)
                for k in range(M):
                    if rows[k] >= 0 and cost[rows[k], k] <= gate:
                        obs_of[rows[k]], track_of[k] = k, rows[k]
            else:
                cols = np.empty(T, np.int64)
                _assign(cost.T.copy(), M, T, cols)
                for i in range(T):
                    if cols[i] >= 0 and cost[i, cols[i]] <= gate:
                        obs_of[i], track_of[cols[i]] = cols[i], i
        for i in range(T):
            if obs_of[i] >= 0:
                _kf_update(x[w, i], P[w, i], z[obs_of[i]], R, sel, d)
                _step_life(hist, hlen, miss, conf, w, i, True, hits, window)
            elif not has_fp[f] or _in_footprint(x[w, i, 0], x[w, i, 1], fp_all[f], margin):
                _step_life(hist, hlen, miss, conf, w, i, False, hits, window)
        kept = 0
        for i in range(T):
            if _alive(hist[w, i], hlen[w, i], miss[w, i], conf[w, i], hits, window, max_misses):
                if kept != i:
                    _move_track(w, i, kept, x, P, tt, ids, hist, hlen, miss, conf)
                kept += 1
        n[w] = kept
        for k in range(M):
            if track_of[k] >= 0:
                continue
            inside = False
            for i in range(n[w]):  # a poor measurement of a known disc, not a new one
                if math.hypot(x[w, i, 0] - z[k, 0], x[w, i, 1] - z[k, 1]) < x[w, i, d - 1]:
                    inside = True
                    break
            if inside:
                continue
            if n[w] >= max_tracks:
                worst, wc, wconf = 0, True, np.inf
                for i in range(n[w]):
                    ln = min(hlen[w, i], window)
                    ci = _popcount(hist[w, i] & ((1 << window) - 1)) / ln
                    if (not conf[w, i] and wc) or (conf[w, i] == wc and ci < wconf):
                        worst, wc, wconf = i, conf[w, i], ci
                if wc:
                    continue  # a full map of confirmed obstacles keeps them
                for i in range(worst + 1, n[w]):
                    _move_track(w, i, i - 1, x, P, tt, ids, hist, hlen, miss, conf)
                n[w] -= 1
            j = n[w]
            x[w, j] = 0.0
            x[w, j, 0], x[w, j, 1], x[w, j, d - 1] = z[k, 0], z[k, 1], z[k, 2]
            P[w, j] = 0.0
            for a in range(3):
                for b in range(3):
                    P[w, j, sel[a], sel[b]] = R[a, b]
            if drift:
                P[w, j, 2, 2] = init_vel_var
                P[w, j, 3, 3] = init_vel_var
            tt[w, j] = t_map[w]
            ids[w, j] = next_id[w]
            next_id[w] += 1
            hist[w, j], hlen[w, j], miss[w, j], conf[w, j] = 1, 1, 0, hits <= 1
            n[w] += 1


def _write_arrays(worlds, x, n, conf, ctr, rad, val):
    d = x.shape[2]
    k_max = ctr.shape[1]
    for f in range(len(worlds)):
        w = worlds[f]
        r = 0
        for i in range(n[w]):
            if conf[w, i] and r < k_max:
                ctr[w, r, 0], ctr[w, r, 1], rad[w, r], val[w, r] = x[w, i, 0], x[w, i, 1], x[w, i, d - 1], True
                r += 1
        for i in range(r, k_max):
            ctr[w, i, 0], ctr[w, i, 1], rad[w, i], val[w, i] = 0.0, 0.0, 0.0, False


_compiled = False


def compile_kernels() -> None:
    """Wrap the kernel with numba (``cache=True``) on first use, not at import (numba costs
    ~0.7 s and ~65 MB to load); a no-op without numba or once done."""
    global _compiled, _popcount, _assign, _inv3, _matmul, _kf_update, _predict_world, _in_footprint, _alive, _step_life
    global _move_track, _fold, _write_arrays
    if _compiled or not COMPILED:
        return
    from numba import njit

    _popcount = njit(cache=True)(_popcount)
    _assign = njit(cache=True)(_assign)
    _inv3 = njit(cache=True)(_inv3)
    _matmul = njit(cache=True)(_matmul)
    _kf_update = njit(cache=True)(_kf_update)
    _predict_world = njit(cache=True)(_predict_world)
    _in_footprint = njit(cache=True)(_in_footprint)
    _alive = njit(cache=True)(_alive)
    _step_life = njit(cache=True)(_step_life)
    _move_track = njit(cache=True)(_move_track)
    _fold = njit(cache=True)(_fold)
    _write_arrays = njit(cache=True)(_write_arrays)
    _compiled = True


# ---- the maps ----------------------------------------------------------------------------------

class BatchedObstacleMaps:
    """B obstacle maps with :class:`ObstacleMap`'s behaviour, stepped together by :meth:`fold`.

    State per world ``w`` (tracks ``0 .. n[w]-1`` in birth order): ``x [B, T, dim_x]``,
    ``P [B, T, dim_x, dim_x]``, each track's filter time ``tt``, ``ids``, the lifecycle (hit
    history bit mask ``hist`` and its length ``hlen``, ``miss``, ``conf``), ``next_id``, the
    map time ``t_map`` (NaN: none yet) and ``late_frames``.
    """

    def __init__(self, batch: int, config: ObstacleMapConfig | None = None, *, compiled: bool = True):
        self.config = c = config or ObstacleMapConfig()
        if c.birth_window > 62:
            raise ValueError(f"batched obstacle maps keep the hit history in 64 bits: birth_window must be <= 62, "
                             f"got {c.birth_window}")
        self.b = int(batch)
        if compiled:
            compile_kernels()
        T, d = c.max_tracks, c.dim_x
        self.x = np.zeros((batch, T, d))
        self.P = np.zeros((batch, T, d, d))
        self.tt = np.zeros((batch, T))
        self.ids = np.zeros((batch, T), np.int64)
        self.hist = np.zeros((batch, T), np.int64)
        self.hlen = np.zeros((batch, T), np.int64)
        self.miss = np.zeros((batch, T), np.int64)
        self.conf = np.zeros((batch, T), np.bool_)
        self.n = np.zeros(batch, np.int64)
        self.next_id = np.ones(batch, np.int64)
        self.t_map = np.full(batch, np.nan)
        self.late_frames = np.zeros(batch, np.int64)

    def reset(self, idx) -> None:
        idx = np.asarray(idx, np.int64).reshape(-1)
        self.n[idx] = 0
        self.next_id[idx] = 1
        self.t_map[idx] = np.nan
        self.late_frames[idx] = 0

    def fold(self, worlds, t_s, obs: list | None, R, footprints=None) -> None:
        """Fold frames into their worlds, in order: frame ``f`` is world ``worlds[f]`` at ``t_s[f]``
        with observations ``obs[f] = (ne [m, 2], radius [m], score [m])`` or None (a lost frame:
        predict only; ``obs`` None: every frame lost). ``R``: the covariance of z = (n, e, r),
        [3, 3] for all or [F, 3, 3]. ``footprints`` [F, 4, 2] (None: every track in view).

        A frame older than its map is folded in at the map's time (a late frame, counted in
        ``late_frames`` when it carries observations); prediction never goes back."""
        c = self.config
        worlds = np.asarray(worlds, np.int64).reshape(-1)
        F = len(worlds)
        t_s = np.broadcast_to(np.asarray(t_s, np.float64), (F,)).copy()
        obs = [None] * F if obs is None else list(obs)
        if len(obs) != F:
            raise ValueError(f"fold: {F} worlds but {len(obs)} observation sets")
        kept = []
        for o in obs:
            if o is None:
                kept.append(None)
                continue
            ne, rad, score = (np.asarray(a, np.float64) for a in o)
            ne, rad, score = ne.reshape(-1, 2), rad.reshape(-1), score.reshape(-1)
            if not (len(ne) == len(rad) == len(score)):
                raise ValueError(f"obs arrays disagree in length: ne {len(ne)}, radius {len(rad)}, score {len(score)}")
            k = score >= c.min_score
            kept.append(np.concatenate((ne[k], rad[k, None]), axis=1))
        m = np.array([0 if z is None else len(z) for z in kept], np.int64)
        z_all = np.zeros((F, max(int(m.max(initial=0)), 1), 3))
        for f, z in enumerate(kept):
            if z is not None:
                z_all[f, :len(z)] = z
        self.fold_packed(worlds, t_s, np.array([z is not None for z in kept], np.bool_), z_all, m, R, footprints)

    def fold_packed(self, worlds: np.ndarray, t_s: np.ndarray, has_obs: np.ndarray, z: np.ndarray, m: np.ndarray, R,
                    footprints: np.ndarray | None = None) -> None:
        """:meth:`fold` with the observations packed: frame ``f``'s z = (n, e, r) rows are
        ``z[f, :m[f]]`` (every one kept: no score filter), ``has_obs[f]`` False for a lost frame."""
        c = self.config
        worlds = np.asarray(worlds, np.int64).reshape(-1)
        F = len(worlds)
        R = np.asarray(R, np.float64)
        if R.shape not in ((3, 3), (F, 3, 3)):
            raise ValueError(f"fold: R must be [3, 3] or [{F}, 3, 3] for z = (n, e, r); got {R.shape}")
        R_all = np.empty((F, 3, 3))  # a fresh writable array: one compiled signature
        R_all[:] = R
        has_fp = footprints is not None
        fp = np.zeros((F, 4, 2)) if footprints is None else np.ascontiguousarray(footprints, np.float64).reshape(F, 4, 2)
        _fold(worlds, np.asarray(t_s, np.float64), np.asarray(has_obs, np.bool_), np.ascontiguousarray(z, np.float64),
              np.asarray(m, np.int64), R_all, fp, np.full(F, has_fp, np.bool_),
              self.x, self.P, self.tt, self.ids, self.hist, self.hlen, self.miss, self.conf, self.n, self.next_id,
              self.t_map, self.late_frames, c.motion_model == "drift", c.position_random_walk_m2_s,
              c.radius_random_walk_m2_s, c.drift_accel_std_m_s2 ** 2, c.initial_velocity_std_m_s ** 2, c.gate_chi2,
              c.birth_hits, c.birth_window, c.max_misses, c.view_margin_m, c.max_tracks)

    def write_arrays(self, worlds, ctr: np.ndarray, rad: np.ndarray, val: np.ndarray) -> None:
        """Rows ``worlds`` of (ctr [B, K, 2], rad [B, K], val [B, K]) := the confirmed tracks, in
        birth order, as :meth:`ObstacleMap.as_arrays` (K) gives them."""
        _write_arrays(np.asarray(worlds, np.int64).reshape(-1), self.x, self.n, self.conf, ctr, rad, val)

    def time_s(self, w: int) -> float | None:
        t = float(self.t_map[w])
        return None if math.isnan(t) else t

    def tracks(self, w: int, *, include_tentative: bool = False) -> list[Track]:
        """World ``w``'s tracks as :meth:`ObstacleMap.tracks` snapshots them."""
        c = self.config
        out = []
        for i in range(int(self.n[w])):
            if not (self.conf[w, i] or include_tentative):
                continue
            x = self.x[w, i]
            ln = min(int(self.hlen[w, i]), c.birth_window)
            h = int(self.hist[w, i]) & ((1 << c.birth_window) - 1)
            out.append(Track(id=int(self.ids[w, i]), ne_m=x[:2].copy(), radius_m=float(x[-1]),
                             cov=self.P[w, i, :2, :2].copy(), confidence=bin(h).count("1") / ln,
                             confirmed=bool(self.conf[w, i]),
                             vel_ne_m_s=x[2:4].copy() if c.motion_model == "drift" else None))
        return out
