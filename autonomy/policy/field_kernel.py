"""The route planner's field kernel: shortest-path distances to a target over grid windows,
many windows in one call.

A window (origin, shape, target, the discs it plans round) becomes two arrays: ``dist``, the
length of the shortest 8-connected path from each cell centre to the target, and ``pred``,
each cell's next cell on that path (``H*W``: the cell is a seed, from which the path runs
straight to the target; -9999: no path). The grid, as :func:`autonomy.policy.geodesic.geodesic_field`
documents it:

- a cell is blocked when its centre lies within ``radius + inflate_m`` of a disc; the arena
  outside the window counts as blocked (the caller clips the window to the arena);
- a step costs its length times the mean of its two cells' costs, a cell's cost being
  ``1 + clearance_weight * clip(1 - gap / clearance_m, 0, 1)`` (``gap``: the distance from
  its centre to the nearest inflated surface); a diagonal step needs both side cells free;
- seeds: the target's own cell (at the hop to the target) and, on each window edge that is
  not the arena's, every free cell that sees the target in a straight line past every
  inflated disc (at that straight distance); a cell seeded twice gets the sum of the two
  (as the sparse-graph formulation this replaced summed duplicate edges), plus 1e-9 each.

Ties between equal-length paths go to the cell settled first, the heap ordered by
(distance, cell index): the same answer from :func:`build_fields` (compiled with numba,
``cache=True``) and :func:`build_fields_reference` (the readable loop over :mod:`heapq`).
"""

from __future__ import annotations

import heapq
import importlib.util
import math

import numpy as np

COMPILED = importlib.util.find_spec("numba") is not None
"""numba compiles the kernels (a locked dependency); without it the references run (~100x slower)."""

__all__ = ["build_fields", "build_fields_reference", "segments_blocked", "distances_at", "compile_kernels", "NO_PATH",
           "COMPILED"]

NO_PATH = -9999
_SQRT2 = math.sqrt(2.0)
_DI = np.array([-1, -1, -1, 0, 0, 1, 1, 1], np.int64)
_DJ = np.array([-1, 0, 1, -1, 1, -1, 0, 1], np.int64)
_W = np.where((_DI != 0) & (_DJ != 0), _SQRT2, 1.0)


# ---- the readable reference ------------------------------------------------------------------

