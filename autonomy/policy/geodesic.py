"""The route planner's grid: :class:`RouteConfig`, the segment-vs-disc test, and the geodesic
fields (shortest-path distances to a target over a grid window round the known discs) with
:class:`FieldBank`, many fields in padded arrays for the batched planner, built many at a time
by the compiled kernel of :mod:`autonomy.policy.field_kernel`. The queries that
read them (route targets, single and batched) are :mod:`autonomy.policy.route`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .field_kernel import COMPILED, NO_PATH, build_fields, distances_at, segments_blocked

__all__ = ["RouteConfig", "segment_blocked", "GeodesicField", "geodesic_field", "field_windows", "FieldBank"]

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
    window_slack_m: float = 0.0
    """And this much more round the UAVs (and the swarm's reference point): a field is kept
    until a UAV leaves its window, so the slack is how far a swarm flies on one field. 0: the
    windows the shipped policies were trained on. A border cell is seeded with its straight
    distance to the target at no clearance cost, so a larger window also changes the routes
    near its border, not only how often a field is rebuilt."""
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
        for n in ("inflate_m", "clearance_m", "clearance_weight", "window_slack_m"):
            if not (np.isfinite(getattr(self, n)) and getattr(self, n) >= 0):
                raise ValueError(f"RouteConfig.{n} must be a finite number >= 0, got {getattr(self, n)!r}")


def segment_blocked(p0: np.ndarray, p1: np.ndarray, centres: np.ndarray, radii: np.ndarray, valid: np.ndarray,
                    inflate_m: float) -> np.ndarray:
    """Whether the segment ``p0 -> p1`` ``[..., 2]`` passes within ``radius + inflate_m`` of a
    valid disc ``centres [..., K, 2]``; ``[...]`` bool. The planner's ``[M, K]`` queries run the
    compiled :func:`autonomy.policy.field_kernel.segments_blocked`; this numpy body is its
    reference (and serves every other shape)."""
    p0, p1, centres = np.asarray(p0, np.float64), np.asarray(p1, np.float64), np.asarray(centres, np.float64)
    if COMPILED and p0.ndim == 2 and centres.ndim == 3 and p0.shape[0] * centres.shape[1] >= 64:
        # the planner's queries: the compiled loop (field_kernel.segments_blocked)
        radii, valid = np.asarray(radii), np.asarray(valid)
        (m,), k = np.broadcast_shapes(p0.shape[:-1], p1.shape[:-1], centres.shape[:-2], radii.shape[:-1],
                                      valid.shape[:-1]), centres.shape[1]
        centres = np.broadcast_to(centres, (m, k, 2))
        return segments_blocked(np.broadcast_to(p0, (m, 2)), np.broadcast_to(p1, (m, 2)), centres,
                                np.broadcast_to(np.asarray(radii, np.float64), (m, k)),
                                np.broadcast_to(np.asarray(valid, bool), (m, k)), inflate_m)
    # north and east apart: the same arithmetic as on [..., 2] rows (a sum of two is one add),
    # without the strided trailing axis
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


def field_windows(centres: np.ndarray, radii: np.ndarray, valid: np.ndarray, include_lo: np.ndarray,
                  include_hi: np.ndarray, arena_north: tuple[float, float], arena_east: tuple[float, float],
                  cfg: RouteConfig, *, window: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid windows of F fields: (origin [F, 2], shape [F, 2], seeding edges [F, 4]).

    Field f covers its valid discs ``centres [F, K, 2]``/``radii [F, K]`` grown by
    ``inflate_m + margin_m``, the box ``include_lo``/``include_hi [F, 2]`` of its points
    (the querying UAVs and the reference) grown by ``margin_m + window_slack_m``, and a further
    ``margin_m``, clipped to the arena (whose edges block); ``window=False``: the whole arena.
    An edge (north low, north high, east low, east high) short of the arena's seeds."""
    res, infl = cfg.resolution_m, cfg.inflate_m
    f = len(include_lo)
    a_lo = np.array([arena_north[0], arena_east[0]], np.float64) + infl
    a_hi = np.array([arena_north[1], arena_east[1]], np.float64) - infl
    if window:
        grow = cfg.window_slack_m
        lo = np.asarray(include_lo, np.float64) - grow
        hi = np.asarray(include_hi, np.float64) + grow
        if centres.shape[1]:
            r = (radii + infl + cfg.margin_m)[..., None]
            v = valid[..., None]
            lo = np.minimum(lo, np.where(v, centres - r, np.inf).min(1))
            hi = np.maximum(hi, np.where(v, centres + r, -np.inf).max(1))
        lo = np.maximum(lo - cfg.margin_m, a_lo)
        hi = np.minimum(hi + cfg.margin_m, a_hi)
    else:
        lo, hi = np.broadcast_to(a_lo, (f, 2)).copy(), np.broadcast_to(a_hi, (f, 2)).copy()
    shape = np.maximum(np.floor((hi - lo) / res).astype(np.int64) + 1, 2)
    edges = np.concatenate((lo > a_lo + 1e-9, hi < a_hi - 1e-9), axis=1)[:, [0, 2, 1, 3]]
    return lo, shape, edges


def geodesic_field(centres: np.ndarray, radii: np.ndarray, target_ne: np.ndarray, include_ne: np.ndarray,
                   arena_north: tuple[float, float], arena_east: tuple[float, float], cfg: RouteConfig,
                   *, window: bool = True) -> GeodesicField:
    """Shortest-path distances to ``target_ne`` round the discs ``centres [K, 2]``/``radii [K]``
    (:mod:`autonomy.policy.field_kernel` computes them).

    The grid covers the discs, the points ``include_ne [M, 2]`` and a margin
    (:func:`field_windows`; the whole arena with ``window=False``), clipped to the arena."""
    bank = FieldBank(1, cfg.resolution_m)
    inc = np.asarray(include_ne, np.float64).reshape(-1, 2)
    c = np.asarray(centres, np.float64).reshape(1, -1, 2)
    r = np.asarray(radii, np.float64).reshape(1, -1)
    lo = inc.min(0, initial=np.inf, keepdims=True) if len(inc) else np.full((1, 2), np.inf)
    hi = inc.max(0, initial=-np.inf, keepdims=True) if len(inc) else np.full((1, 2), -np.inf)
    bank.build(np.zeros(1, np.int64), c, r, np.ones(r.shape, bool), np.asarray(target_ne, np.float64)[None], lo, hi,
               arena_north, arena_east, cfg, window=window)
    return bank.field(0)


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
        self.pred = np.full((rows, max(int(cells), 1)), NO_PATH, np.int32)

    @property
    def rows(self) -> int:
        return len(self.filled)

    def put(self, row: int, field: GeodesicField, version: int | None = None) -> None:
        if abs(field.res - self.res) > 1e-12:
            raise ValueError(f"FieldBank: field resolution {field.res} differs from the bank's {self.res}")
        n = field.shape[0] * field.shape[1]
        self._reserve(n)
        self.origin[row], self.shape[row], self.target[row] = field.origin_ne, field.shape, field.target_ne
        self.dist[row, :n], self.pred[row, :n] = field.dist, field.pred
        self.version[row] = self._NONE if version is None else version
        self.filled[row] = True

    def _reserve(self, cells: int) -> None:
        if cells > self.dist.shape[1]:  # grow the padding (rare: a larger window than any before)
            cap = max(cells, int(self.dist.shape[1] * 1.5))
            dist = np.full((self.rows, cap), np.inf)
            pred = np.full((self.rows, cap), NO_PATH, np.int32)
            dist[:, :self.dist.shape[1]], pred[:, :self.pred.shape[1]] = self.dist, self.pred
            self.dist, self.pred = dist, pred

    def build(self, rows: np.ndarray, centres: np.ndarray, radii: np.ndarray, valid: np.ndarray, target_ne: np.ndarray,
              include_lo: np.ndarray, include_hi: np.ndarray, arena_north: tuple[float, float],
              arena_east: tuple[float, float], cfg: RouteConfig, *, window: bool = True,
              versions: np.ndarray | None = None) -> None:
        """Build F fields in one kernel call: field f (target ``target_ne[f]``, the discs
        ``centres[f]``/``radii[f]`` where ``valid[f]``, the points' box ``include_lo[f]``..
        ``include_hi[f]``; :func:`field_windows`) into row ``rows[f]``, its version ``versions[f]``."""
        rows = np.asarray(rows, np.int64)
        if not len(rows):
            return
        if abs(cfg.resolution_m - self.res) > 1e-12:
            raise ValueError(f"FieldBank: route resolution {cfg.resolution_m} differs from the bank's {self.res}")
        lo, shape, edges = field_windows(centres, radii, valid, include_lo, include_hi, arena_north, arena_east, cfg,
                                         window=window)
        self._reserve(int(shape.prod(1).max()))
        build_fields(lo, shape, target_ne, centres, radii, valid, rows, edges, cfg.resolution_m, cfg.inflate_m,
                     cfg.clearance_m, cfg.clearance_weight, self.dist, self.pred)
        self.origin[rows], self.shape[rows], self.target[rows] = lo, shape, target_ne
        self.version[rows] = self._NONE if versions is None else versions
        self.filled[rows] = True

    def copy_rows(self, rows: np.ndarray, src: "FieldBank", src_rows: np.ndarray) -> None:
        """Rows ``rows`` become ``src``'s rows ``src_rows`` (-1: left as they are, unread: a
        world without obstacles); versions are the caller's to set."""
        keep = np.asarray(src_rows) >= 0
        rows, src_rows = np.asarray(rows)[keep], np.asarray(src_rows)[keep]
        if not len(rows):
            return
        if abs(src.res - self.res) > 1e-12:
            raise ValueError(f"FieldBank: source resolution {src.res} differs from the bank's {self.res}")
        width = int(src.shape[src_rows].prod(1).max())
        self._reserve(width)
        self.dist[rows, :width], self.pred[rows, :width] = src.dist[src_rows, :width], src.pred[src_rows, :width]
        self.origin[rows], self.shape[rows], self.target[rows] = src.origin[src_rows], src.shape[src_rows], src.target[src_rows]
        self.filled[rows] = True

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

    def distance_at(self, rows: np.ndarray, p: np.ndarray, *, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`GeodesicField.distance_at` for points ``p [M, 2]``, each on row ``rows [M]``
        (compiled: :func:`autonomy.policy.field_kernel.distances_at`; ``compiled=False``: this
        numpy reference)."""
        if compiled and COMPILED:
            return distances_at(self.dist, self.origin, self.shape, rows, p, self.res)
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
