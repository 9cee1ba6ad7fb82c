"""build_observation's compiled rows (the batched environment's path) against its numpy rows
(the flying agent's path, and the reference), bit for bit on seeded inputs."""

from __future__ import annotations

import numpy as np
import pytest

from autonomy.policy import observation
from autonomy.policy.observation import ObservationConfig, build_observation


def _inputs(rng, b: int, n: int, k: int, spread: float):
    p = rng.uniform(-spread, spread, (b, n, 2))
    v = rng.uniform(-1.2, 1.2, (b, n, 2))
    tgt = rng.uniform(-12, 12, (b, n, 2))
    tgt[0, 0] = p[0, 0]  # at the target: the 1e-6 floor
    c = rng.uniform(-6, 6, (b, n, k, 2))
    r = rng.uniform(0.3, 1.0, (b, n, k))
    val = rng.random((b, n, k)) < 0.4
    c[~val] = np.nan  # invalid rows may hold anything
    nb_valid = np.broadcast_to(~np.eye(n, dtype=bool), (b, n, n)).copy()
    nb_valid &= rng.random((b, n, n)) < 0.9
    return (p, v, np.broadcast_to(p[:, None], (b, n, n, 2)), np.broadcast_to(v[:, None], (b, n, n, 2)), nb_valid,
            tgt, c, r, val)


@pytest.mark.parametrize("b,n,k,spread", [(64, 8, 14, 3.0), (16, 64, 8, 6.0), (200, 4, 70, 2.0), (70, 1, 3, 1.0)])
@pytest.mark.parametrize("cfg", [ObservationConfig(), ObservationConfig(max_neighbours=3, max_obstacles=2,
                                                                        observation_distance_m=1.5)])
def test_compiled_rows_are_the_numpy_rows(b, n, k, spread, cfg, monkeypatch):
    assert observation._COMPILED
    rng = np.random.default_rng(b * 1000 + n)
    args = _inputs(rng, b, n, k, spread)
    sizes = rng.integers(1, 17, (b, n)).astype(np.float64)
    for swarm in (n, sizes):
        compiled = build_observation(*args, swarm, cfg)
        monkeypatch.setattr(observation, "_COMPILED_FROM", 10 ** 12)
        reference = build_observation(*args, swarm, cfg)
        monkeypatch.undo()
        assert compiled.dtype == reference.dtype == np.float32 and compiled.shape == reference.shape
        np.testing.assert_array_equal(compiled, reference)
        assert (reference[..., cfg.layout.obstacles_start + 4] > 0).any()


def test_bad_input_still_refused_on_the_compiled_path():
    rng = np.random.default_rng(0)
    args = list(_inputs(rng, 64, 8, 5, 3.0))
    args[6], args[8] = args[6].copy(), args[8].copy()
    args[8][3, 2, 0], args[6][3, 2, 0] = True, np.nan  # NaN in a valid row
    with pytest.raises(observation.ObservationError, match="obstacle_ne"):
        build_observation(*args, 8, ObservationConfig())
