"""The batched planner's queries, compiled: the waypoint search of
:func:`autonomy.policy.route._waypoints_rows` and the swarm-path search of
:func:`autonomy.policy.route._on_path_rows`, the same numbers (those numpy functions are the
references; tests/test_route_kernel.py holds the two to bit equality on seeded swarms).

- :func:`waypoints_rows`: per query, from the cell its path leaves from, up to ``steps`` cells
  along the field's next-cell links, the farthest the query sees past every inflated disc
  (at least the first), or the target itself once the path reaches a seed next to it;
- :func:`on_path_rows`: per group, the path from its reference point (capped at 1.5 x the
  farthest query's distance plus the lookahead, in cells, and run on straight to the target
  from a seed); per query, the path point nearest it, then the farthest of the next
  ``steps`` it sees, each one in between seen too.
"""

from __future__ import annotations

import math

import numpy as np

from .field_kernel import compile_kernels

__all__ = ["waypoints_rows", "on_path_rows"]


def _blocked(a0, a1, b0, b1, centres, radii, valid, s, infl):
    """Whether the segment (a0, a1) -> (b0, b1) passes within radius + infl of a valid disc of
    row ``s`` (geodesic.segment_blocked's arithmetic)."""
    d0, d1 = b0 - a0, b1 - a1
    L2 = max(d0 * d0 + d1 * d1, 1e-12)
    for k in range(centres.shape[1]):
        if not valid[s, k]:
            continue
        c0, c1 = centres[s, k, 0], centres[s, k, 1]
        t = min(max(((c0 - a0) * d0 + (c1 - a1) * d1) / L2, 0.0), 1.0)
        g0, g1 = c0 - (a0 + t * d0), c1 - (a1 + t * d1)
        rr = radii[s, k] + infl
        if g0 * g0 + g1 * g1 < rr * rr:
            return True
    return False


