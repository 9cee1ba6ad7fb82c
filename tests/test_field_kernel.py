"""The route planner's compiled field kernel against its plain reference, and the fields it
builds against the sparse-graph builder it replaced (scipy's dijkstra, frozen in
tests/test_env_vectorised.py)."""

from __future__ import annotations

import numpy as np
import pytest

from autonomy.policy.field_kernel import COMPILED, NO_PATH, build_fields, build_fields_reference
from autonomy.policy.geodesic import FieldBank, RouteConfig, field_windows, geodesic_field
from sitl.world import generate_worlds, scenario_by_name


def _specs(scene: str, count: int, seed: int, cfg: RouteConfig, *, window: bool = True):
    """Seeded windows over the scene's worlds: part of the discs known, a few UAVs anywhere."""
    sc = scenario_by_name(scene)
    rng = np.random.default_rng(seed)
    w = generate_worlds(sc, count, rng, n_uavs=8)
    valid = w.obstacle_valid & (rng.random(w.obstacle_valid.shape) < np.where(np.arange(count) % 2, 1.0, 0.6)[:, None])
    pts = rng.uniform([-2.0, -4.0], [17.0, 4.0], (count, 6, 2))
    lo, shape, edges = field_windows(w.obstacle_ne_m, w.obstacle_radius_m, valid, pts.min(1), pts.max(1),
                                     sc.arena_north_m, sc.arena_east_m, cfg, window=window)
    return lo, shape, w.target_ne_m, w.obstacle_ne_m, w.obstacle_radius_m, valid, edges


@pytest.mark.parametrize("scene", ["sparse", "dense", "wall", "cul_de_sac"])
@pytest.mark.parametrize("window,clearance_weight", [(True, 2.0), (False, 0.0), (True, 0.0), (False, 2.0)])
def test_compiled_kernel_is_its_reference(scene, window, clearance_weight):
    assert COMPILED
    cfg = RouteConfig(clearance_weight=clearance_weight)
    lo, shape, tgt, c, r, v, edges = _specs(scene, 6, 3, cfg, window=window)
    rows = np.array([5, 0, 3, 1, 4, 2])  # fields land in the rows asked, whatever the order
    cap = int(shape.prod(1).max()) + 7
    out = [(np.full((6, cap), -1.0), np.full((6, cap), 7, np.int32)) for _ in range(2)]
    for fn, (d, p) in zip((build_fields, build_fields_reference), out):
        fn(lo, shape, tgt, c, r, v, rows, edges, cfg.resolution_m, cfg.inflate_m, cfg.clearance_m,
           cfg.clearance_weight, d, p)
    (d1, p1), (d2, p2) = out
    assert np.array_equal(d1, d2) and np.array_equal(p1, p2)
    for f, row in enumerate(rows):
        n = int(shape[f].prod())
        assert (d1[row, n:] == -1.0).all() and (p1[row, n:] == 7).all()  # the padding is never written
        reached = np.isfinite(d1[row, :n])
        assert reached.any() and (p1[row, :n][~reached] == NO_PATH).all()
        assert ((p1[row, :n][reached] >= 0) & (p1[row, :n][reached] <= n)).all()


def test_one_call_over_many_fields_is_each_field_alone():
    cfg = RouteConfig()
    lo, shape, tgt, c, r, v, edges = _specs("dense", 8, 4, cfg)
    cap = int(shape.prod(1).max())
    d_all, p_all = np.zeros((8, cap)), np.zeros((8, cap), np.int32)
    build_fields(lo, shape, tgt, c, r, v, np.arange(8), edges, 0.5, 0.45, 1.0, 2.0, d_all, p_all)
    for f in range(8):
        d, p = np.zeros((1, cap)), np.zeros((1, cap), np.int32)
        build_fields(lo[f:f + 1], shape[f:f + 1], tgt[f:f + 1], c[f:f + 1], r[f:f + 1], v[f:f + 1], np.zeros(1, np.int64),
                     edges[f:f + 1], 0.5, 0.45, 1.0, 2.0, d, p)
        n = int(shape[f].prod())
        assert np.array_equal(d[0, :n], d_all[f, :n]) and np.array_equal(p[0, :n], p_all[f, :n])


