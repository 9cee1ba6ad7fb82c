"""The batched env's fast paths against a frozen copy of the code they replaced (issues 13 and 26).

``FormationEnv`` reads the reward's and the critic's shortest-path fields from banks built once
per world (a pool world's once in the pool), plans every world's route in one numpy pass
(``route_targets_batched``), keeps an actor's field while its map holds every route
(``FootprintMaps.route_version``), and builds every field due in one call of the compiled kernel
(``autonomy.policy.field_kernel``). ``_ReferenceEnv`` below is the env as it was before (session
6): per-world reward fields, the per-group planner ``route.route_targets`` with a dict cache
and a new field at every new map version, and verbatim copies of the old sparse-graph
``geodesic_field`` (scipy's dijkstra) and ``segment_blocked`` (``_ref_*``), swapped into
``route`` while the reference runs. Twin envs on the same seeds and actions must give the same
states, rewards, episode ends (resets of finished worlds included) and observations, but for
the route-target block, which is held to a stated tolerance:

- the kernel settles equal-length paths in another order than scipy's heap: the distances are
  bit for bit the same, the next cell differs on ~0.1 % of cells (a tie), and a route target
  that follows another of two equal paths points up to a few degrees apart;
- an actor's field is kept while no disc of its map appeared, went, or moved or resized by
  more than ROUTE_MOVE_TOL_M (0.1 m): a route target then reads a field up to 0.1 m stale;
- the critic's (and the 'global' actor's) truth route is planned over the whole arena, built
  once per world, where the reference planned over a window round the swarm rebuilt as it
  flew: a different cost map near the window's border, so it is checked against the frozen
  builder's whole-arena fields instead.
"""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from autonomy.policy import route
from autonomy.policy.env_config import EnvConfig
from autonomy.policy.formation_env import FormationEnv
from autonomy.policy.geodesic import FieldBank, GeodesicField, RouteConfig
from autonomy.policy.route import route_targets, route_targets_batched
from autonomy.policy.world_pool import WorldPool
from sitl.world import generate_worlds, scenario_by_name

# ---- frozen reference: the code before the batched paths (verbatim but for the names) -------

_NBR = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_NBR_W = np.where(np.abs(_NBR).sum(1) == 2, np.sqrt(2.0), 1.0)

def _ref_segment_blocked(p0: np.ndarray, p1: np.ndarray, centres: np.ndarray, radii: np.ndarray, valid: np.ndarray,
                    inflate_m: float) -> np.ndarray:
    """Whether the segment ``p0 -> p1`` ``[..., 2]`` passes within ``radius + inflate_m`` of a
    valid disc ``centres [..., K, 2]``; ``[...]`` bool."""
    d = p1 - p0
    L2 = np.maximum((d * d).sum(-1), 1e-12)[..., None]
    rel = centres - p0[..., None, :]
    t = np.clip((rel * d[..., None, :]).sum(-1) / L2, 0.0, 1.0)
    closest = p0[..., None, :] + t[..., None] * d[..., None, :]
    gap2 = ((centres - closest) ** 2).sum(-1)
    rr = radii + inflate_m
    return (valid & (gap2 < rr * rr)).any(-1)


