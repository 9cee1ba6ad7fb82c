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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["RouteConfig", "route_targets", "route_targets_batched", "segment_blocked", "geodesic_field", "GeodesicField",
           "FieldBank"]

_SQRT2 = float(np.sqrt(2.0))
_NBR = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_NBR_W = np.where(np.abs(_NBR).sum(1) == 2, _SQRT2, 1.0)
_BOX5 = np.stack(np.meshgrid(np.arange(-2, 3), np.arange(-2, 3), indexing="ij"), -1).reshape(-1, 2)


@dataclass(frozen=True)
class RouteConfig:
    """Planner settings (one set for training, evaluation and flight)."""

    resolution_m: float = 0.5
    """Grid cell size. The narrowest route of the scenes (2.5 m between disc surfaces, 1.6 m
    after inflation) is three cells wide."""
    inflate_m: float = 0.45
    """Known discs grow by this much (0.1 m body + 0.2 m safety distance + 0.15 m margin)."""
    lookahead_m: float = 2.0
    """The waypoint lies this far along the path (fewer grid zig-zags, an earlier turn)."""
    margin_m: float = 2.0
    """The planning window extends this far beyond the known discs and the UAVs."""
    clearance_m: float = 1.0
    """Soft band beyond the inflated discs where a step costs more (a cost map): routes keep
    off the surfaces where they can, where the policy's avoidance part pushes away (it acts
    out to 1 m), and still pass a gap that leaves less."""
    clearance_weight: float = 2.0
    """Extra cost of a step at the inflated surface (x (1 + weight)), falling linearly to 0 at
    ``clearance_m`` beyond it."""

    swarm_path_cos: float = -0.5
    """With a reference point (the swarm's centroid), a UAV flies the swarm's path instead of
    its own where the directions to the two waypoints differ by more than arccos of this
    (-0.5: 120 degrees; 1.01: always the swarm's)."""

    def __post_init__(self) -> None:
        for n in ("resolution_m", "lookahead_m", "margin_m"):
            if not (np.isfinite(getattr(self, n)) and getattr(self, n) > 0):
                raise ValueError(f"RouteConfig.{n} must be a finite positive number, got {getattr(self, n)!r}")
        for n in ("inflate_m", "clearance_m", "clearance_weight"):
            if not (np.isfinite(getattr(self, n)) and getattr(self, n) >= 0):
                raise ValueError(f"RouteConfig.{n} must be a finite number >= 0, got {getattr(self, n)!r}")


def segment_blocked(p0: np.ndarray, p1: np.ndarray, centres: np.ndarray, radii: np.ndarray, valid: np.ndarray,
                    inflate_m: float) -> np.ndarray:
    """Whether the segment ``p0 -> p1`` ``[..., 2]`` passes within ``radius + inflate_m`` of a
    valid disc ``centres [..., K, 2]``; ``[...]`` bool."""
    # north and east apart: the same arithmetic as on [..., 2] rows (a sum of two is one add),
    # without the strided trailing axis
    p0, p1, centres = np.asarray(p0), np.asarray(p1), np.asarray(centres)
    d0, d1 = p1[..., 0] - p0[..., 0], p1[..., 1] - p0[..., 1]
    L2 = np.maximum(d0 * d0 + d1 * d1, 1e-12)[..., None]
    a0, a1 = p0[..., 0, None], p0[..., 1, None]
    c0, c1 = centres[..., 0], centres[..., 1]
    d0, d1 = d0[..., None], d1[..., None]
    t = np.clip(((c0 - a0) * d0 + (c1 - a1) * d1) / L2, 0.0, 1.0)
    g0 = c0 - (a0 + t * d0)
    g1 = c1 - (a1 + t * d1)
    gap2 = g0 * g0 + g1 * g1
    rr = radii + inflate_m
    return (valid & (gap2 < rr * rr)).any(-1)


