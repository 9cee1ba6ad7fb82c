"""The observation function: layout, ordering, range, batching = single UAV, bad input."""

import numpy as np
import pytest

from autonomy.policy.observation import ObservationConfig, ObservationError, build_observation

CFG = ObservationConfig()
LAY = CFG.layout


def _one(own=(0.0, 0.0), vel=(0.5, 0.0), nbs=((1.0, 0.0), (0.0, 2.0), (5.0, 5.0)), target=(10.0, 0.0),
         obs=((3.0, 0.0), (0.0, -1.5)), rad=(0.5, 0.4), n=4):
    nb = np.array(nbs, float)
    ob = np.array(obs, float).reshape(-1, 2)
    return build_observation(np.array(own), np.array(vel), nb, np.zeros_like(nb), np.ones(len(nb), bool),
                             np.array(target), ob, np.array(rad, float), np.ones(len(ob), bool), n, CFG)


def test_layout_and_values():
    o = _one()
    assert o.shape == (CFG.obs_dim,) and o.dtype == np.float32
    assert o[0] == pytest.approx(0.5) and o[1] == 0.0            # own velocity / 1 m/s
    assert o[2:4] == pytest.approx([1.0, 0.0])                   # target direction
    assert o[4] == pytest.approx(1.0)                            # 10 m saturates at the 6 m clip
    assert o[5] == pytest.approx(4 / 16)
    s = LAY.neighbours_start
    rows = o[s:s + LAY.max_neighbours * 5].reshape(-1, 5)
    # nearest first; (5, 5) is beyond the 3 m observation distance: absent
    assert rows[0] == pytest.approx([1 / 3, 0, -0.25, 0, 1])
    assert rows[1] == pytest.approx([0, 2 / 3, -0.25, 0, 1])
    assert not rows[2:].any()
    k = LAY.obstacles_start
    orows = o[k:].reshape(-1, 5)
    # surfaces: (0,-1.5) r 0.4 -> 1.1 m; (3,0) r 0.5 -> 2.5 m
    assert orows[0] == pytest.approx([0, -1, 1.1 / 4, 0.4, 1])
    assert orows[1] == pytest.approx([1, 0, 2.5 / 4, 0.5, 1])
    assert not orows[2:].any()
    assert np.all(np.abs(o) <= 1.0)


def test_batched_equals_single():
    rng = np.random.default_rng(0)
    b, n, k = 3, 5, 7
    pos = rng.uniform(-3, 3, (b, n, 2))
    vel = rng.uniform(-1, 1, (b, n, 2))
    tgt = rng.uniform(-10, 10, (b, 2))
    oc = rng.uniform(-5, 5, (b, k, 2))
    orad = rng.uniform(0.3, 0.9, (b, k))
    ov = rng.random((b, k)) > 0.3
    not_self = ~np.eye(n, dtype=bool)
    batched = build_observation(pos, vel, np.broadcast_to(pos[:, None], (b, n, n, 2)),
                                np.broadcast_to(vel[:, None], (b, n, n, 2)), np.broadcast_to(not_self, (b, n, n)),
                                np.broadcast_to(tgt[:, None], (b, n, 2)), np.broadcast_to(oc[:, None], (b, n, k, 2)),
                                np.broadcast_to(orad[:, None], (b, n, k)), np.broadcast_to(ov[:, None], (b, n, k)), n, CFG)
    for w in range(b):
        for i in range(n):
            others = [j for j in range(n) if j != i]
            single = build_observation(pos[w, i], vel[w, i], pos[w, others], vel[w, others], np.ones(n - 1, bool),
                                       tgt[w], oc[w], orad[w], ov[w], n, CFG)
            np.testing.assert_allclose(batched[w, i], single, atol=1e-6)


def test_invalid_rows_may_hold_nan_but_valid_rows_may_not():
    nb = np.array([[1.0, 0.0], [np.nan, np.nan]])
    ok = build_observation(np.zeros(2), np.zeros(2), nb, np.zeros((2, 2)), np.array([True, False]), np.ones(2),
                           np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 4, CFG)
    assert np.isfinite(ok).all()
    with pytest.raises(ObservationError, match="neighbour_pos_ne holds NaN"):
        build_observation(np.zeros(2), np.zeros(2), nb, np.zeros((2, 2)), np.array([True, True]), np.ones(2),
                          np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 4, CFG)
    with pytest.raises(ObservationError, match="own_vel_ne holds NaN"):
        build_observation(np.zeros(2), np.array([np.nan, 0]), nb[:1], np.zeros((1, 2)), np.ones(1, bool),
                          np.ones(2), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 4, CFG)


def test_bad_shapes_and_config():
    with pytest.raises(ObservationError, match="target_ne"):
        build_observation(np.zeros(2), np.zeros(2), np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1, bool),
                          np.zeros(3), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 4, CFG)
    with pytest.raises(ObservationError, match="n_uavs"):
        _one(n=0)
    with pytest.raises(ObservationError, match="max_neighbours"):
        ObservationConfig(max_neighbours=-1)
    with pytest.raises(ObservationError, match="unknown"):
        ObservationConfig.from_dict({"observation_distance": 3.0})
