"""route_targets_batched's compiled waypoint and swarm-path searches (autonomy.policy.route_kernel)
against its numpy passes (the reference), bit for bit, over moving swarms on every scene, with
and without a reference point, grouped and not, tight windows and the footprint's padded maps."""

from __future__ import annotations

import numpy as np
import pytest

from autonomy.policy import route
from autonomy.policy.geodesic import FieldBank, RouteConfig
from autonomy.policy.route import route_targets_batched
from sitl.world import generate_worlds, scenario_by_name


@pytest.mark.parametrize("scene,reference,grouped,margin", [("sparse", True, True, 0.5), ("wall", True, True, 2.0),
                                                            ("cul_de_sac", True, False, 2.0), ("dense", False, True, 0.5),
                                                            ("lane", True, True, 2.0), ("dense", True, True, 2.0)])
def test_compiled_queries_are_the_numpy_passes(scene, reference, grouped, margin, monkeypatch):
    assert route._COMPILED_QUERIES
    sc = scenario_by_name(scene)
    rng = np.random.default_rng(11)
    b, n = 8, 6
    w = generate_worlds(sc, b, rng, n_uavs=n)
    known = w.obstacle_valid & (rng.random(w.obstacle_valid.shape) < 0.8)
    pad = 5  # the footprint source's padded map columns: invalid rows that hold anything
    ctr = np.concatenate((w.obstacle_ne_m, rng.uniform(-9, 9, (b, pad, 2))), axis=1)
    rad = np.concatenate((w.obstacle_radius_m, np.full((b, pad), 0.7)), axis=1)
    val = np.concatenate((known, np.zeros((b, pad), bool)), axis=1)
    cfg = RouteConfig(margin_m=margin)
    p = rng.uniform(-1.5, 1.5, (b, n, 2))
    drift = rng.uniform(-1.0, 1.0, (b, 1, 2)) * np.array([0.3, 0.9]) + np.array([1.2, 0.0])
    banks = [FieldBank(b if grouped else b * n, cfg.resolution_m) for _ in range(2)]
    stats = [{}, {}]
    k = ctr.shape[1]
    for t in range(18):
        p = p + drift + rng.uniform(-0.2, 0.2, p.shape)
        kw = dict(arena_north=sc.arena_north_m, arena_east=sc.arena_east_m, cfg=cfg,
                  groups=np.repeat(np.arange(b), n) if grouped else None,
                  versions=np.full(b, t // 6) if grouped else None,
                  reference_ne=np.broadcast_to(p.mean(1, keepdims=True), p.shape).reshape(-1, 2) if reference else None)
        args = (p.reshape(-1, 2), np.broadcast_to(w.target_ne_m[:, None], (b, n, 2)).reshape(-1, 2),
                np.broadcast_to(ctr[:, None], (b, n, k, 2)).reshape(-1, k, 2),
                np.broadcast_to(rad[:, None], (b, n, k)).reshape(-1, k), np.broadcast_to(val[:, None], (b, n, k)).reshape(-1, k))
        out = []
        for compiled, bank, st in zip((True, False), banks, stats):
            monkeypatch.setattr(route, "_COMPILED_QUERIES", compiled)
            out.append(route_targets_batched(*args, bank=bank, stats=st, **kw))
        np.testing.assert_array_equal(out[0], out[1], err_msg=f"step {t}")
    assert stats[0] == stats[1] and stats[0]["blocked"] > 0