@dataclass
class GeodesicField:
    """Shortest-path distances to the target over one grid window."""

    origin_ne: np.ndarray   # centre of cell (0, 0)
    res: float
    shape: tuple[int, int]
    dist: np.ndarray        # [H*W] (inf: blocked or cut off)
    pred: np.ndarray        # [H*W] next cell towards the target (-9999: none; == H*W: the seed node)
    target_ne: np.ndarray

    def contains(self, p: np.ndarray) -> bool:
        """Whether every point ``p [M, 2]`` lies inside the window (one cell in from its edges)."""
        hi = self.origin_ne + self.res * (np.array(self.shape) - 2)
        return bool(((p >= self.origin_ne + self.res) & (p <= hi)).all())

    def centre(self, idx: np.ndarray) -> np.ndarray:
        return self.origin_ne + self.res * np.stack((idx // self.shape[1], idx % self.shape[1]), -1)

    def distance_at(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(remaining path length [M], the cell the path leaves from [M]) for points ``p [M, 2]``:
        the best of the 5 x 5 cells round ``p`` by cell distance + straight hop (so a UAV inside
        an inflated disc still gets the way out)."""
        h, w = self.shape
        ij = np.rint((p - self.origin_ne) / self.res).astype(np.int64)[:, None, :] + _BOX5[None]   # [M, 25, 2]
        ok = (ij[..., 0] >= 0) & (ij[..., 0] < h) & (ij[..., 1] >= 0) & (ij[..., 1] < w)
        idx = np.where(ok, ij[..., 0] * w + ij[..., 1], 0)
        c = self.origin_ne + self.res * ij
        hop = np.sqrt(((p[:, None, :] - c) ** 2).sum(-1))
        v = np.where(ok, self.dist[idx], np.inf) + hop
        k = np.argmin(v, axis=1)
        rows = np.arange(len(p))
        best = v[rows, k]
        cell = np.where(np.isfinite(best), idx[rows, k], -1)
        return best, cell


def geodesic_field(centres: np.ndarray, radii: np.ndarray, target_ne: np.ndarray, include_ne: np.ndarray,
                   arena_north: tuple[float, float], arena_east: tuple[float, float], cfg: RouteConfig,
                   *, window: bool = True) -> GeodesicField:
    """Shortest-path distances to ``target_ne`` round the discs ``centres [K, 2]``/``radii [K]``.

    The grid covers the discs, the points ``include_ne [M, 2]`` and ``margin_m`` (or the whole
    arena with ``window=False``), clipped to the arena (whose edges block)."""
    res, infl = cfg.resolution_m, cfg.inflate_m
    target_ne = np.asarray(target_ne, np.float64)
    a_lo = np.array([arena_north[0], arena_east[0]]) + infl
    a_hi = np.array([arena_north[1], arena_east[1]]) - infl
    if window:
        pts = [np.asarray(include_ne, np.float64).reshape(-1, 2)]
        if len(centres):
            r = (radii + infl + cfg.margin_m)[:, None]
            pts += [centres - r, centres + r]
        allp = np.concatenate(pts)
        lo = np.maximum(allp.min(0) - cfg.margin_m, a_lo)
        hi = np.minimum(allp.max(0) + cfg.margin_m, a_hi)
    else:
        lo, hi = a_lo, a_hi
    shape = (max(int(np.floor((hi[0] - lo[0]) / res)) + 1, 2), max(int(np.floor((hi[1] - lo[1]) / res)) + 1, 2))
    h, w = shape
    n = h * w
    cn = lo[0] + res * np.arange(h, dtype=np.float64)      # cell centres: north of each row,
    ce = lo[1] + res * np.arange(w, dtype=np.float64)      # east of each column
    free2 = np.ones((h, w), bool)
    cost2 = np.ones((h, w))
    if len(centres):
        dn = cn[:, None, None] - centres[None, None, :, 0]
        de = ce[None, :, None] - centres[None, None, :, 1]
        d2 = dn * dn + de * de                                # [H, W, K]
        rr = radii + infl
        free2 = ~(d2 < rr ** 2).any(-1)
        if cfg.clearance_m > 0 and cfg.clearance_weight > 0:
            gap = (np.sqrt(d2) - rr).min(-1)  # beyond the inflated surface
            cost2 = cost2 + cfg.clearance_weight * np.clip(1.0 - gap / cfg.clearance_m, 0.0, 1.0)
    free = free2.reshape(-1)
    # 8-connected edges between free cells; a diagonal needs both side cells free (no corner
    # cutting). Built straight into CSR: a cell's neighbours in _NBR order are in ascending
    # index order, so the rows come out sorted, as scipy would sort them
    fp = np.zeros((h + 2, w + 2), bool)
    fp[1:-1, 1:-1] = free2
    cp = np.ones((h + 2, w + 2))
    cp[1:-1, 1:-1] = cost2
    ok = np.empty((h, w, 8), bool)
    wt8 = np.empty((h, w, 8))
    for k, ((di, dj), wgt) in enumerate(zip(_NBR, _NBR_W)):
        o = free2 & fp[1 + di:h + 1 + di, 1 + dj:w + 1 + dj]
        if di and dj:
            o &= fp[1 + di:h + 1 + di, 1:w + 1] & fp[1:h + 1, 1 + dj:w + 1 + dj]
        ok[..., k] = o
        wt8[..., k] = wgt * res * 0.5 * (cost2 + cp[1 + di:h + 1 + di, 1 + dj:w + 1 + dj])
    offs = _NBR[:, 0] * w + _NBR[:, 1]
    okf = ok.reshape(n, 8)
    src_dst = (np.arange(n)[:, None] + offs[None]).reshape(-1)[okf.reshape(-1)]
    grid_wt = wt8.reshape(n, 8)[okf]
    counts = okf.sum(1)
    # the seed node S = h*w: edges S -> seed cells. The target cell (cost: the hop to it) and,
    # when the window does not reach the arena edge, border cells that see the target straight
    seeds, seed_cost = [], []
    tij = np.rint((target_ne - lo) / res).astype(int)
    if 0 <= tij[0] < h and 0 <= tij[1] < w and free[tij[0] * w + tij[1]]:
        t_cell = tij[0] * w + tij[1]
        seeds.append(np.array([t_cell]))
        seed_cost.append(np.array([np.linalg.norm(np.array([cn[tij[0]], ce[tij[1]]]) - target_ne)]))
    border = np.zeros((h, w), bool)
    if lo[0] > a_lo[0] + 1e-9:
        border[0] = True
    if hi[0] < a_hi[0] - 1e-9:
        border[-1] = True
    if lo[1] > a_lo[1] + 1e-9:
        border[:, 0] = True
    if hi[1] < a_hi[1] - 1e-9:
        border[:, -1] = True
    bcells = np.flatnonzero(border.ravel() & free)
    if len(bcells):
        bp = np.stack((cn[bcells // w], ce[bcells % w]), -1)
        if len(centres):
            blocked = segment_blocked(bp, np.broadcast_to(target_ne, bp.shape), np.broadcast_to(centres, (len(bp),) + centres.shape),
                                      np.broadcast_to(radii, (len(bp), len(radii))), np.ones((len(bp), len(radii)), bool), infl)
            bcells, bp = bcells[~blocked], bp[~blocked]
        seeds.append(bcells)
        seed_cost.append(np.linalg.norm(bp - target_ne, axis=-1))
    if seeds:  # S's row: sorted cells, a cell seeded twice gets the sum (as scipy sums duplicates)
        s_all = np.concatenate(seeds)
        s_cells, s_inv = np.unique(s_all, return_inverse=True)
        s_wt = np.bincount(s_inv, weights=np.concatenate(seed_cost) + 1e-9)  # csgraph drops explicit zeros
    else:
        s_cells, s_wt = np.zeros(0, np.int64), np.zeros(0)
    indptr = np.zeros(n + 2, np.int64)
    np.cumsum(counts, out=indptr[1:n + 1])
    indptr[n + 1] = indptr[n] + len(s_cells)
    # grid edges go both ways, so distances from S along S -> seed -> ... are distances to the
    # target, and pred[i] (i's predecessor on the path from S) is i's next cell towards it
    g = csr_matrix((np.concatenate((grid_wt, s_wt)), np.concatenate((src_dst, s_cells)).astype(np.int32),
                    indptr.astype(np.int32)), shape=(n + 1, n + 1))
    dist, pred = dijkstra(g, directed=True, indices=n, return_predecessors=True)
    return GeodesicField(origin_ne=lo, res=res, shape=shape, dist=dist[:n], pred=pred[:n],
                         target_ne=target_ne)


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

class FieldBank:
    """Many :class:`GeodesicField` windows in padded arrays, one row per map (a world's shared
    broadcast, or one query): the batched planner reads every row's field in one numpy pass
    where :func:`route_targets` walks the maps one by one. A row also remembers the version
    its field was built for (the cache of :func:`route_targets`). Row contents are exactly
    the fields :func:`geodesic_field` returns; padding past a row's ``H x W`` cells is never
    read (every index is checked against the row's own shape first)."""

    _NONE = np.iinfo(np.int64).min

    def __init__(self, rows: int, res: float, cells: int = 0):
        self.res = float(res)
        self.origin = np.zeros((rows, 2))
        self.shape = np.zeros((rows, 2), np.int64)
        self.target = np.zeros((rows, 2))
        self.version = np.full(rows, self._NONE, np.int64)
        self.filled = np.zeros(rows, bool)
        self.dist = np.full((rows, max(int(cells), 1)), np.inf)
        self.pred = np.full((rows, max(int(cells), 1)), -9999, np.int32)

    @property
    def rows(self) -> int:
        return len(self.filled)

    def put(self, row: int, field: GeodesicField, version: int | None = None) -> None:
        if abs(field.res - self.res) > 1e-12:
            raise ValueError(f"FieldBank: field resolution {field.res} differs from the bank's {self.res}")
        n = field.shape[0] * field.shape[1]
        if n > self.dist.shape[1]:  # grow the padding (rare: a larger window than any before)
            cap = max(n, int(self.dist.shape[1] * 1.5))
            dist = np.full((self.rows, cap), np.inf)
            pred = np.full((self.rows, cap), -9999, np.int32)
            dist[:, :self.dist.shape[1]], pred[:, :self.pred.shape[1]] = self.dist, self.pred
            self.dist, self.pred = dist, pred
        self.origin[row], self.shape[row], self.target[row] = field.origin_ne, field.shape, field.target_ne
        self.dist[row, :n], self.pred[row, :n] = field.dist, field.pred
        self.version[row] = self._NONE if version is None else version
        self.filled[row] = True

    def field(self, row: int) -> GeodesicField:
        """Row ``row`` as a :class:`GeodesicField` (a copy)."""
        h, w = (int(x) for x in self.shape[row])
        return GeodesicField(origin_ne=self.origin[row].copy(), res=self.res, shape=(h, w),
                             dist=self.dist[row, :h * w].copy(), pred=self.pred[row, :h * w].astype(np.int64),
                             target_ne=self.target[row].copy())

    def contains(self, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """:meth:`GeodesicField.contains` per row for point sets given by their bounds
        ``lo``/``hi`` ``[R, 2]`` (elementwise min / max of the set)."""
        o = self.origin[rows]
        top = o + self.res * (self.shape[rows] - 2)
        return (lo >= o + self.res).all(-1) & (hi <= top).all(-1)

    def centre(self, rows: np.ndarray, idx: np.ndarray) -> np.ndarray:
        w = self.shape[rows, 1]
        return self.origin[rows] + self.res * np.stack((idx // w, idx % w), -1)

    def distance_at(self, rows: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`GeodesicField.distance_at` for points ``p [M, 2]``, each on row ``rows [M]``."""
        # north and east apart (the same arithmetic as GeodesicField.distance_at)
        res = self.res
        o0, o1 = self.origin[rows, 0][:, None], self.origin[rows, 1][:, None]
        h, w = self.shape[rows, 0][:, None], self.shape[rows, 1][:, None]
        p0, p1 = p[:, 0, None], p[:, 1, None]
        i = np.rint((p0 - o0) / res).astype(np.int64) + _BOX5[None, :, 0]   # [M, 25]
        j = np.rint((p1 - o1) / res).astype(np.int64) + _BOX5[None, :, 1]
        ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        idx = np.where(ok, i * w + j, 0)
        e0, e1 = p0 - (o0 + res * i), p1 - (o1 + res * j)
        hop = np.sqrt(e0 * e0 + e1 * e1)
        flat = self.dist.reshape(-1)
        v = np.where(ok, flat[rows[:, None] * self.dist.shape[1] + idx], np.inf) + hop
        k = np.argmin(v, axis=1)
        m = np.arange(len(p))
        best = v[m, k]
        cell = np.where(np.isfinite(best), idx[m, k], -1)
        return best, cell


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
                          reference_ne: np.ndarray | None = None) -> np.ndarray:
    """:func:`route_targets`, the same results, with every group's waypoint search in one
    numpy pass (the batched training environment's call). ``bank`` (a :class:`FieldBank` with
    a row per group id, kept by the caller) is the cache: a group's field is re-used while its
    ``versions`` entry is unchanged and its queries (and reference) stay inside the window;
    ``versions`` None: every field is built afresh. ``groups`` None: each query its own group.
    Only fields that must be (re)built are made one by one (:func:`geodesic_field`)."""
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
    if versions is not None:
        vg = np.asarray(versions)[ug]
        good = bank.filled[ug] & (bank.version[ug] == vg)
        good &= bank.contains(ug, lo, hi)
        if ref is not None:
            good &= bank.contains(ug, ref, ref)
    else:
        good = np.zeros(len(ug), bool)
    for i in np.flatnonzero(~good):
        g, a = ug[i], r0[i]
        keep = valid[a]
        qs = q[first[i]:(first[i + 1] if i + 1 < len(first) else len(q))]
        inc = own[qs] if ref is None else np.concatenate((own[qs], ref[i][None]))
        field = geodesic_field(centres[a][keep], radii[a][keep], tgt[a], inc, arena_north, arena_east, cfg)
        if stats is not None:
            stats["fields"] = stats.get("fields", 0) + 1
        bank.put(int(g), field, None if versions is None else int(vg[i]))
    rows = gq                                      # bank row of each query
    cq, rq, vq = centres[r0[inv]], radii[r0[inv]], valid[r0[inv]]
    pq = own[q]
    wp, length = _waypoints_rows(bank, rows, pq, cfg, cq, rq, vq)
    if ref is not None:
        pw, pl, seen = _on_path_rows(bank, ug, ref, inv, pq, cfg, cq, rq, vq)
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
