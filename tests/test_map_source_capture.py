"""FootprintMaps.capture visits only the worlds with a capture or a delivery due and folds their
frames into the batched maps in one pass: against the loop over every world and its own
ObstacleMap that it replaced (frozen below), the same maps (discs within 1e-9), versions, route
versions and random draws, step by step, with resets and frozen worlds."""

from __future__ import annotations

import numpy as np
import pytest

from autonomy.perception.obstacle_map import ObstacleMap
from autonomy.policy.map_source import FootprintMaps, perception_rates
from sitl.world import generate_worlds, scenario_by_name


def _frozen_capture(self, steps, leader_ne, ctr, rad, valid, active=None):
    r = self.rates
    R = np.diag([r.position_std_m ** 2, r.position_std_m ** 2, r.radius_std_m ** 2]) + np.eye(3) * 1e-6
    for w in range(self.b):
        if active is not None and not active[w]:
            continue
        s = int(steps[w])
        if s % self.period == 0:
            c = leader_ne[w]
            inside = valid[w] & (np.abs(ctr[w, :, 0] - c[0]) <= self.half) & (np.abs(ctr[w, :, 1] - c[1]) <= self.half)
            self.covered[w] |= inside
            self.frames += 1
            if self.rng.random() < r.image_loss:
                self.lost_frames += 1
                self._pending[w].append((s + self.latency, None, c.copy(), s * self.dt))
            else:
                det = inside & (self.rng.random(self.k_true) < r.recall)
                m = int(det.sum())
                ne = ctr[w, det] + r.position_std_m * self.rng.standard_normal((m, 2))
                rr = np.maximum(rad[w, det] + r.radius_std_m * self.rng.standard_normal(m), 0.05)
                nfp = int(self.rng.poisson(r.false_positives_per_image))
                if nfp:
                    fp = c + self.rng.uniform(-self.half, self.half, (nfp, 2))
                    ne = np.concatenate((ne, fp))
                    rr = np.concatenate((rr, self.rng.uniform(*self.radius_range, nfp)))
                self._pending[w].append((s + self.latency, (ne, rr, np.ones(len(rr))), c.copy(), s * self.dt))
        while self._pending[w] and self._pending[w][0][0] <= s:
            _, obs, c, t_cap = self._pending[w].pop(0)
            mp = self.ref_maps[w]
            t = max(t_cap, mp.time_s or 0.0)
            if obs is None:
                mp.predict(t)
            else:
                mp.update(obs, t, R, footprint_ne_m=self._corners(c))
                self.last_delivery[w] = s
            self._ctr[w], self._rad[w], self._val[w] = mp.as_arrays(self.k_max)
            self.version[w] += 1
            self._note_route_change(w)


@pytest.mark.parametrize("latency_s", [0.2, 1.3])  # 1.3 s: frames of three captures in flight at once
def test_capture_of_the_due_worlds_is_the_loop_over_every_world(latency_s):
    sc = scenario_by_name("dense")
    b = 12
    w = generate_worlds(sc, b, np.random.default_rng(0), n_uavs=8)
    kw = dict(half_width_m=5.0, dt_s=0.1, radius_range_m=sc.obstacle_radius_m, latency_s=latency_s)
    rates = perception_rates("digital", "rayleigh", 10.0)  # a third of the images lost
    new = FootprintMaps(b, w.obstacle_ne_m.shape[1], rates, np.random.default_rng(3), **kw)
    old = FootprintMaps(b, w.obstacle_ne_m.shape[1], rates, np.random.default_rng(3), **kw)
    old.ref_maps = [ObstacleMap(old.map_config) for _ in range(b)]
    rng = np.random.default_rng(4)
    steps = rng.integers(0, 3, b)  # worlds out of phase
    leader = np.zeros((b, 2))
    for t in range(60):
        active = rng.random(b) < 0.9
        steps = steps + active * rng.integers(1, 9, b)  # clocks that jump: several frames due at once
        leader = leader + rng.uniform(-0.2, 0.5, (b, 2)) * np.array([1.0, 0.3])
        new.capture(steps, leader, w.obstacle_ne_m, w.obstacle_radius_m, w.obstacle_valid, active=active)
        _frozen_capture(old, steps, leader, w.obstacle_ne_m, w.obstacle_radius_m, w.obstacle_valid, active=active)
        ca, ra, va = new.arrays()
        cb, rb, vb = old.arrays()
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_allclose(ca, cb, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-9)
        for name in ("version", "route_version", "covered", "last_delivery"):
            np.testing.assert_array_equal(getattr(new, name), getattr(old, name))
        assert (new.frames, new.lost_frames) == (old.frames, old.lost_frames)
        if t % 17 == 16:
            idx = rng.choice(b, 3, replace=False)
            new.reset(idx), old.reset(idx)
            for i in idx:
                old.ref_maps[i] = ObstacleMap(old.map_config)
            steps[idx] = 0
    assert new.frames > 100 and new.lost_frames > 0 and new._val.any()
    assert new.rng.random() == old.rng.random()


@pytest.mark.parametrize("image_loss, fp_rate", [(0.0, 0.4), (0.3, 2.5), (0.0, 12.0)])
def test_compiled_detection_draws_are_the_plain_ones(image_loss, fp_rate):
    from autonomy.policy import map_source as ms

    rng = np.random.default_rng(7)
    c_n, k = 40, 9
    inside = rng.random((c_n, k)) < 0.6
    ctr, rad = rng.uniform(-10, 10, (c_n, k, 2)), rng.uniform(0.0, 0.9, (c_n, k))  # some radii clip at 0.05
    centre = rng.uniform(-10, 10, (c_n, 2))
    args = (inside, ctr, rad, image_loss, 0.8, 0.1, 0.3, fp_rate, 5.0, centre, 0.45, 0.9)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    got = ms._draw(a, *args)
    ref = ms._draw_detections(b, *args)
    for x, y in zip(got, ref):
        np.testing.assert_array_equal(x, y)
    assert a.random() == b.random()  # the stream advanced alike
    assert len(got[0]) > 0 and (got[0][:, 2] == 0.05).any()