def test_field_bank_build_is_geodesic_field():
    sc = scenario_by_name("wall")
    rng = np.random.default_rng(2)
    w = generate_worlds(sc, 5, rng, n_uavs=8)
    pts = rng.uniform([-2.0, -4.0], [10.0, 4.0], (5, 4, 2))
    cfg = RouteConfig(window_slack_m=1.0)
    bank = FieldBank(7, cfg.resolution_m)
    rows = np.array([6, 0, 2, 3, 1])
    bank.build(rows, w.obstacle_ne_m, w.obstacle_radius_m, w.obstacle_valid, w.target_ne_m, pts.min(1), pts.max(1),
               sc.arena_north_m, sc.arena_east_m, cfg, versions=np.arange(5))
    for f, row in enumerate(rows):
        v = w.obstacle_valid[f]
        g = geodesic_field(w.obstacle_ne_m[f][v], w.obstacle_radius_m[f][v], w.target_ne_m[f], pts[f],
                           sc.arena_north_m, sc.arena_east_m, cfg)
        b = bank.field(int(row))
        assert b.shape == g.shape and np.array_equal(b.origin_ne, g.origin_ne)
        assert np.array_equal(b.dist, g.dist) and np.array_equal(b.pred, g.pred)
        assert bank.version[row] == f and b.contains(pts[f])
    assert not bank.filled[[4, 5]].any()


def test_compiled_segment_test_is_the_numpy_one():
    from autonomy.policy.field_kernel import segments_blocked
    from autonomy.policy.geodesic import segment_blocked

    rng = np.random.default_rng(8)
    p0, p1 = rng.uniform(-5, 5, (800, 2)), rng.uniform(-5, 5, (800, 2))
    p1[:30] = p0[:30]  # zero-length segments
    c, r = rng.uniform(-5, 5, (800, 9, 2)), rng.uniform(0.2, 1.5, (800, 9))
    v = rng.random((800, 9)) < 0.7
    numpy_path = segment_blocked(p0[None], p1[None], c[None], r[None], v[None], 0.45)[0]  # leading axis: numpy
    assert np.array_equal(segments_blocked(p0, p1, c, r, v, 0.45), numpy_path)
    assert np.array_equal(segment_blocked(p0, p1, c, r, v, 0.45), numpy_path) and 0 < numpy_path.sum() < 800


def test_compiled_distance_look_up_is_the_numpy_one():
    cfg = RouteConfig()
    lo, shape, tgt, c, r, v, edges = _specs("dense", 6, 9, cfg)
    bank = FieldBank(6, cfg.resolution_m)
    pts = np.random.default_rng(1).uniform([-2.0, -4.0], [17.0, 4.0], (6, 3, 2))
    bank.build(np.arange(6), c, r, v, tgt, pts.min(1), pts.max(1), (-4.0, 24.0), (-12.0, 12.0), cfg)
    rng = np.random.default_rng(2)
    rows = rng.integers(0, 6, 3000)
    p = rng.uniform([-8.0, -16.0], [28.0, 16.0], (3000, 2))  # inside, across the edges and outside every window
    d0, c0 = bank.distance_at(rows, p, compiled=False)
    d1, c1 = bank.distance_at(rows, p)
    assert np.array_equal(d0, d1) and np.array_equal(c0, c1)
    assert np.isfinite(d0).any() and (c0 == -1).any()


def test_numba_loads_on_first_use_not_on_import():
    """A process that never plans (a launcher, a config check, the flying agent's observation)
    does not pay numba's import (~0.7 s, ~65 MB)."""
    import subprocess
    import sys

    code = ("import sys; import autonomy.policy.env_config, autonomy.policy.observation, autonomy.policy.route, "
            "autonomy.policy.world_pool; print('numba' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "False"
