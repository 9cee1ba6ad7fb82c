"""Route planning on the obstacle map a UAV knows: the waypoint the formation policy flies to.

Owns :func:`route_targets`, the one planner that training, evaluation and flight share. It
turns (own position, mission target, known obstacles) into a *route target*: a point in the
direction of the next waypoint of the shortest path round the known obstacles, at the
path's remaining length. The policy's observation takes that point where it used to take the
mission target, so its target block reads "direction to follow, distance still to go":

- with nothing known in the way (the straight line to the target clears every known disc
  by ``inflate_m``) the route target *is* the mission target: the observation is exactly
  the one the policy was first trained on;
- otherwise a grid shortest path (8-connected, ``resolution_m``) from the target over free
  cells, unknown space counting as free (optimistic planning: a wall whose end has not been
  seen is assumed to end just past what has been seen, so the swarm flies along it and the
  leader's camera sees more). The grid is a window over the known obstacles, the querying
  UAVs and a margin, clipped to the arena; cells on its border that see the target in a
  straight line are seeded with that straight distance, so the window is exact for
  optimistic planning up to the grid.

What a UAV knows decides what the planner can do: the leader's broadcast map (SemanticBC-
DecAF) shows walls, gaps and dead ends up to the camera footprint's reach; local sensing
(DecAF) shows only what lies within 1.5 m, so its route bends only round what it already
touches. The planner is the same for both.

The grid it plans on (:class:`RouteConfig`, the geodesic fields, the batched :class:`FieldBank`
cache) is :mod:`autonomy.policy.geodesic`; this module owns the queries, single and batched.
"""

from __future__ import annotations

import numpy as np

from .field_kernel import COMPILED
from .geodesic import FieldBank, GeodesicField, RouteConfig, geodesic_field, segment_blocked
from .route_kernel import on_path_rows, waypoints_rows

__all__ = ["route_targets", "route_targets_batched"]

_COMPILED_QUERIES = COMPILED
"""route_targets_batched's waypoint and swarm-path searches compiled (autonomy.policy.route_kernel);
False: the numpy passes _waypoints_rows and _on_path_rows, their reference."""


