"""The route planner's grid: :class:`RouteConfig`, the segment-vs-disc test, and the geodesic
fields (shortest-path distances to a target over a grid window round the known discs) with
:class:`FieldBank`, many fields in padded arrays for the batched planner. The queries that
read them (route targets, single and batched) are :mod:`autonomy.policy.route`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

__all__ = ["RouteConfig", "segment_blocked", "GeodesicField", "geodesic_field", "FieldBank"]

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