def _waypoints_kernel(pred, origin, shape, target, rows, p, dist, cell, centres, radii, valid, src, res, infl, steps,
                      wp, out_d):
    for i in range(p.shape[0]):
        r, s = rows[i], src[i]
        w = shape[r, 1]
        n = shape[r, 0] * w
        o0, o1 = origin[r, 0], origin[r, 1]
        cur = cell[i]
        c = max(cur, 0)
        w0, w1 = o0 + res * (c // w), o1 + res * (c % w)
        done, ok = False, True
        for j in range(steps):
            nxt = pred[r, min(max(cur, 0), n - 1)] if (cur >= 0 and cur < n) else -9999
            moved = nxt >= 0 and nxt < n and not done
            done = done or nxt == n
            if moved:
                cur = nxt
            c = max(cur, 0)
            c0, c1 = o0 + res * (c // w), o1 + res * (c % w)
            seen = not _blocked(p[i, 0], p[i, 1], c0, c1, centres, radii, valid, s, infl)
            if moved and (seen or j == 0) and ok:
                w0, w1 = c0, c1
            ok = ok and (seen or j == 0)
        t0, t1 = target[r, 0], target[r, 1]
        if done and ok:
            e0, e1 = w0 - t0, w1 - t1
            if math.sqrt(e0 * e0 + e1 * e1) < 1.5 * res:
                w0, w1 = t0, t1
        d = dist[i]
        if not np.isfinite(d) or cell[i] < 0:
            w0, w1 = t0, t1
            e0, e1 = p[i, 0] - t0, p[i, 1] - t1
            d = math.sqrt(e0 * e0 + e1 * e1)
        wp[i, 0], wp[i, 1], out_d[i] = w0, w1, d


def _on_path_kernel(bdist, pred, origin, shape, target, grows, ref, d_ref, c_ref, first, p, centres, radii, valid, src,
                    res, infl, lookahead, steps, wp, out_len, found):
    m = p.shape[0]
    g_count = grows.shape[0]
    for g in range(g_count):
        q0, q1 = first[g], (first[g + 1] if g + 1 < g_count else m)
        r = grows[g]
        w = shape[r, 1]
        n = shape[r, 0] * w
        o0, o1 = origin[r, 0], origin[r, 1]
        reach = -np.inf
        for i in range(q0, q1):
            e0, e1 = p[i, 0] - ref[g, 0], p[i, 1] - ref[g, 1]
            reach = max(reach, math.sqrt(e0 * e0 + e1 * e1))
        max_cells = int(1.5 * (reach + lookahead) / res) + 4
        has = np.isfinite(d_ref[g]) and c_ref[g] >= 0
        # the path's cells from the reference: at most max_cells
        cells = np.empty(max(max_cells, 1), np.int64)
        cells[0] = max(c_ref[g], 0)
        length = 1 if has else 0
        live = has and length < max_cells
        while live:
            nxt = pred[r, cells[length - 1]]
            if nxt < 0 or nxt >= n:
                break
            cells[length] = nxt
            length += 1
            live = length < max_cells
        ended = length < max_cells
        last = max(length - 1, 0)
        pl0, pl1 = o0 + res * (cells[last] // w), o1 + res * (cells[last] % w)
        r_last = bdist[r, cells[last]] if length > 0 else 0.0
        t0, t1 = target[r, 0], target[r, 1]
        tail0, tail1 = t0 - pl0, t1 - pl1
        lt = math.sqrt(tail0 * tail0 + tail1 * tail1)
        ext = int(math.ceil(lt / res)) if (has and ended and lt > 1e-6) else 0
        total = length + ext
        pts = np.empty((max(total, 1), 2))
        rem = np.empty(max(total, 1))
        for k in range(length):
            pts[k, 0], pts[k, 1] = o0 + res * (cells[k] // w), o1 + res * (cells[k] % w)
            rem[k] = max(bdist[r, cells[k]], 0.0)
        for k in range(1, ext + 1):
            f = min(k * res / lt, 1.0)
            pts[length + k - 1, 0], pts[length + k - 1, 1] = pl0 + f * tail0, pl1 + f * tail1
            rem[length + k - 1] = max(r_last - f * lt, 0.0)
        if total == 0:  # no path: nothing found (the numpy path reads a padding point it then drops)
            pts[0, 0], pts[0, 1] = o0, o1
            rem[0] = 0.0
        for i in range(q0, q1):
            near, best = 0, np.inf
            for k in range(total):
                e0, e1 = pts[k, 0] - p[i, 0], pts[k, 1] - p[i, 1]
                d2 = e0 * e0 + e1 * e1
                if d2 < best:
                    best, near = d2, k
            ok, fnd = has, False
            w0 = w1 = ln = 0.0
            for j in range(steps + 1):
                k = max(min(near + j, total - 1), 0)
                c0, c1 = pts[k, 0], pts[k, 1]
                seen = not _blocked(p[i, 0], p[i, 1], c0, c1, centres, radii, valid, src[i], infl)
                ok = ok and seen
                if ok:
                    e0, e1 = c0 - p[i, 0], c1 - p[i, 1]
                    w0, w1, ln = c0, c1, math.sqrt(e0 * e0 + e1 * e1) + rem[k]
                fnd = fnd or ok
            if fnd:
                e0, e1 = w0 - t0, w1 - t1
                if math.sqrt(e0 * e0 + e1 * e1) < 1.5 * res:
                    w0, w1 = t0, t1
            wp[i, 0], wp[i, 1], out_len[i], found[i] = w0, w1, ln, fnd


_compiled = False


def _compile() -> None:
    """numba on first use, as :func:`autonomy.policy.field_kernel.compile_kernels`."""
    global _compiled, _blocked, _waypoints_kernel, _on_path_kernel
    if _compiled:
        return
    from numba import njit

    compile_kernels()
    _blocked = njit(cache=True, inline="always")(_blocked)
    _waypoints_kernel = njit(cache=True)(_waypoints_kernel)
    _on_path_kernel = njit(cache=True)(_on_path_kernel)
    _compiled = True


def waypoints_rows(bank, rows: np.ndarray, p: np.ndarray, dist: np.ndarray, cell: np.ndarray, centres: np.ndarray,
                   radii: np.ndarray, valid: np.ndarray, src: np.ndarray, res: float, infl: float,
                   steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(waypoint [Q, 2], remaining length [Q]) of queries ``p`` on bank rows ``rows``, from their
    look-up ``dist``/``cell``; query i knows the discs of row ``src[i]`` of ``centres``/``radii``/``valid``."""
    wp, out_d = np.empty((len(p), 2)), np.empty(len(p))
    _compile()
    _waypoints_kernel(bank.pred, bank.origin, bank.shape, bank.target, np.asarray(rows, np.int64),
                      np.ascontiguousarray(p, np.float64), dist, cell, centres, radii, valid,
                      np.asarray(src, np.int64), float(res), float(infl), int(steps), wp, out_d)
    return wp, out_d


def on_path_rows(bank, grows: np.ndarray, ref: np.ndarray, first: np.ndarray, p: np.ndarray, centres: np.ndarray,
                 radii: np.ndarray, valid: np.ndarray, src: np.ndarray, res: float, infl: float, lookahead: float,
                 steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(waypoint, remaining length, found) of queries ``p`` on their group's path: group g (bank
    row ``grows[g]``, reference ``ref[g]``) holds queries ``first[g]`` to ``first[g + 1]``."""
    d_ref, c_ref = bank.distance_at(grows, ref)
    m = len(p)
    wp, out_len, found = np.empty((m, 2)), np.empty(m), np.empty(m, np.bool_)
    _compile()
    _on_path_kernel(bank.dist, bank.pred, bank.origin, bank.shape, bank.target, np.asarray(grows, np.int64),
                    np.ascontiguousarray(ref, np.float64), d_ref, c_ref, np.asarray(first, np.int64),
                    np.ascontiguousarray(p, np.float64), centres, radii, valid, np.asarray(src, np.int64), float(res),
                    float(infl), float(lookahead), int(steps), wp, out_len, found)
    return wp, out_len, found
