"""Compiled kernels of the environment's step against their numpy references, on seeded
inputs: sitl's collision check and the formation geometry's nearest-template reductions."""

from __future__ import annotations

import numpy as np
import pytest

from sitl import dynamics
from sitl.dynamics import detect_collisions, detect_collisions_reference
from sitl.world import generate_worlds, scenario_by_name


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("b, n", [(64, 16), (8, 64), (300, 8)])
def test_compiled_collisions_are_the_reference(b, n, dim):
    assert b * n * n >= dynamics._COMPILED_MIN_PAIRS  # the compiled path runs
    world = generate_worlds(scenario_by_name("dense"), b, np.random.default_rng(0), n_uavs=n)
    rng = np.random.default_rng(b + n + dim)
    lo = np.array([world.config.arena_north_m[0], world.config.arena_east_m[0]]) - 2.0
    hi = np.array([world.config.arena_north_m[1], world.config.arena_east_m[1]]) + 2.0
    pos = rng.uniform(lo, hi, (b, n, 2))
    pos[:, 1::3] = pos[:, ::3][:, : pos[:, 1::3].shape[1]] + rng.normal(0, 0.1, (b, pos[:, 1::3].shape[1], 2))  # near pairs
    if dim == 3:
        pos = np.concatenate((pos, rng.uniform(-6, -4, (b, n, 1))), axis=-1)
    pos[3, 2] = np.nan  # a NaN vehicle: numpy's min lets it through, so must the loop
    active = rng.random((b, n)) < 0.85
    for act in (None, active):
        for kw in ({}, dict(safety_distance_m=0.5, body_radius_m=0.3)):
            got = detect_collisions(pos, world, active=act, **kw)
            ref = detect_collisions_reference(pos, world, active=act, **kw)
            for name in ("obstacle", "uav", "bounds"):
                np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
            np.testing.assert_array_equal(got.min_separation_m, ref.min_separation_m)
            assert got.obstacle.any() and got.uav.any() and got.bounds.any()


@pytest.mark.parametrize("lead, n", [((128,), 64), ((4, 300), 8), ((), 160)])
def test_compiled_nearest_template_is_the_reference(lead, n):
    from autonomy.policy import formation_geometry as fg

    rng = np.random.default_rng(n)
    p = rng.uniform(-5, 5, lead + (n, 2))
    t = fg.template_ne_m(n, 0.8)
    anchored = t + rng.uniform(-5, 5, lead + (1, 2))  # a template laid on each world's target
    p.reshape(-1, n, 2)[0, 1] = np.nan  # a NaN wins in numpy's min: so in the loop
    for tt in (t, anchored):
        got, ref = fg._nearest_template(p, tt), fg._nearest_template_reference(p, tt)
        for a, b in zip(got, ref):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    assert int(np.prod(lead)) * n * n >= fg._COMPILED_MIN_PAIRS  # the compiled path ran
