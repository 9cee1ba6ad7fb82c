"""The batched obstacle maps against the flying agent's ObstacleMap (filterpy), world by world:
the same tracks (ids, births, deaths, confirmation, confidence) after every frame, states and
covariances within 1e-9, on seeded worlds with lost, late and cluttered frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from autonomy.perception import obstacle_map_batched as omb
from autonomy.perception.obstacle_map import ObstacleMap, ObstacleMapConfig
from autonomy.perception.obstacle_map_batched import BatchedObstacleMaps

TOL = 1e-9


def _footprint(c, h):
    return np.array([[c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h], [c[0] - h, c[1] - h]])


def _assert_same(ref: ObstacleMap, bat: BatchedObstacleMaps, w: int, what: str) -> None:
    a, b = ref.tracks(include_tentative=True), bat.tracks(w, include_tentative=True)
    assert [t.id for t in a] == [t.id for t in b], what
    assert [t.confirmed for t in a] == [t.confirmed for t in b], what
    assert ref.time_s == bat.time_s(w), what
    for s, t in zip(a, b):
        assert s.confidence == t.confidence, what
        np.testing.assert_allclose(t.ne_m, s.ne_m, rtol=0, atol=TOL, err_msg=what)
        assert abs(t.radius_m - s.radius_m) <= TOL, what
        np.testing.assert_allclose(t.cov, s.cov, rtol=0, atol=TOL, err_msg=what)
        if s.vel_ne_m_s is not None:
            np.testing.assert_allclose(t.vel_ne_m_s, s.vel_ne_m_s, rtol=0, atol=TOL, err_msg=what)
    # the whole state, not only the snapshot's 2x2
    for i, tr in enumerate(ref._tracks):
        np.testing.assert_allclose(bat.x[w, i], tr.kf.x[:, 0], rtol=0, atol=TOL, err_msg=what)
        np.testing.assert_allclose(bat.P[w, i], tr.kf.P, rtol=0, atol=TOL, err_msg=what)
    assert ref.late_frames == bat.late_frames[w], what


CONFIGS = {
    "static": ObstacleMapConfig(),
    "drift": ObstacleMapConfig(motion_model="drift"),
    "small_full": ObstacleMapConfig(max_tracks=3, birth_hits=2, birth_window=4, max_misses=2),
    "birth_on_first_hit": ObstacleMapConfig(birth_hits=1, birth_window=1, min_score=0.3),
}


@pytest.mark.parametrize("compiled", [True, False] if omb.COMPILED else [False])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_batched_maps_are_the_per_world_maps(name, compiled):
    cfg = CONFIGS[name]
    rng = np.random.default_rng(11)
    b, k, half = 7, 12, 5.0
    ctr = rng.uniform(-12, 12, (b, k, 2))
    rad = rng.uniform(0.45, 0.9, (b, k))
    vel = rng.normal(0, 0.05, (b, k, 2)) if cfg.motion_model == "drift" else np.zeros((b, k, 2))
    refs = [ObstacleMap(cfg) for _ in range(b)]
    bat = BatchedObstacleMaps(b, cfg, compiled=compiled)
    leader = rng.uniform(-4, 4, (b, 2))
    t = np.zeros(b)
    events = {"births": 0, "deaths": 0, "lost": 0, "late": 0}
    for step in range(70 if compiled else 25):
        worlds, times, obs, fps = [], [], [], []
        Rs = []
        for w in rng.permutation(b)[: rng.integers(1, b + 1)]:
            t[w] += 0.5
            leader[w] += rng.uniform(-1.0, 1.0, 2)
            truth = ctr[w] + vel[w] * t[w]
            inside = (np.abs(truth - leader[w]) <= half).all(1) & (rng.random(k) < 0.85)
            m = int(inside.sum())
            ne = truth[inside] + 0.08 * rng.standard_normal((m, 2))
            rr = rad[w, inside] + 0.05 * rng.standard_normal(m)
            nfp = rng.poisson(0.6)
            ne = np.concatenate((ne, leader[w] + rng.uniform(-half, half, (nfp, 2))))
            rr = np.concatenate((rr, rng.uniform(0.45, 0.9, nfp)))
            score = rng.uniform(0.2, 1.0, len(rr))
            frame_t = t[w] - (0.7 if rng.random() < 0.08 else 0.0)  # now and then a late frame
            A = rng.normal(size=(3, 3)) * 0.03
            R = A @ A.T + np.diag([0.006, 0.006, 0.003])
            worlds.append(int(w))
            times.append(frame_t)
            Rs.append(R)
            fps.append(_footprint(leader[w], half))
            lost = rng.random() < 0.15
            obs.append(None if lost else (ne, rr, score))
        for w, tf, o, R, fp in zip(worlds, times, obs, Rs, fps):
            ref = refs[w]
            before = {tr.id for tr in ref._tracks}
            if o is None:
                ref.predict(max(tf, ref.time_s or 0.0))
                events["lost"] += 1
            else:
                events["late"] += ref.time_s is not None and tf < ref.time_s
                ref.update(o, tf, R, footprint_ne_m=fp)
            after = {tr.id for tr in ref._tracks}
            events["births"] += len(after - before)
            events["deaths"] += len(before - after)
        # lost frames go through the batch at the map's time or later, as FootprintMaps sends them
        send_t = [max(tf, bat.time_s(w) or 0.0) if o is None else tf for w, tf, o in zip(worlds, times, obs)]
        bat.fold(worlds, send_t, obs, np.stack(Rs), np.stack(fps))
        for w in range(b):
            _assert_same(refs[w], bat, w, f"{name}: step {step}, world {w}")
    assert events["births"] > 20 and events["deaths"] > 5 and events["lost"] > 0 and events["late"] > 0, events
    ck, rk, vk = np.zeros((b, 8, 2)), np.zeros((b, 8)), np.zeros((b, 8), bool)
    bat.write_arrays(np.arange(b), ck, rk, vk)
    for w in range(b):
        c0, r0, v0 = refs[w].as_arrays(8)
        np.testing.assert_array_equal(vk[w], v0)
        np.testing.assert_allclose(ck[w], c0, rtol=0, atol=TOL)
        np.testing.assert_allclose(rk[w], r0, rtol=0, atol=TOL)


def test_reset_gives_a_fresh_map():
    bat = BatchedObstacleMaps(2, ObstacleMapConfig(birth_hits=1, birth_window=1))
    obs = (np.array([[1.0, 2.0]]), np.array([0.5]), np.array([1.0]))
    bat.fold([0, 1], [1.0, 1.0], [obs, obs], np.eye(3) * 0.01)
    bat.reset([0])
    assert bat.tracks(0) == [] and bat.time_s(0) is None and len(bat.tracks(1)) == 1
    bat.fold([0], [0.5], [obs], np.eye(3) * 0.01)
    assert [t.id for t in bat.tracks(0)] == [1] and bat.time_s(0) == 0.5


@pytest.mark.parametrize("compiled", [True, False] if omb.COMPILED else [False])
def test_assignment_is_scipys_on_gated_costs(compiled):
    if compiled:
        omb.compile_kernels()
    rng = np.random.default_rng(5)
    for _ in range(300):
        t, m = rng.integers(1, 8, 2)
        d2 = rng.exponential(8.0, (t, m))
        cost = np.where(d2 <= 13.8, d2, omb._FORBIDDEN)
        a = cost if t <= m else np.ascontiguousarray(cost.T)
        row_of_col = np.empty(a.shape[1], np.int64)
        omb._assign(a, a.shape[0], a.shape[1], row_of_col)
        ours = {(int(r), j) if t <= m else (j, int(r)) for j, r in enumerate(row_of_col) if r >= 0}
        rows, cols = linear_sum_assignment(cost)
        assert len(ours) == min(t, m)
        # the pairs within the gate (which of the forbidden ones fill the rest is a tie)
        assert {p for p in ours if cost[p] <= 13.8} == {p for p in zip(rows.tolist(), cols.tolist()) if cost[p] <= 13.8}