def _waypoints(field: GeodesicField, p: np.ndarray, cfg: RouteConfig, centres: np.ndarray,
               radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(waypoint [M, 2], remaining path length [M]) for points ``p`` on one field: the farthest
    cell of the path within ``lookahead_m`` that ``p`` sees past every inflated disc (so a
    straight flight to it cuts no corner), at least the path's first cell."""
    dist, cell = field.distance_at(p)
    n = field.shape[0] * field.shape[1]
    cur = cell.copy()
    wp = field.centre(np.maximum(cur, 0)).astype(np.float64)
    done = np.zeros(len(p), bool)   # the path ended at a seed (then it runs straight to the target)
    ok = np.ones(len(p), bool)      # still seeing every cell so far
    for j in range(max(int(round(cfg.lookahead_m / cfg.resolution_m)), 1)):
        nxt = np.where((cur >= 0) & (cur < n), field.pred[np.clip(cur, 0, n - 1)], -9999)
        moved = (nxt >= 0) & (nxt < n) & ~done
        done |= nxt == n
        cur = np.where(moved, nxt, cur)
        c = field.centre(np.maximum(cur, 0)).astype(np.float64)
        seen = ~segment_blocked(p, c, np.broadcast_to(centres, (len(p),) + centres.shape),
                                np.broadcast_to(radii, (len(p), len(radii))), np.ones((len(p), len(radii)), bool),
                                cfg.inflate_m) if len(radii) else np.ones(len(p), bool)
        take = moved & (seen | (j == 0)) & ok
        ok &= seen | (j == 0)
        wp = np.where(take[:, None], c, wp)
    # the path's last cell is a seed next to the target: aim at the target itself
    at_target = done & ok & (np.linalg.norm(wp - field.target_ne, axis=-1) < 1.5 * field.res)
    wp[at_target] = field.target_ne
    unreachable = ~np.isfinite(dist) | (cell < 0)
    wp[unreachable] = field.target_ne
    dist = np.where(unreachable, np.linalg.norm(p - field.target_ne, axis=-1), dist)
    return wp, dist


def _path_from(field: GeodesicField, ref: np.ndarray, max_cells: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """The shortest path from ``ref`` to the target on ``field``: points ``[L, 2]`` and the
    path length still to go from each ``[L]`` (empty when ``ref`` cannot reach the target).
    Past the last cell (a seed that sees the target) it runs straight on to the target."""
    dist, cell = field.distance_at(ref[None])
    if not np.isfinite(dist[0]) or cell[0] < 0:
        return np.zeros((0, 2)), np.zeros(0)
    n = field.shape[0] * field.shape[1]
    cells = [int(cell[0])]
    while len(cells) < max_cells:
        nxt = int(field.pred[cells[-1]])
        if nxt < 0 or nxt >= n:
            break
        cells.append(nxt)
    idx = np.array(cells)
    pts, rem = field.centre(idx).astype(np.float64), field.dist[idx].astype(np.float64)
    tail = field.target_ne - pts[-1]
    lt = float(np.linalg.norm(tail))
    ended = len(cells) < max_cells
    if ended and lt > 1e-6:  # straight on to the target, at the grid's spacing
        k = np.arange(1, int(np.ceil(lt / field.res)) + 1)
        f = np.minimum(k * field.res / lt, 1.0)[:, None]
        pts = np.concatenate((pts, pts[-1] + f * tail))
        rem = np.concatenate((rem, rem[-1] - f[:, 0] * lt))
    return pts, np.maximum(rem, 0.0)


def _on_path(field: GeodesicField, ref: np.ndarray, p: np.ndarray, cfg: RouteConfig, centres: np.ndarray,
             radii: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(waypoint [M, 2], remaining length [M], found [M]) for points ``p`` on the path from
    ``ref``: from the path point nearest each point, the farthest one within ``lookahead_m``
    along the path that it sees (each step in between seen too); not found where it sees
    not even the nearest one, or ``ref`` has no path."""
    m = len(p)
    # only the part of the path the UAVs can use: out to the farthest UAV plus the lookahead
    # (a path of 0.5 m cells wiggles: 1.5 x, and a few cells spare)
    reach = float(np.linalg.norm(p - ref, axis=-1).max()) + cfg.lookahead_m
    pts, rem = _path_from(field, ref, max_cells=int(1.5 * reach / cfg.resolution_m) + 4)
    wp, length, found = np.zeros((m, 2)), np.zeros(m), np.zeros(m, bool)
    if not len(pts):
        return wp, length, found
    near = np.argmin(((pts[None] - p[:, None]) ** 2).sum(-1), axis=1)
    steps = max(int(round(cfg.lookahead_m / cfg.resolution_m)), 1)
    ok = np.ones(m, bool)
    for j in range(steps + 1):
        k = np.minimum(near + j, len(pts) - 1)
        c = pts[k]
        seen = ~segment_blocked(p, c, np.broadcast_to(centres, (m,) + centres.shape),
                                np.broadcast_to(radii, (m, len(radii))), np.ones((m, len(radii)), bool),
                                cfg.inflate_m) if len(radii) else np.ones(m, bool)
        ok &= seen
        wp = np.where(ok[:, None], c, wp)
        length = np.where(ok, np.linalg.norm(c - p, axis=-1) + rem[k], length)
        found |= ok
    at_target = found & (np.linalg.norm(wp - field.target_ne, axis=-1) < 1.5 * field.res)
    wp[at_target] = field.target_ne
    return wp, length, found


def _blocked_queries(own_ne, target_ne, centres, radii, valid, cfg, stats):
    """The queries as [M, 2] arrays, the default answer (each query's own target) and which
    queries' straight line is blocked; ``blocked`` None when none is (or nothing to plan on)."""
    own = np.asarray(own_ne, np.float64).reshape(-1, 2)
    tgt = np.asarray(target_ne, np.float64).reshape(-1, 2)
    out = tgt.copy()
    if len(own) == 0 or centres.shape[-2] == 0:
        return own, tgt, out, None
    blocked = segment_blocked(own, tgt, centres, radii, valid, cfg.inflate_m)
    if stats is not None:
        stats["queries"] = stats.get("queries", 0) + len(own)
        stats["blocked"] = stats.get("blocked", 0) + int(blocked.sum())
    return own, tgt, out, (blocked if blocked.any() else None)


def route_targets(own_ne: np.ndarray, target_ne: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                  valid: np.ndarray, *, arena_north: tuple[float, float], arena_east: tuple[float, float],
                  cfg: RouteConfig, groups: np.ndarray | None = None, stats: dict | None = None,
                  cache: dict | None = None, versions: np.ndarray | None = None,
                  reference_ne: np.ndarray | None = None) -> np.ndarray:
    """Route targets ``[M, 2]`` for the queries ``own_ne [M, 2]``, ``target_ne [M, 2]``.

    ``centres [M, K, 2]``/``radii [M, K]``/``valid [M, K]`` are what each query knows.
    Queries with the same ``groups`` id share one map (the same known obstacles and target:
    the followers of one broadcast), so one field serves them all; None: each its own.
    With ``cache`` (a dict kept by the caller) and ``versions`` (per group id: a number that
    changes whenever that group's map or target does), a group's field is re-used until its
    version changes or a query leaves its window.

    ``reference_ne [M, 2]`` (the same point for every query of a group: the swarm's centroid)
    makes the route the swarm's: the path is followed from the reference, and each query takes
    the farthest point it sees on that path within ``lookahead_m`` past the path point nearest
    it (:func:`_on_path`). Each UAV descending the field from its own position splits a swarm
    that straddles a watershed: on a wall seen from its middle, with both ends unknown (so
    equally open), half the swarm went round each end in SITL flights, across each other.
    A query that sees no point of the swarm's path keeps its own.
    """
    own, tgt, out, blocked = _blocked_queries(own_ne, target_ne, centres, radii, valid, cfg, stats)
    if blocked is None:
        return out
    m = len(own)
    gid = np.arange(m) if groups is None else np.asarray(groups).reshape(-1)
    for g in np.unique(gid[blocked]):
        q = np.flatnonzero((gid == g) & blocked)
        r0 = q[0]
        keep = valid[r0]
        field = None
        if cache is not None and versions is not None:
            hit = cache.get(g)
            if hit is not None and hit[0] == versions[g] and hit[1].contains(own[q]):
                field = hit[1]
        ref = None if reference_ne is None else np.asarray(reference_ne, np.float64).reshape(-1, 2)[r0]
        if field is not None and ref is not None and not field.contains(ref[None]):
            field = None
        if field is None:
            inc = own[q] if ref is None else np.concatenate((own[q], ref[None]))
            field = geodesic_field(centres[r0][keep], radii[r0][keep], tgt[r0], inc, arena_north, arena_east, cfg)
            if stats is not None:
                stats["fields"] = stats.get("fields", 0) + 1
            if cache is not None and versions is not None:
                cache[g] = (versions[g], field)
        wp, length = _waypoints(field, own[q], cfg, centres[r0][keep], radii[r0][keep])
        if ref is not None:
            pw, pl, seen = _on_path(field, ref, own[q], cfg, centres[r0][keep], radii[r0][keep])
            # the swarm's path only where the UAV's own way parts from it (the other side of a
            # watershed): where both lead the same way the UAV keeps its own lookahead point
            a, b = wp - own[q], pw - own[q]
            cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-9)
            use = seen & (cos < cfg.swarm_path_cos)
            wp, length = np.where(use[:, None], pw, wp), np.where(use, pl, length)
        d = wp - own[q]
        nd = np.linalg.norm(d, axis=-1, keepdims=True)
        direction = np.where(nd > 1e-6, d / np.maximum(nd, 1e-9), (tgt[q] - own[q]) / np.maximum(
            np.linalg.norm(tgt[q] - own[q], axis=-1, keepdims=True), 1e-9))
        out[q] = own[q] + direction * length[:, None]
    return out


# ---- the same planner over many maps at once --------------------------------------------------

def _waypoints_rows(bank: FieldBank, rows: np.ndarray, p: np.ndarray, cfg: RouteConfig, centres: np.ndarray,
                    radii: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_waypoints` for every query at once (query i on bank row ``rows[i]``, knowing the
    discs ``centres [M, K, 2]`` where ``valid``)."""
    dist, cell = bank.distance_at(rows, p)
    n = bank.shape[rows, 0] * bank.shape[rows, 1]
    tgt = bank.target[rows]
    cur = cell.copy()
    wp = bank.centre(rows, np.maximum(cur, 0))
    done = np.zeros(len(p), bool)
    ok = np.ones(len(p), bool)
    for j in range(max(int(round(cfg.lookahead_m / cfg.resolution_m)), 1)):
        nxt = np.where((cur >= 0) & (cur < n), bank.pred[rows, np.clip(cur, 0, n - 1)], -9999)
        moved = (nxt >= 0) & (nxt < n) & ~done
        done |= nxt == n
        cur = np.where(moved, nxt, cur)
        c = bank.centre(rows, np.maximum(cur, 0))
        seen = ~segment_blocked(p, c, centres, radii, valid, cfg.inflate_m)
        take = moved & (seen | (j == 0)) & ok
        ok &= seen | (j == 0)
        wp = np.where(take[:, None], c, wp)
    at_target = done & ok & (np.linalg.norm(wp - tgt, axis=-1) < 1.5 * bank.res)
    wp[at_target] = tgt[at_target]
    unreachable = ~np.isfinite(dist) | (cell < 0)
    wp[unreachable] = tgt[unreachable]
    dist = np.where(unreachable, np.linalg.norm(p - tgt, axis=-1), dist)
    return wp, dist


def _on_path_rows(bank: FieldBank, grows: np.ndarray, ref: np.ndarray, qg: np.ndarray, p: np.ndarray,
                  cfg: RouteConfig, centres: np.ndarray, radii: np.ndarray,
                  valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_on_path` for every group at once: group g on bank row ``grows[g]`` follows its
    path from ``ref[g]``; query i (point ``p[i]``, discs ``centres[i]``) belongs to group ``qg[i]``."""
    m, g = len(p), len(grows)
    res = bank.res
    # _path_from for every group: walk pred up to each group's own cap
    reach = np.full(g, -np.inf)
    np.maximum.at(reach, qg, np.linalg.norm(p - ref[qg], axis=-1))
    reach = reach + cfg.lookahead_m
    max_cells = (1.5 * reach / cfg.resolution_m).astype(np.int64) + 4
    d0, c0 = bank.distance_at(grows, ref)
    has = np.isfinite(d0) & (c0 >= 0)
    n = bank.shape[grows, 0] * bank.shape[grows, 1]
    cap = int(max_cells[has].max()) if has.any() else 1
    cells = np.zeros((g, cap), np.int64)
    cells[:, 0] = np.maximum(c0, 0)
    length = has.astype(np.int64)
    live = has & (length < max_cells)
    for t in range(1, cap):
        if not live.any():
            break
        nxt = bank.pred[grows, cells[:, t - 1]].astype(np.int64)
        live &= (nxt >= 0) & (nxt < n)
        cells[:, t] = np.where(live, nxt, 0)
        length += live
        live &= length < max_cells
    ended = length < max_cells
    cols = np.arange(cap)
    in_path = cols[None] < length[:, None]
    pts = bank.centre(np.repeat(grows, cap), cells.reshape(-1)).reshape(g, cap, 2)
    rem = np.where(in_path, bank.dist[grows[:, None], np.where(in_path, cells, 0)], 0.0)
    # past the last cell, straight on to the target at the grid's spacing
    last = np.maximum(length - 1, 0)
    gi = np.arange(g)
    p_last, r_last = pts[gi, last], rem[gi, last]
    tail = bank.target[grows] - p_last
    lt = np.linalg.norm(tail, axis=-1)
    ext = np.where(has & ended & (lt > 1e-6), np.ceil(lt / res), 0).astype(np.int64)
    ecap = int(ext.max()) if g else 0
    if ecap:
        k = np.arange(1, ecap + 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.minimum(k[None] * res / lt[:, None], 1.0)                           # [G, E]
        e_pts = p_last[:, None] + f[..., None] * tail[:, None]
        e_rem = r_last[:, None] - f * lt[:, None]
        pts = np.concatenate((pts, e_pts), axis=1)
        rem = np.concatenate((rem, e_rem), axis=1)
        # shift each group's extension right behind its own last cell
        total = length + ext
        src = np.arange(cap + ecap)[None] - length[:, None] + cap              # column in the concatenation
        col = np.where(np.arange(cap + ecap)[None] < length[:, None], np.arange(cap + ecap)[None], src)
        col = np.clip(col, 0, cap + ecap - 1)
        pts = np.take_along_axis(pts, col[..., None], axis=1)
        rem = np.take_along_axis(rem, col, axis=1)
    else:
        total = length
    rem = np.maximum(rem, 0.0)
    width = pts.shape[1]
    valid_pt = np.arange(width)[None] < total[:, None]
    # the path point nearest each query, then the farthest it sees within the lookahead
    d2 = ((pts[qg] - p[:, None]) ** 2).sum(-1)
    near = np.argmin(np.where(valid_pt[qg], d2, np.inf), axis=1)
    qtot = total[qg]
    steps = max(int(round(cfg.lookahead_m / cfg.resolution_m)), 1)
    ok = has[qg].copy()
    wp, out_len, found = np.zeros((m, 2)), np.zeros(m), np.zeros(m, bool)
    for j in range(steps + 1):
        k = np.clip(np.minimum(near + j, qtot - 1), 0, width - 1)
        c = pts[qg, k]
        seen = ~segment_blocked(p, c, centres, radii, valid, cfg.inflate_m)
        ok &= seen
        wp = np.where(ok[:, None], c, wp)
        out_len = np.where(ok, np.linalg.norm(c - p, axis=-1) + rem[qg, k], out_len)
        found |= ok
    tq = bank.target[grows][qg]
    at_target = found & (np.linalg.norm(wp - tq, axis=-1) < 1.5 * res)
    wp[at_target] = tq[at_target]
    return wp, out_len, found


def route_targets_batched(own_ne: np.ndarray, target_ne: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                          valid: np.ndarray, *, arena_north: tuple[float, float], arena_east: tuple[float, float],
                          cfg: RouteConfig, bank: FieldBank, groups: np.ndarray | None = None,
                          versions: np.ndarray | None = None, stats: dict | None = None,
                          reference_ne: np.ndarray | None = None, build: bool = True) -> np.ndarray:
    """:func:`route_targets`, the same results, with every group's waypoint search in one
    numpy pass (the batched training environment's call). ``bank`` (a :class:`FieldBank` with
    a row per group id, kept by the caller) is the cache: a group's field is re-used while its
    ``versions`` entry is unchanged and its queries (and reference) stay inside the window;
    ``versions`` None: every field is built afresh. ``groups`` None: each query its own group.
    Only fields that must be (re)built are made, all in one kernel call (:meth:`FieldBank.build`).
    ``build=False``: the caller keeps the bank (a row per group holding that group's field,
    e.g. the whole arena's), and nothing is checked or built."""
    own, tgt, out, blocked = _blocked_queries(own_ne, target_ne, centres, radii, valid, cfg, stats)
    if blocked is None:
        return out
    m = len(own)
    gid = np.arange(m) if groups is None else np.asarray(groups).reshape(-1)
    qb = np.flatnonzero(blocked)
    order = np.argsort(gid[qb], kind="stable")
    q = qb[order]                                  # blocked queries, grouped, in query order within a group
    gq = gid[q]
    ug, first, inv = np.unique(gq, return_index=True, return_inverse=True)
    r0 = q[first]                                  # each group's first blocked query: its map and target
    ref = None if reference_ne is None else np.asarray(reference_ne, np.float64).reshape(-1, 2)[r0]
    # cache: the group's field is good while its version holds and the window holds its queries
    lo = np.minimum.reduceat(own[q], first, axis=0)
    hi = np.maximum.reduceat(own[q], first, axis=0)
    if not build:
        good = np.ones(len(ug), bool)
    elif versions is not None:
        vg = np.asarray(versions)[ug]
        good = bank.filled[ug] & (bank.version[ug] == vg)
        good &= bank.contains(ug, lo, hi)
        if ref is not None:
            good &= bank.contains(ug, ref, ref)
    else:
        good = np.zeros(len(ug), bool)
    due = np.flatnonzero(~good)
    if len(due):  # every field due in one kernel call
        a = r0[due]
        blo, bhi = lo[due], hi[due]
        if ref is not None:
            blo, bhi = np.minimum(blo, ref[due]), np.maximum(bhi, ref[due])
        bank.build(ug[due], centres[a], radii[a], valid[a], tgt[a], blo, bhi, arena_north, arena_east, cfg,
                   versions=None if versions is None else vg[due])
        if stats is not None:
            stats["fields"] = stats.get("fields", 0) + len(due)
    rows = gq                                      # bank row of each query
    src = r0[inv]                                  # the query whose discs it plans round: its group's first
    pq = own[q]
    if _COMPILED_QUERIES:  # route_kernel: the same numbers as the numpy passes below
        c64, r64, v = np.asarray(centres, np.float64), np.asarray(radii, np.float64), np.asarray(valid, bool)
        steps = max(int(round(cfg.lookahead_m / cfg.resolution_m)), 1)
        dist, cell = bank.distance_at(rows, pq)
        wp, length = waypoints_rows(bank, rows, pq, dist, cell, c64, r64, v, src, cfg.resolution_m, cfg.inflate_m, steps)
        if ref is not None:
            pw, pl, seen = on_path_rows(bank, ug, ref, first, pq, c64, r64, v, src, cfg.resolution_m, cfg.inflate_m,
                                        cfg.lookahead_m, steps)
    else:
        cq, rq, vq = centres[src], radii[src], valid[src]
        wp, length = _waypoints_rows(bank, rows, pq, cfg, cq, rq, vq)
        if ref is not None:
            pw, pl, seen = _on_path_rows(bank, ug, ref, inv, pq, cfg, cq, rq, vq)
    if ref is not None:
        a, b = wp - pq, pw - pq
        cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-9)
        use = seen & (cos < cfg.swarm_path_cos)
        wp, length = np.where(use[:, None], pw, wp), np.where(use, pl, length)
    d = wp - pq
    nd = np.linalg.norm(d, axis=-1, keepdims=True)
    tg = tgt[q]
    direction = np.where(nd > 1e-6, d / np.maximum(nd, 1e-9), (tg - pq) / np.maximum(
        np.linalg.norm(tg - pq, axis=-1, keepdims=True), 1e-9))
    out[q] = pq + direction * length[:, None]
    return out