def _ref_geodesic_field(centres: np.ndarray, radii: np.ndarray, target_ne: np.ndarray, include_ne: np.ndarray,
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
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    cells = lo + res * np.stack((ii, jj), -1).reshape(-1, 2)          # [HW, 2]
    free = np.ones(h * w, bool)
    cost = np.ones(h * w)
    if len(centres):
        d2 = ((cells[:, None, :] - centres[None]) ** 2).sum(-1)
        free = ~(d2 < (radii + infl)[None] ** 2).any(-1)
        if cfg.clearance_m > 0 and cfg.clearance_weight > 0:
            gap = (np.sqrt(d2) - (radii + infl)[None]).min(-1)  # beyond the inflated surface
            cost += cfg.clearance_weight * np.clip(1.0 - gap / cfg.clearance_m, 0.0, 1.0)
    # 8-connected edges between free cells; a diagonal needs both side cells free (no corner cutting)
    src, dst, wt = [], [], []
    idx = np.arange(h * w).reshape(h, w)
    f2 = free.reshape(h, w)
    for (di, dj), wgt in zip(_NBR, _NBR_W):
        i0, i1 = max(0, -di), h - max(0, di)
        j0, j1 = max(0, -dj), w - max(0, dj)
        a = idx[i0:i1, j0:j1]
        b = idx[i0 + di:i1 + di, j0 + dj:j1 + dj]
        ok = f2[i0:i1, j0:j1] & f2[i0 + di:i1 + di, j0 + dj:j1 + dj]
        if di and dj:
            ok &= f2[i0 + di:i1 + di, j0:j1] & f2[i0:i1, j0 + dj:j1 + dj]
        src.append(a[ok])
        dst.append(b[ok])
        wt.append(wgt * res * 0.5 * (cost[a[ok]] + cost[b[ok]]))
    # the seed node S = h*w: edges S -> seed cells. The target cell (cost: the hop to it) and,
    # when the window does not reach the arena edge, border cells that see the target straight
    seeds, seed_cost = [], []
    tij = np.rint((target_ne - lo) / res).astype(int)
    if 0 <= tij[0] < h and 0 <= tij[1] < w and free[tij[0] * w + tij[1]]:
        seeds.append(np.array([tij[0] * w + tij[1]]))
        seed_cost.append(np.array([np.linalg.norm(cells[tij[0] * w + tij[1]] - target_ne)]))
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
        bp = cells[bcells]
        if len(centres):
            blocked = _ref_segment_blocked(bp, np.broadcast_to(target_ne, bp.shape), np.broadcast_to(centres, (len(bp),) + centres.shape),
                                      np.broadcast_to(radii, (len(bp), len(radii))), np.ones((len(bp), len(radii)), bool), infl)
            bcells, bp = bcells[~blocked], bp[~blocked]
        seeds.append(bcells)
        seed_cost.append(np.linalg.norm(bp - target_ne, axis=-1))
    n = h * w
    if seeds:
        s = np.concatenate(seeds)
        src.append(np.full(len(s), n))
        dst.append(s)
        wt.append(np.concatenate(seed_cost) + 1e-9)  # csgraph drops explicit zeros
    # grid edges go both ways, so distances from S along S -> seed -> ... are distances to the
    # target, and pred[i] (i's predecessor on the path from S) is i's next cell towards it
    g = csr_matrix((np.concatenate(wt), (np.concatenate(src), np.concatenate(dst))), shape=(n + 1, n + 1))
    dist, pred = dijkstra(g, directed=True, indices=n, return_predecessors=True)
    return GeodesicField(origin_ne=lo, res=res, shape=shape, dist=dist[:n], pred=pred[:n],
                         target_ne=target_ne)


@contextlib.contextmanager
def _frozen_route():
    """The old segment test and field builder inside ``route`` (route_targets looks them up there)."""
    saved = route.segment_blocked, route.geodesic_field
    route.segment_blocked, route.geodesic_field = _ref_segment_blocked, _ref_geodesic_field
    try:
        yield
    finally:
        route.segment_blocked, route.geodesic_field = saved


def _fresh_worlds(env, count):
    w = generate_worlds(env.scenario, count, env.rng, n_uavs=env.n)
    return w.target_ne_m, w.obstacle_ne_m, w.obstacle_radius_m, w.obstacle_valid


class _ReferenceEnv(FormationEnv):
    """FormationEnv with the pre-batching reset, reward field and planner paths."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self._true_fields = [None] * self.b
        self._route_cache = {}

    def reset(self):
        with _frozen_route():
            return super().reset()

    def step(self, a):
        with _frozen_route():
            return super().step(a)

    def global_state(self):
        with _frozen_route():
            return super().global_state()

    def _reset_idx(self, idx: np.ndarray) -> None:
        if idx.size == 0:
            return
        t, o, r, v = (self.pool.draw(idx.size, self.rng) if self.pool is not None else
                      _fresh_worlds(self, idx.size))
        self.target_ne_m[idx], self.obstacle_ne_m[idx], self.obstacle_radius_m[idx], self.obstacle_valid[idx] = t, o, r, v
        j = self.cfg.start_jitter_m
        ne = self._home[None] + (self.rng.uniform(-j, j, (idx.size, self.n, 2)) if j > 0 else 0.0)
        for name in ("pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2"):
            getattr(self.state, name)[idx] = 0.0
        self.state.pos_ned_m[idx, :, :2] = ne
        self.state.pos_ned_m[idx, :, 2] = self.altitude_ned_m
        self.state.yaw_rad[idx] = 0.0
        self.state.wind_ned_m_s[idx] = 0.0
        self.steps[idx] = 0
        self.finished[idx] = False
        self._episode[idx] += 1
        if self.maps is not None:
            self.maps.reset(idx)
        cfg = self.cfg
        if cfg.geodesic_reward or cfg.route_time_scale:
            sc = self.scenario
            for w in idx:
                c, r = self.obstacle_ne_m[w][self.obstacle_valid[w]], self.obstacle_radius_m[w][self.obstacle_valid[w]]
                # path length, no clearance cost: the reward pays metres of progress
                self._true_fields[w] = (_ref_geodesic_field(c, r, self.target_ne_m[w], self.state.pos_ned_m[w, :, :2],
                                                            sc.arena_north_m, sc.arena_east_m,
                                                            replace(cfg.route, clearance_weight=0.0), window=False)
                                        if len(c) else None)
                if cfg.route_time_scale:
                    start = self.state.pos_ned_m[w, :, :2].mean(0)
                    straight = float(np.linalg.norm(self.target_ne_m[w] - start))
                    geo = straight if self._true_fields[w] is None else float(self._true_fields[w].distance_at(start[None])[0][0])
                    scale = max(1.0, geo / max(straight, 1e-6)) if np.isfinite(geo) else 1.0
                    self.max_steps_w[w] = int(np.ceil(cfg.max_steps * scale))
        pos = self.state.pos_ned_m[idx, :, :2]
        self._phi[idx] = self._disc_distance(pos, self.target_ne_m[idx], idx)

    def _disc_distance(self, pos_ne, target_ne, idx=None):
        """Each UAV's distance to the template disc laid on the target: the navigation
        potential (zero once inside: there the formation term arranges the swarm). Measured
        along the shortest path round the true obstacles with ``geodesic_reward``."""
        d = np.linalg.norm(target_ne[:, None, :] - pos_ne, axis=-1)
        if self.cfg.geodesic_reward:
            worlds = np.arange(self.b) if idx is None else np.asarray(idx)
            for row, w in enumerate(worlds):
                f = self._true_fields[w]
                if f is not None:
                    g, _ = f.distance_at(pos_ne[row])
                    # inside an inflated disc or cut off: fall back to the straight distance
                    d[row] = np.where(np.isfinite(g), np.maximum(g, d[row]), d[row])
        return np.maximum(d - self.arrive_r, 0.0)

    def route_targets(self, source: str, ctr: np.ndarray, rad: np.ndarray, val: np.ndarray,
                      planner: bool | None = None) -> np.ndarray:
        """The target block's point for every UAV ``[B, N, 2]``: the mission target, or with
        the planner the route target round what the UAV knows (autonomy.policy.route).
        (``planner``, the fallback's override, came later; the reference always plans as configured.)"""
        assert planner is None
        b, n = self.b, self.n
        tgt = np.broadcast_to(self.target_ne_m[:, None], (b, n, 2))
        if not self.cfg.planner or ctr.shape[-2] == 0:
            return tgt
        p = self.state.pos_ned_m[..., :2]
        sc = self.scenario
        shared = source in ("footprint", "global", "truth")
        if source == "global":  # the ablation plans on what it knows: the truth
            ctr, rad, val = self.visible_obstacles("truth")
        if source == "footprint":  # the route is planned on the broadcast map (one field per world)
            ctr, rad, val = self.visible_obstacles("footprint_map")
        if shared:
            groups = np.repeat(np.arange(b), n)
            if source == "footprint":
                versions = self.maps.version * 1000003 + self._episode
            else:
                versions = self._episode.copy()
            cache = self._route_cache.setdefault(source, {})
        else:
            groups, versions, cache = None, None, None
        ref = None
        if self.cfg.route_reference == "centroid":  # every UAV sees the whole swarm (its states are broadcast)
            ref = np.broadcast_to(p.mean(axis=1, keepdims=True), (b, n, 2)).reshape(-1, 2)
        out = route_targets(p.reshape(-1, 2), tgt.reshape(-1, 2), ctr.reshape(b * n, -1, 2), rad.reshape(b * n, -1),
                            val.reshape(b * n, -1), arena_north=sc.arena_north_m, arena_east=sc.arena_east_m,
                            cfg=self.cfg.route, groups=groups, stats=self.route_stats, cache=cache, versions=versions,
                            reference_ne=ref)
        return out.reshape(b, n, 2)



# ---- the pieces ---------------------------------------------------------------------------------

def _windows(scene: str, count: int, seed: int):
    sc = scenario_by_name(scene)
    rng = np.random.default_rng(seed)
    w = generate_worlds(sc, count, rng, n_uavs=8)
    for i in range(count):
        v = w.obstacle_valid[i] & (rng.random(w.obstacle_valid.shape[1]) < (1.0 if i % 2 else 0.6))
        inc = rng.uniform([-2.0, -4.0], [17.0, 4.0], (int(rng.integers(1, 9)), 2))
        yield sc, w.obstacle_ne_m[i][v], w.obstacle_radius_m[i][v], w.target_ne_m[i], inc


def _assert_same_field(a: GeodesicField, b: GeodesicField, *, tie_share: float = 0.03) -> None:
    """``b`` is ``a`` up to ties: the same window, distances and seeds; where the next cell
    differs (at most ``tie_share`` of the reached cells) it is a neighbour nearer the target."""
    assert a.shape == b.shape and np.array_equal(a.origin_ne, b.origin_ne)
    reached = np.isfinite(a.dist)
    assert np.array_equal(reached, np.isfinite(b.dist))
    np.testing.assert_allclose(b.dist[reached], a.dist[reached], rtol=0, atol=1e-9)
    n = a.dist.size
    assert np.array_equal(a.pred == n, b.pred == n)
    diff = np.flatnonzero(a.pred != b.pred)
    assert len(diff) <= tie_share * max(reached.sum(), 1)
    w = a.shape[1]
    nb = b.pred[diff]
    assert ((nb >= 0) & (nb < n)).all()
    assert (np.abs(nb // w - diff // w) <= 1).all() and (np.abs(nb % w - diff % w) <= 1).all()
    assert (b.dist[nb] < b.dist[diff]).all()


@pytest.mark.parametrize("scene", ["sparse", "dense", "wall", "cul_de_sac"])
def test_geodesic_field_is_the_frozen_builder(scene):
    n = 0
    for sc, c, r, t, inc in _windows(scene, 6, 11):
        for window, cw in ((True, 2.0), (False, 0.0), (True, 0.0)):
            cfg = RouteConfig(clearance_weight=cw)
            a = _ref_geodesic_field(c, r, t, inc, sc.arena_north_m, sc.arena_east_m, cfg, window=window)
            b = route.geodesic_field(c, r, t, inc, sc.arena_north_m, sc.arena_east_m, cfg, window=window)
            _assert_same_field(a, b)
            n += int(np.isfinite(a.dist).sum() > 0)
    assert n > 0


def test_segment_blocked_is_the_frozen_test():
    rng = np.random.default_rng(3)
    p0, p1 = rng.uniform(-5, 5, (500, 2)), rng.uniform(-5, 5, (500, 2))
    p1[:20] = p0[:20]  # zero-length segments
    c, r = rng.uniform(-5, 5, (500, 7, 2)), rng.uniform(0.2, 1.5, (500, 7))
    v = rng.random((500, 7)) < 0.8
    a, b = _ref_segment_blocked(p0, p1, c, r, v, 0.45), route.segment_blocked(p0, p1, c, r, v, 0.45)
    assert np.array_equal(a, b) and 0 < a.sum() < len(a)


def test_field_bank_reads_like_the_fields():
    fields, pts = [], []
    for sc, c, r, t, inc in _windows("dense", 8, 5):
        fields.append(route.geodesic_field(c, r, t, inc, sc.arena_north_m, sc.arena_east_m, RouteConfig()))
    bank = FieldBank(len(fields), 0.5, cells=10)  # grows as fields come in
    for i, f in enumerate(fields):
        bank.put(i, f, version=i)
    rng = np.random.default_rng(0)
    rows = rng.integers(0, len(fields), 400)
    p = rng.uniform([-3.0, -6.0], [20.0, 6.0], (400, 2))
    d, cell = bank.distance_at(rows, p)
    for i, f in enumerate(fields):
        m = rows == i
        d0, c0 = f.distance_at(p[m])
        assert np.array_equal(d0, d[m]) and np.array_equal(c0, cell[m])
        g = bank.field(i)
        assert np.array_equal(g.dist, f.dist) and np.array_equal(g.pred, f.pred) and g.shape == f.shape
        lo, hi = p[m].min(0, keepdims=True), p[m].max(0, keepdims=True)
        assert bank.contains(np.array([i]), lo, hi)[0] == f.contains(p[m])


@pytest.mark.parametrize("scene,reference,grouped", [("sparse", True, True), ("wall", True, True),
                                                     ("cul_de_sac", False, True), ("dense", True, False)])
def test_route_targets_batched_is_route_targets(scene, reference, grouped):
    """Over a moving swarm, with the cache: the same targets, the same fields built."""
    sc = scenario_by_name(scene)
    rng = np.random.default_rng(7)
    b, n = 6, 5
    w = generate_worlds(sc, b, rng, n_uavs=n)
    p = np.stack([np.array([0.0, 0.0]) + rng.uniform(-1.5, 1.5, (n, 2)) for _ in range(b)])
    cfg = RouteConfig(margin_m=0.5)  # tight windows: the swarm leaves them
    cache, cache_old, bank = {}, {}, FieldBank(b if grouped else b * n, cfg.resolution_m)
    s1, s2 = {}, {}
    drift = rng.uniform(-1.0, 1.0, (b, 1, 2)) * np.array([0.3, 0.9]) + np.array([1.3, 0.0])
    for t in range(16):  # the swarms wander out of their windows (a rebuild within a version)
        p = p + drift + rng.uniform(-0.2, 0.2, p.shape)
        ctr = np.broadcast_to(w.obstacle_ne_m[:, None], (b, n) + w.obstacle_ne_m.shape[1:]).reshape(b * n, -1, 2)
        rad = np.broadcast_to(w.obstacle_radius_m[:, None], (b, n, w.obstacle_radius_m.shape[1])).reshape(b * n, -1)
        val = np.broadcast_to(w.obstacle_valid[:, None], (b, n, w.obstacle_valid.shape[1])).reshape(b * n, -1)
        tgt = np.broadcast_to(w.target_ne_m[:, None], (b, n, 2)).reshape(-1, 2)
        ref = np.broadcast_to(p.mean(1, keepdims=True), p.shape).reshape(-1, 2) if reference else None
        groups = np.repeat(np.arange(b), n) if grouped else None
        versions = np.full(b, t // 8) if grouped else None  # a new map every 8 steps
        kw = dict(arena_north=sc.arena_north_m, arena_east=sc.arena_east_m, cfg=cfg, groups=groups,
                  versions=versions, reference_ne=ref)
        a = route_targets(p.reshape(-1, 2), tgt, ctr, rad, val, cache=cache if grouped else None, stats=s1, **kw)
        c = route_targets_batched(p.reshape(-1, 2), tgt, ctr, rad, val, bank=bank, stats=s2, **kw)
        np.testing.assert_allclose(c, a, rtol=0, atol=1e-9)
        with _frozen_route():
            old = route_targets(p.reshape(-1, 2), tgt, ctr, rad, val, cache=cache_old if grouped else None, **kw)
        _assert_route_close(c, old, p.reshape(-1, 2), tgt)
    assert s1 == s2 and s1["blocked"] > 0
    if scene == "sparse":  # more builds than map versions: some came from a swarm leaving its window
        assert s1["fields"] > 2 * b


def _route_angles(new: np.ndarray, old: np.ndarray, own: np.ndarray) -> np.ndarray:
    u, v = new - own, old - own
    cos = (u * v).sum(-1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _assert_route_close(new: np.ndarray, old: np.ndarray, own: np.ndarray, tgt: np.ndarray) -> None:
    """Route targets of the kernel's fields against the frozen planner's: the same where the
    straight line is clear; otherwise the same remaining length within 0.05 m and direction
    within 1 degree for at least 95 % of them (the others followed the other of two equal paths)."""
    clear = np.all(old == tgt, axis=-1)
    np.testing.assert_array_equal(new[clear], old[clear])
    if (~clear).any():
        ang = _route_angles(new[~clear], old[~clear], own[~clear])
        dl = np.abs(np.linalg.norm(new[~clear] - own[~clear], axis=-1) - np.linalg.norm(old[~clear] - own[~clear], axis=-1))
        assert ((ang <= 1.0) & (dl <= 0.05)).mean() >= 0.95, (np.percentile(ang, [50, 95, 100]), dl.max())


# ---- the env, step by step ------------------------------------------------------------------

_KEYS = ("reward", "done", "success", "collision", "timeout", "episode_steps", "formation_error_m", "target_distance_m")


def _twins(pool_size: int = 0, **kw):
    cfg = EnvConfig(world_pool_size=0, **kw)
    pool_new = pool_ref = None
    if pool_size:  # the same pool worlds for both (a pool is drawn from the env's rng at init)
        pool_new = WorldPool(cfg.scenario_config, pool_size, np.random.default_rng(99))
        pool_ref = WorldPool(cfg.scenario_config, pool_size, np.random.default_rng(99))
    return (FormationEnv(cfg, np.random.default_rng(0), pool=pool_new),
            _ReferenceEnv(cfg, np.random.default_rng(0), pool=pool_ref))


_TARGET = slice(2, 5)  # the observation's target block: direction (2), clipped distance (1)


def _assert_obs_close(o_new: np.ndarray, o_ref: np.ndarray, what: str, close: list | None) -> None:
    """Every column but the target block equal; the target block's agents collected in
    ``close`` (within 1 degree and 0.05 m of the reference's) or, with ``close`` None, not compared."""
    keep = np.ones(o_new.shape[-1], bool)
    keep[_TARGET] = False
    np.testing.assert_allclose(o_new[..., keep], o_ref[..., keep], rtol=0, atol=1e-6, err_msg=what)
    if close is not None:
        cos = (o_new[..., 2:4] * o_ref[..., 2:4]).sum(-1)
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        dl = np.abs(o_new[..., 4] - o_ref[..., 4]) * 6.0  # ObservationConfig.target_distance_clip_m
        close.append(((ang <= 1.0) & (dl <= 0.05)).ravel())


def _run_twins(new, ref, steps: int, *, scale: float = 1.5, critic_every: int = 3) -> dict:
    # the 'global' actor plans on the truth as the critic does: the whole arena, not the reference's window
    close = None if new.cfg.obstacle_source == "global" else []
    _assert_obs_close(new.reset(), ref.reset(), "obs at reset", close)
    if critic_every == 1:  # as training reads it: on every observation, the reset's included
        _assert_obs_close(new.global_state(), ref.global_state(), "critic at reset", None)
    rng = np.random.default_rng(1)
    ends = {"done": 0, "steps": 0}
    for i in range(steps):
        a = rng.uniform(-scale, scale, (new.b, new.n, 2))
        rn, rr = new.step(a), ref.step(a)
        _assert_obs_close(rn.obs, rr.obs, f"obs at step {i}", close)
        for k in _KEYS:
            np.testing.assert_allclose(getattr(rn, k), getattr(rr, k), rtol=0, atol=1e-9, err_msg=f"{k} at step {i}")
        np.testing.assert_array_equal(new.state.pos_ned_m, ref.state.pos_ned_m)
        np.testing.assert_array_equal(new.max_steps_w, ref.max_steps_w)
        np.testing.assert_allclose(new._phi, ref._phi, rtol=0, atol=1e-9)
        if i % critic_every == 0:
            _assert_obs_close(new.global_state(), ref.global_state(), f"critic at step {i}", None)
        ends["done"] += int(rn.done.sum())
        ends["steps"] += 1
    if close:
        share = np.concatenate(close).mean()
        assert share >= 0.97, f"only {share:.3f} of the route targets within tolerance"
    if new.cfg.obstacle_source in ("footprint", "local"):  # the same queries, no more fields
        assert new.route_stats["queries"] == ref.route_stats["queries"]
        assert new.route_stats.get("fields", 0) <= ref.route_stats.get("fields", 0)
    return ends


@pytest.mark.parametrize("scene,n,source,pool", [
    ("sparse", 4, "global", 8),
    ("sparse", 16, "footprint", 0),
    ("dense", 8, "local", 0),
    ("dense", 4, "none", 8),
    ("wall", 8, "footprint", 8),
    ("wall", 16, "global", 0),
    ("cul_de_sac", 16, "global", 8),
    ("cul_de_sac", 8, "local", 8),
])
def test_env_equals_reference(scene, n, source, pool):
    new, ref = _twins(pool, n_uavs=n, batch_size=6, scenario=scene, obstacle_source=source, max_steps=20)
    # 'global' shares its fields with the critic: equal to the reference when the critic reads
    # the state on every step, as training does (read less often, a field the actor kept is a
    # window built at another step: the same path up to the grid, not the same bits)
    ends = _run_twins(new, ref, 26, critic_every=1 if source == "global" else 3)
    assert ends["done"] > 0, "no world finished: the resets went untested"


@pytest.mark.parametrize("kw", [dict(route_reference="own"), dict(planner=False), dict(geodesic_reward=False),
                                dict(route_time_scale=False), dict(autoreset=False)])
def test_env_options_equal_reference(kw):
    new, ref = _twins(8, n_uavs=8, batch_size=6, scenario="sparse", obstacle_source="global", max_steps=15, **kw)
    ends = _run_twins(new, ref, 20, critic_every=1)
    assert ends["done"] > 0


def test_global_actor_and_truth_critic_share_their_fields():
    """The 'global' source plans on the truth, as the critic's state does: with the critic read
    on every step the env builds no field for either but each world's truth field, and the
    observations are the actor-only run's, bit for bit."""
    cfg = EnvConfig(world_pool_size=0, n_uavs=8, batch_size=6, scenario="wall", obstacle_source="global", max_steps=20)
    a, c = FormationEnv(cfg, np.random.default_rng(5)), FormationEnv(cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(a.reset(), c.reset())
    c.global_state()
    rng = np.random.default_rng(2)
    for _ in range(25):
        act = rng.uniform(-1.5, 1.5, (a.b, a.n, 2))
        ra, rc = a.step(act), c.step(act)
        np.testing.assert_array_equal(ra.obs, rc.obs)
        c.global_state()
    assert a.route_stats["truth_fields"] > 0 and "fields" not in a.route_stats
    assert c.route_stats == a.route_stats  # the critic re-uses the actor's answer


@pytest.mark.parametrize("scene,pool", [("dense", 0), ("wall", 4), ("sparse", 4)])
def test_critic_truth_route_is_the_planner_on_the_frozen_whole_arena_fields(scene, pool):
    """The critic's truth route: the one planner on each world's whole-arena field, the same
    (up to ties) as on the frozen builder's field of that world."""
    new, _ = _twins(pool, n_uavs=8, batch_size=6, scenario=scene, obstacle_source="local", max_steps=30)
    new.reset()
    rng = np.random.default_rng(4)
    bank = FieldBank(new.b, new.cfg.route.resolution_m)
    sc = new.scenario
    for step in range(12):
        new.step(rng.uniform(-1.5, 1.5, (new.b, new.n, 2)))
        state = new.global_state()
        for w in range(new.b):
            v = new.obstacle_valid[w]
            bank.put(w, _ref_geodesic_field(new.obstacle_ne_m[w][v], new.obstacle_radius_m[w][v], new.target_ne_m[w],
                                            np.zeros((0, 2)), sc.arena_north_m, sc.arena_east_m, new.cfg.route,
                                            window=False))
        b, n = new.b, new.n
        p = new.state.pos_ned_m[..., :2]
        ctr, rad, val = new.visible_obstacles("truth")
        tgt = np.broadcast_to(new.target_ne_m[:, None], (b, n, 2)).reshape(-1, 2)
        with _frozen_route():
            old = route_targets_batched(p.reshape(-1, 2), tgt, ctr.reshape(b * n, -1, 2), rad.reshape(b * n, -1),
                                        val.reshape(b * n, -1), arena_north=sc.arena_north_m, arena_east=sc.arena_east_m,
                                        cfg=new.cfg.route, bank=bank, groups=np.repeat(np.arange(b), n), build=False,
                                        reference_ne=np.broadcast_to(p.mean(1, keepdims=True), p.shape).reshape(-1, 2))
        ours = new.route_targets("truth", ctr, rad, val).reshape(-1, 2)
        _assert_route_close(ours, old, p.reshape(-1, 2), tgt)
        # built per world, never per step: the reward's and the critic's of each episode so far at most
        assert new.route_stats["truth_fields"] <= 2 * int(new._episode.sum())


def test_pool_builds_each_reward_field_once():
    new, ref = _twins(4, n_uavs=4, batch_size=8, scenario="dense", max_steps=10)
    _run_twins(new, ref, 15, critic_every=1)
    route_cfg = replace(new.cfg.route, clearance_weight=0.0)
    (bank, built), = [v for k, v in new.pool._true_banks.items() if k[0] == route_cfg]
    assert built.all() and bank.filled.sum() == 4
    # the reward's four and the critic's four (the route's clearance cost), each once
    assert new.route_stats["truth_fields"] == 8
    p = new.pool
    for i in range(4):
        v = p.obstacle_valid[i]
        f = _ref_geodesic_field(p.obstacle_ne_m[i][v], p.obstacle_radius_m[i][v], p.target_ne_m[i], np.zeros((0, 2)),
                                new.scenario.arena_north_m, new.scenario.arena_east_m, route_cfg, window=False)
        _assert_same_field(f, bank.field(i))
