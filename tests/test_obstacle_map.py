"""Obstacle map: filter against closed-form / independent oracles, gating, assignment, lifecycle."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import block_diag

from autonomy.perception.obstacle_map import (Lifecycle, ObstacleMap, ObstacleMapConfig, associate, lifecycle_dead,
                                   mahalanobis_sq, motion_model, step_lifecycle)

NO_NOISE = dict(position_random_walk_m2_s=0.0, radius_random_walk_m2_s=0.0)


def _obs(ne, r, score=0.9):
    ne = np.asarray(ne, float).reshape(-1, 2)
    return ne, np.full(len(ne), r), np.full(len(ne), score)


def test_static_target_matches_weighted_least_squares():
    # With Q = 0 and the first measurement as prior, the posterior after n measurements with
    # covariances R_k is the information-weighted mean and P = (sum R_k^-1)^-1: the closed form.
    rng = np.random.default_rng(1)
    m = ObstacleMap(ObstacleMapConfig(birth_hits=1, birth_window=1, **NO_NOISE))
    true = np.array([3.0, -1.0, 0.6])
    zs, Rs = [], []
    for k in range(20):
        A = rng.normal(size=(3, 3)) * 0.05
        R = A @ A.T + np.diag([0.01, 0.02, 0.005])
        z = rng.multivariate_normal(true, R)
        zs.append(z)
        Rs.append(R)
        m.update(_obs(z[:2], z[2]), float(k), R)
    info = sum(np.linalg.inv(R) for R in Rs)
    P_ref = np.linalg.inv(info)
    x_ref = P_ref @ sum(np.linalg.inv(R) @ z for R, z in zip(Rs, zs))
    (t,) = m.tracks()
    np.testing.assert_allclose(t.ne_m, x_ref[:2], atol=1e-9)
    assert t.radius_m == pytest.approx(x_ref[2], abs=1e-9)
    np.testing.assert_allclose(t.cov, P_ref[:2, :2], atol=1e-12)


def _kf_oracle(zs, ts, R, cfg):
    """Plain numpy Kalman filter (not filterpy), constant-velocity state (n, e, vn, ve, r)."""
    x = np.array([zs[0][0], zs[0][1], 0.0, 0.0, zs[0][2]])
    P = block_diag(R[:2, :2], np.eye(2) * cfg.initial_velocity_std_m_s ** 2, R[2:, 2:])
    H = np.zeros((3, 5))
    H[0, 0] = H[1, 1] = H[2, 4] = 1
    q = cfg.drift_accel_std_m_s2 ** 2
    for k in range(1, len(zs)):
        dt = ts[k] - ts[k - 1]
        F = np.eye(5)
        F[0, 2] = F[1, 3] = dt
        Q = np.zeros((5, 5))
        blk = q * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        Q[np.ix_([0, 2], [0, 2])] = blk
        Q[np.ix_([1, 3], [1, 3])] = blk
        Q[4, 4] = cfg.radius_random_walk_m2_s * dt
        x, P = F @ x, F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (zs[k] - H @ x)
        P = (np.eye(5) - K @ H) @ P
    return x, P


def test_drift_model_matches_numpy_kalman_filter_and_tracks_velocity():
    cfg = ObstacleMapConfig(motion_model="drift", birth_hits=1, birth_window=1, drift_accel_std_m_s2=0.05)
    rng = np.random.default_rng(2)
    R = np.diag([0.05 ** 2, 0.05 ** 2, 0.03 ** 2])
    ts = np.cumsum(rng.uniform(0.3, 0.7, 60))
    vel = np.array([0.1, -0.05])
    zs = [np.concatenate((np.array([1.0, 2.0]) + vel * t, [0.7])) + rng.normal(0, 0.05, 3) for t in ts]
    m = ObstacleMap(cfg)
    for z, t in zip(zs, ts):
        m.update(_obs(z[:2], z[2]), t, R)
    x_ref, P_ref = _kf_oracle(zs, ts, R, cfg)
    (t,) = m.tracks()
    np.testing.assert_allclose(t.ne_m, x_ref[:2], atol=1e-6)
    np.testing.assert_allclose(t.vel_ne_m_s, x_ref[2:4], atol=1e-6)
    np.testing.assert_allclose(t.cov, P_ref[:2, :2], rtol=1e-6)
    assert np.linalg.norm(t.vel_ne_m_s - vel) < 0.03


def test_motion_model_static_and_drift_shapes():
    F, Q = motion_model(ObstacleMapConfig(), 2.0)
    np.testing.assert_array_equal(F, np.eye(3))
    assert Q[0, 0] == pytest.approx(2e-4)
    F, Q = motion_model(ObstacleMapConfig(motion_model="drift"), 0.5)
    assert F[0, 2] == F[1, 3] == 0.5 and F.shape == (5, 5)
    np.testing.assert_allclose(Q, Q.T)
    assert np.all(np.linalg.eigvalsh(Q) >= -1e-15)


def test_mahalanobis_against_explicit_inverse():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(4, 5, 2))
    A = rng.normal(size=(4, 5, 2, 2))
    S = A @ np.swapaxes(A, -1, -2) + np.eye(2)
    ref = np.array([[y[i, j] @ np.linalg.inv(S[i, j]) @ y[i, j] for j in range(5)] for i in range(4)])
    np.testing.assert_allclose(mahalanobis_sq(y, S), ref, rtol=1e-10)


def test_associate_respects_gate_and_minimises_total_cost():
    d2 = np.array([[1.0, 2.0, 50.0],
                   [1.5, 40.0, 60.0]])
    pairs, lost, fresh = associate(d2, gate=9.0)
    # greedy would give track 0 -> obs 0 and leave track 1 unmatched; optimal is 0->1, 1->0
    assert sorted(map(tuple, pairs)) == [(0, 1), (1, 0)]
    assert lost.size == 0 and fresh.tolist() == [2]
    pairs, lost, fresh = associate(np.full((2, 2), 100.0), gate=9.0)
    assert pairs.size == 0 and lost.tolist() == [0, 1] and fresh.tolist() == [0, 1]
    pairs, lost, fresh = associate(np.zeros((3, 0)), gate=9.0)
    assert lost.tolist() == [0, 1, 2] and fresh.size == 0


def test_lifecycle_m_of_n_birth_and_death():
    kw = dict(birth_hits=3, birth_window=5)
    s = Lifecycle()
    for hit in (False, True):
        s = step_lifecycle(s, hit, **kw)
    assert not s.confirmed and not lifecycle_dead(s, max_misses=2, **kw)
    s = step_lifecycle(s, True, **kw)  # 3 hits in 4 frames
    assert s.confirmed
    s2 = step_lifecycle(step_lifecycle(s, False, **kw), False, **kw)
    assert lifecycle_dead(s2, max_misses=2, **kw) and not lifecycle_dead(s2, max_misses=3, **kw)
    # a tentative track that can no longer reach 3 hits in 5 frames dies
    t = Lifecycle()
    for hit in (False, False, False):
        t = step_lifecycle(t, hit, **kw)
    assert not t.confirmed and lifecycle_dead(t, max_misses=9, **kw)


def test_birth_after_m_hits_and_clutter_does_not_survive():
    m = ObstacleMap(ObstacleMapConfig(birth_hits=3, birth_window=5))
    t = 0.0
    for k in range(6):
        clutter = [[10.0 + 3 * k, 10.0]]  # a false positive in a new place each frame
        m.update(_obs([[2.0, 1.0]] + clutter, 0.6), t)
        t += 0.5
        if k == 1:
            assert m.tracks() == []  # 2 hits are not enough
    tr = m.tracks()
    assert len(tr) == 1 and np.linalg.norm(tr[0].ne_m - [2.0, 1.0]) < 1e-9
    assert tr[0].confidence == 1.0
    assert len(m.tracks(include_tentative=True)) <= 1 + 3  # clutter tracks die within N frames


def test_lost_frames_only_predict_and_misses_count_only_in_view():
    cfg = ObstacleMapConfig(birth_hits=2, birth_window=3, max_misses=2)
    m = ObstacleMap(cfg)
    for k in range(3):
        m.update(_obs([0.0, 0.0], 0.5), float(k))
    (before,) = m.tracks()
    for k in range(3, 13):
        m.predict(float(k))  # lost payloads: no evidence either way
    (after,) = m.tracks()
    assert after.id == before.id and np.all(np.diag(after.cov) > np.diag(before.cov))
    np.testing.assert_allclose(after.ne_m, before.ne_m)
    # a frame whose footprint is elsewhere does not count as a miss
    far = np.array([[30, -5], [30, 5], [20, 5], [20, -5]], float)
    for k in range(13, 20):
        m.update(_obs(np.zeros((0, 2)), 0.5), float(k), footprint_ne_m=far)
    assert len(m.tracks()) == 1
    here = np.array([[5, -5], [5, 5], [-5, 5], [-5, -5]], float)
    m.update(_obs(np.zeros((0, 2)), 0.5), 20.0, footprint_ne_m=here)
    assert len(m.tracks()) == 1
    m.update(_obs(np.zeros((0, 2)), 0.5), 21.0, footprint_ne_m=here)
    assert m.tracks() == []


def test_gate_separates_two_obstacles_and_rejects_outliers():
    m = ObstacleMap(ObstacleMapConfig(birth_hits=2, birth_window=3))
    R = np.diag([0.05 ** 2, 0.05 ** 2, 0.05 ** 2])
    for k in range(4):
        m.update(_obs([[0.0, 0.0], [0.0, 1.5]], 0.5), float(k), R)
    ids = {t.id for t in m.tracks()}
    assert len(ids) == 2
    m.update(_obs([[0.02, 1.48]], 0.5), 4.0, R)  # near the second: updates it, no new track
    assert {t.id for t in m.tracks(include_tentative=True)} == ids


def test_as_arrays_fixed_size_nearest_first():
    m = ObstacleMap(ObstacleMapConfig(birth_hits=1, birth_window=1))
    m.update(_obs([[5.0, 0.0], [1.0, 0.0], [3.0, 0.0]], 0.4), 0.0)
    c, r, v = m.as_arrays(2, reference_ne_m=[0.0, 0.0])
    np.testing.assert_allclose(c, [[1.0, 0.0], [3.0, 0.0]])
    assert v.all() and r.tolist() == [0.4, 0.4]
    c, r, v = m.as_arrays(5)
    assert v.tolist() == [True, True, True, False, False] and np.all(c[3:] == 0)


def test_config_validation_and_time_order():
    with pytest.raises(ValueError, match="motion_model"):
        ObstacleMapConfig(motion_model="wobbly")
    with pytest.raises(ValueError, match="unknown keys"):
        ObstacleMapConfig.from_dict({"gate": 3})
    with pytest.raises(ValueError, match="birth_hits"):
        ObstacleMapConfig(birth_hits=4, birth_window=3)
    m = ObstacleMap()
    m.predict(2.0)
    with pytest.raises(ValueError, match="back"):
        m.predict(1.0)
    with pytest.raises(ValueError, match="measurement_cov"):
        m.update(_obs([0.0, 0.0], 0.5), 3.0, np.eye(4))


def test_late_frame_is_folded_in_at_map_time():
    m = ObstacleMap(ObstacleMapConfig(birth_hits=1, birth_window=1, **NO_NOISE))
    m.update(_obs([1.0, 1.0], 0.5), 5.0)
    m.update(_obs([1.2, 1.0], 0.5), 4.0)  # captured earlier, arrived later
    assert m.late_frames == 1 and m.time_s == 5.0
    (t,) = m.tracks()
    np.testing.assert_allclose(t.ne_m, [1.1, 1.0])


def test_filter_is_consistent_nees_matches_chi_square():
    # Normalised estimation error squared of the position over many seeded runs: for a
    # consistent filter its mean is the state dimension (2); 300 runs put +-3 sigma at +-0.35.
    rng = np.random.default_rng(7)
    R = np.diag([0.04 ** 2, 0.06 ** 2, 0.03 ** 2])
    nees = []
    for _ in range(300):
        true = rng.uniform(-5, 5, 2)
        m = ObstacleMap(ObstacleMapConfig(birth_hits=1, birth_window=1, **NO_NOISE))
        for k in range(8):
            z = np.concatenate((true, [0.5])) + rng.multivariate_normal(np.zeros(3), R)
            m.update(_obs(z[:2], z[2]), float(k), R)
        (t,) = m.tracks()
        e = t.ne_m - true
        nees.append(e @ np.linalg.solve(t.cov, e))
    assert abs(np.mean(nees) - 2.0) < 0.35


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 10_000))
def test_associate_is_optimal_against_brute_force(t, m, seed):
    rng = np.random.default_rng(seed)
    d2 = rng.uniform(0, 20, (t, m))
    gate = 9.0
    pairs, lost, fresh = associate(d2, gate)
    assert all(d2[i, j] <= gate for i, j in pairs)
    assert len(set(pairs[:, 0])) == len(pairs) == len(set(pairs[:, 1]))
    assert sorted(set(range(t)) - set(pairs[:, 0])) == lost.tolist()

    # brute force over all partial matchings: max number of gated pairs, then min total cost
    def best(i, used):
        if i == t:
            return (0, 0.0)
        options = [best(i + 1, used)]
        for j in range(m):
            if j not in used and d2[i, j] <= gate:
                n, c = best(i + 1, used | {j})
                options.append((n + 1, c + d2[i, j]))
        return max(options, key=lambda o: (o[0], -o[1]))

    n_ref, cost_ref = best(0, frozenset())
    assert len(pairs) == n_ref
    assert d2[pairs[:, 0], pairs[:, 1]].sum() == pytest.approx(cost_ref) if len(pairs) else cost_ref == 0


@pytest.mark.parametrize("model", ["static", "drift"])
def test_predict_is_each_track_predicted_on_its_own(model):
    """``predict`` shares one motion model among tracks with the same step and skips tracks
    already at the time: bit for bit the per-track predict it replaced, jitter included (a
    time a hair before the map's, which ``predict`` accepts)."""
    import copy

    m = ObstacleMap(ObstacleMapConfig(birth_hits=1, birth_window=1, motion_model=model))
    m.update(_obs([[0.0, 0.0], [3.0, 1.0]], 0.5), 1.0)
    m.update(_obs([[0.05, 0.0]], 0.5), 1.5)  # one track at 1.5 s, one left at 1.0 s
    ref = copy.deepcopy(m)
    for t in (1.5, 1.5 - 5e-10, 2.0, 2.0, 3.25):
        m.predict(t)
        for tr in ref._tracks:  # the old loop: every track, its own model
            F, Q = motion_model(ref.config, t - tr.t_s)
            tr.kf.predict(F=F, Q=Q)
            tr.t_s = t
        for a, b in zip(m._tracks, ref._tracks):
            assert np.array_equal(a.kf.x, b.kf.x) and np.array_equal(a.kf.P, b.kf.P)