def build_fields_reference(origin: np.ndarray, shape: np.ndarray, target: np.ndarray, centres: np.ndarray,
                           radii: np.ndarray, valid: np.ndarray, rows: np.ndarray, edges: np.ndarray,
                           res: float, infl: float, clear_m: float, clear_w: float,
                           dist_out: np.ndarray, pred_out: np.ndarray) -> None:
    """Fields ``f`` of the windows ``origin [F, 2]`` (centre of cell (0, 0)), ``shape [F, 2]``,
    ``target [F, 2]`` round the discs ``centres [F, K, 2]``/``radii [F, K]`` where ``valid
    [F, K]``, written to row ``rows[f]`` of ``dist_out``/``pred_out`` (cells ``i * W + j``;
    columns past ``H * W`` untouched). ``edges [F, 4]``: which window edges (north low, north
    high, east low, east high) lie short of the arena's and so seed."""
    for f in range(len(rows)):
        h, w = int(shape[f, 0]), int(shape[f, 1])
        n = h * w
        o, t = origin[f], target[f]
        c, r = centres[f][valid[f]], radii[f][valid[f]]
        cn = o[0] + res * np.arange(h, dtype=np.float64)
        ce = o[1] + res * np.arange(w, dtype=np.float64)
        free = np.ones((h, w), bool)
        cost = np.ones((h, w))
        rr = r + infl
        if len(c):
            dn = cn[:, None, None] - c[None, None, :, 0]
            de = ce[None, :, None] - c[None, None, :, 1]
            d2 = dn * dn + de * de
            free = ~(d2 < rr * rr).any(-1)
            if clear_m > 0 and clear_w > 0:
                gap = (np.sqrt(d2) - rr).min(-1)
                cost = 1.0 + clear_w * np.clip(1.0 - gap / clear_m, 0.0, 1.0)
        seed = {}
        ti, tj = int(np.rint((t[0] - o[0]) / res)), int(np.rint((t[1] - o[1]) / res))
        if 0 <= ti < h and 0 <= tj < w and free[ti, tj]:
            dt0, dt1 = cn[ti] - t[0], ce[tj] - t[1]
            seed[ti * w + tj] = math.sqrt(dt0 * dt0 + dt1 * dt1) + 1e-9
        edge = edges[f]
        for i in range(h):
            for j in range(w):
                if not free[i, j] or not ((edge[0] and i == 0) or (edge[1] and i == h - 1)
                                          or (edge[2] and j == 0) or (edge[3] and j == w - 1)):
                    continue
                p0, p1 = cn[i], ce[j]
                if _sees(p0, p1, t[0], t[1], c, rr):
                    d0, d1 = p0 - t[0], p1 - t[1]
                    seed[i * w + j] = seed.get(i * w + j, 0.0) + (math.sqrt(d0 * d0 + d1 * d1) + 1e-9)
        dist = np.full(n, np.inf)
        pred = np.full(n, NO_PATH, np.int64)
        heap = []
        for cell in sorted(seed):
            dist[cell], pred[cell] = seed[cell], n
            heap.append((seed[cell], cell))
        heapq.heapify(heap)
        done = np.zeros(n, bool)
        while heap:
            d, u = heapq.heappop(heap)
            if done[u] or d > dist[u]:
                continue
            done[u] = True
            ui, uj = divmod(u, w)
            for k in range(8):
                vi, vj = ui + _DI[k], uj + _DJ[k]
                if not (0 <= vi < h and 0 <= vj < w and free[vi, vj]):
                    continue
                if _DI[k] and _DJ[k] and not (free[vi, uj] and free[ui, vj]):
                    continue
                v = vi * w + vj
                nd = d + _W[k] * res * 0.5 * (cost[ui, uj] + cost[vi, vj])
                if not done[v] and nd < dist[v]:
                    dist[v], pred[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        dist_out[rows[f], :n] = dist
        pred_out[rows[f], :n] = pred


def _sees(p0, p1, t0, t1, c, rr) -> bool:
    """Whether the segment (p0, p1) -> (t0, t1) clears every disc ``c``/``rr`` (inflated radius)."""
    d0, d1 = t0 - p0, t1 - p1
    L2 = max(d0 * d0 + d1 * d1, 1e-12)
    for k in range(len(c)):
        s = min(max(((c[k, 0] - p0) * d0 + (c[k, 1] - p1) * d1) / L2, 0.0), 1.0)
        g0, g1 = c[k, 0] - (p0 + s * d0), c[k, 1] - (p1 + s * d1)
        if g0 * g0 + g1 * g1 < rr[k] * rr[k]:
            return False
    return True


# ---- the compiled kernel ---------------------------------------------------------------------

def _kernel(origin, shape, target, centres, radii, valid, rows, edges, res, infl, clear_m, clear_w,
            dist_out, pred_out):
    nf = rows.shape[0]
    kmax = radii.shape[1]
    nmax = 1
    for f in range(nf):
        nmax = max(nmax, shape[f, 0] * shape[f, 1])
    free = np.empty(nmax, np.bool_)
    cost = np.empty(nmax)
    dist = np.empty(nmax)
    done = np.empty(nmax, np.bool_)
    seedw = np.empty(nmax)
    hk = np.empty(8 * nmax + 8)            # the heap: keys and cells, lazy deletion
    hv = np.empty(8 * nmax + 8, np.int64)
    cx = np.empty(kmax)
    cy = np.empty(kmax)
    rr = np.empty(kmax)
    for f in range(nf):
        h, w = shape[f, 0], shape[f, 1]
        n = h * w
        o0, o1, t0, t1 = origin[f, 0], origin[f, 1], target[f, 0], target[f, 1]
        row = rows[f]
        nk = 0
        for k in range(kmax):
            if valid[f, k]:
                cx[nk], cy[nk], rr[nk] = centres[f, k, 0], centres[f, k, 1], radii[f, k] + infl
                nk += 1
        soft = clear_m > 0 and clear_w > 0 and nk > 0
        for i in range(h):
            pn = o0 + res * i
            for j in range(w):
                pe = o1 + res * j
                c = i * w + j
                fr = True
                gap = np.inf
                for k in range(nk):
                    dn, de = pn - cx[k], pe - cy[k]
                    d2 = dn * dn + de * de
                    if d2 < rr[k] * rr[k]:
                        fr = False
                    if soft:
                        gap = min(gap, math.sqrt(d2) - rr[k])
                free[c] = fr
                cost[c] = 1.0 + clear_w * min(max(1.0 - gap / clear_m, 0.0), 1.0) if soft else 1.0
                seedw[c] = 0.0
                dist[c] = np.inf
                done[c] = False
                pred_out[row, c] = -9999
        # seeds
        ti, tj = int(np.rint((t0 - o0) / res)), int(np.rint((t1 - o1) / res))
        if 0 <= ti < h and 0 <= tj < w and free[ti * w + tj]:
            dt0, dt1 = (o0 + res * ti) - t0, (o1 + res * tj) - t1
            seedw[ti * w + tj] = math.sqrt(dt0 * dt0 + dt1 * dt1) + 1e-9
        e0, e1, e2, e3 = edges[f, 0], edges[f, 1], edges[f, 2], edges[f, 3]
        for i in range(h):
            for j in range(w):
                c = i * w + j
                if not free[c] or not ((e0 and i == 0) or (e1 and i == h - 1) or (e2 and j == 0) or (e3 and j == w - 1)):
                    continue
                p0, p1 = o0 + res * i, o1 + res * j
                d0, d1 = t0 - p0, t1 - p1
                L2 = max(d0 * d0 + d1 * d1, 1e-12)
                seen = True
                for k in range(nk):
                    s = min(max(((cx[k] - p0) * d0 + (cy[k] - p1) * d1) / L2, 0.0), 1.0)
                    g0, g1 = cx[k] - (p0 + s * d0), cy[k] - (p1 + s * d1)
                    if g0 * g0 + g1 * g1 < rr[k] * rr[k]:
                        seen = False
                        break
                if seen:
                    q0, q1 = p0 - t0, p1 - t1
                    seedw[c] += math.sqrt(q0 * q0 + q1 * q1) + 1e-9
        size = 0
        for c in range(n):
            if seedw[c] > 0.0:
                dist[c] = seedw[c]
                pred_out[row, c] = n
                size = _push(hk, hv, size, seedw[c], c)
        while size > 0:
            d, u = hk[0], hv[0]
            size = _pop(hk, hv, size)
            if done[u] or d > dist[u]:
                continue
            done[u] = True
            ui, uj = u // w, u % w
            for k in range(8):
                vi, vj = ui + _DI[k], uj + _DJ[k]
                if vi < 0 or vi >= h or vj < 0 or vj >= w or not free[vi * w + vj]:
                    continue
                if _DI[k] != 0 and _DJ[k] != 0 and not (free[vi * w + uj] and free[ui * w + vj]):
                    continue
                v = vi * w + vj
                nd = d + _W[k] * res * 0.5 * (cost[u] + cost[v])
                if not done[v] and nd < dist[v]:
                    dist[v] = nd
                    pred_out[row, v] = u
                    size = _push(hk, hv, size, nd, v)
        for c in range(n):
            dist_out[row, c] = dist[c]


def _less(ka, va, kb, vb):
    return ka < kb or (ka == kb and va < vb)


def _push(hk, hv, size, key, val):
    i = size
    hk[i], hv[i] = key, val
    while i > 0:
        p = (i - 1) // 2
        if _less(hk[i], hv[i], hk[p], hv[p]):
            hk[i], hk[p] = hk[p], hk[i]
            hv[i], hv[p] = hv[p], hv[i]
            i = p
        else:
            break
    return size + 1


def _pop(hk, hv, size):
    size -= 1
    hk[0], hv[0] = hk[size], hv[size]
    i = 0
    while True:
        a, b = 2 * i + 1, 2 * i + 2
        m = i
        if a < size and _less(hk[a], hv[a], hk[m], hv[m]):
            m = a
        if b < size and _less(hk[b], hv[b], hk[m], hv[m]):
            m = b
        if m == i:
            return size
        hk[i], hk[m] = hk[m], hk[i]
        hv[i], hv[m] = hv[m], hv[i]
        i = m


def _segments_kernel(p0, p1, centres, radii, valid, infl, out):
    for m in range(p0.shape[0]):
        a0, a1 = p0[m, 0], p0[m, 1]
        d0, d1 = p1[m, 0] - a0, p1[m, 1] - a1
        L2 = max(d0 * d0 + d1 * d1, 1e-12)
        hit = False
        for k in range(centres.shape[1]):
            if not valid[m, k]:
                continue
            c0, c1 = centres[m, k, 0], centres[m, k, 1]
            t = min(max(((c0 - a0) * d0 + (c1 - a1) * d1) / L2, 0.0), 1.0)
            g0, g1 = c0 - (a0 + t * d0), c1 - (a1 + t * d1)
            rr = radii[m, k] + infl
            if g0 * g0 + g1 * g1 < rr * rr:
                hit = True
                break
        out[m] = hit


def _distance_kernel(dist, origin, shape, rows, p, res, out_d, out_c):
    for m in range(p.shape[0]):
        r = rows[m]
        h, w = shape[r, 0], shape[r, 1]
        o0, o1 = origin[r, 0], origin[r, 1]
        ci, cj = int(np.rint((p[m, 0] - o0) / res)), int(np.rint((p[m, 1] - o1) / res))
        best, cell = np.inf, -1
        for di in range(-2, 3):
            i = ci + di
            for dj in range(-2, 3):
                j = cj + dj
                if i < 0 or i >= h or j < 0 or j >= w:
                    continue
                e0, e1 = p[m, 0] - (o0 + res * i), p[m, 1] - (o1 + res * j)
                v = dist[r, i * w + j] + math.sqrt(e0 * e0 + e1 * e1)
                if v < best:
                    best, cell = v, i * w + j
        out_d[m], out_c[m] = best, cell


_compiled = False


def compile_kernels() -> None:
    """Wrap the kernels with numba (``cache=True``: compiled once per machine, loaded after) on
    their first use, not at import: numba costs ~0.7 s and ~65 MB, which a process that never
    plans (a launcher, a config check) should not pay."""
    global _compiled, _distance_kernel, _segments_kernel, _less, _push, _pop, _kernel
    if _compiled:
        return
    from numba import njit

    _distance_kernel = njit(cache=True)(_distance_kernel)
    _segments_kernel = njit(cache=True)(_segments_kernel)
    _less = njit(cache=True, inline="always")(_less)
    _push = njit(cache=True)(_push)
    _pop = njit(cache=True)(_pop)
    _kernel = njit(cache=True)(_kernel)
    _compiled = True


def build_fields(origin: np.ndarray, shape: np.ndarray, target: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                 valid: np.ndarray, rows: np.ndarray, edges: np.ndarray, res: float, infl: float,
                 clear_m: float, clear_w: float, dist_out: np.ndarray, pred_out: np.ndarray) -> None:
    """:func:`build_fields_reference`, compiled: every field in one call."""
    f = len(rows)
    if f == 0:
        return
    if not COMPILED:  # pragma: no cover
        return build_fields_reference(origin, shape, target, centres, radii, valid, rows, edges, res, infl,
                                      clear_m, clear_w, dist_out, pred_out)
    k = centres.shape[1] if centres.ndim == 3 else 0
    compile_kernels()
    _kernel(np.ascontiguousarray(origin, np.float64), np.ascontiguousarray(shape, np.int64),
            np.ascontiguousarray(target, np.float64), np.ascontiguousarray(centres, np.float64).reshape(f, k, 2),
            np.ascontiguousarray(radii, np.float64).reshape(f, k), np.ascontiguousarray(valid, np.bool_).reshape(f, k),
            np.ascontiguousarray(rows, np.int64), np.ascontiguousarray(edges, np.bool_).reshape(f, 4),
            float(res), float(infl), float(clear_m), float(clear_w), dist_out, pred_out)


def segments_blocked(p0: np.ndarray, p1: np.ndarray, centres: np.ndarray, radii: np.ndarray, valid: np.ndarray,
                     inflate_m: float) -> np.ndarray:
    """Whether each segment ``p0[m] -> p1[m]`` (``[M, 2]``) passes within ``radius + inflate_m``
    of a valid disc of its own ``centres [M, K, 2]``/``radii [M, K]``/``valid [M, K]``: ``[M]``
    bool, compiled. Its reference is :func:`autonomy.policy.geodesic.segment_blocked` (any
    leading shape, numpy), which calls this for the planner's [M, K] queries; the same arithmetic."""
    out = np.empty(len(p0), np.bool_)
    compile_kernels()
    _segments_kernel(p0, p1, centres, radii, valid, float(inflate_m), out)
    return out


def distances_at(dist: np.ndarray, origin: np.ndarray, shape: np.ndarray, rows: np.ndarray, p: np.ndarray,
                 res: float) -> tuple[np.ndarray, np.ndarray]:
    """(remaining path length [M], the cell it leaves from [M], -1: none) of points ``p [M, 2]``
    on bank rows ``rows [M]`` (a :class:`autonomy.policy.geodesic.FieldBank`'s arrays): the best
    of the 5 x 5 cells round each point by cell distance + straight hop, the first in row-major
    order on a tie; compiled. Its reference is ``FieldBank.distance_at``'s numpy path."""
    out_d, out_c = np.empty(len(p)), np.empty(len(p), np.int64)
    compile_kernels()
    _distance_kernel(dist, origin, shape, np.asarray(rows, np.int64), np.ascontiguousarray(p, np.float64), float(res),
                     out_d, out_c)
    return out_d, out_c
