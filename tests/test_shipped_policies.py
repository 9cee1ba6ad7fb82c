"""The shipped stage (c) policies load through the verified weights format and still reach
the success floor their manifests record on the fixed seeded set."""

from pathlib import Path

import numpy as np
import pytest

import json

from autonomy.policy.evaluate import GAIN_SET, QUALITY_SET, measure_gain, quality_check
from autonomy.policy.model import FormationPolicy

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = {"policy_semanticbc.pt": "footprint", "policy_decaf.pt": "local"}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_policy_meets_manifest_floor(name):
    pol = FormationPolicy.load(MODELS / name)
    man = pol.manifest
    assert man["config"]["obstacle_source"] == SHIPPED[name]
    assert (MODELS / name).stat().st_size < 1_000_000
    q = man["metrics"]["quality_check"]
    assert q["set"] == QUALITY_SET
    res = quality_check(pol)
    assert res["success_rate"] >= q["success_floor"], (res, q)
    assert res["collision_rate"] <= q["collision_ceiling"], (res, q)
    # the set is seeded and the actions deterministic: the file must still fly as measured
    # when it was made (two episodes of slack for float differences between machines), which
    # catches any change to the environment, observation or loader that alters its behaviour
    assert abs(res["success_rate"] - q["success_rate"]) <= 2 / QUALITY_SET["episodes"], (res, q)
    assert abs(res["collision_rate"] - q["collision_rate"]) <= 2 / QUALITY_SET["episodes"], (res, q)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_policy_parts_add_up(name):
    pol = FormationPolicy.load(MODELS / name)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.2, 0.2, (5, pol.cfg.layout.obs_dim)).astype(np.float32)
    obs[:, 5] = 8 / 16
    f, a = pol.act_parts(obs)
    full = f + a
    if pol.cfg.action == "velocity":
        # the parts are a desired velocity (m/s): clipped to the speed limit, then tracked by the
        # airframe's one-step velocity loop from the own velocity in obs, then the 2 m/s^2 limit
        vmax = pol.cfg.observation.max_speed_m_s
        v_des = full * np.minimum(1.0, vmax / np.linalg.norm(full, axis=1, keepdims=True))
        v = obs[:, 0:2] * vmax
        gain = (1 - np.exp(-pol.cfg.dt_s / pol.cfg.tau_s)) / pol.cfg.dt_s
        full = (v_des - v) * gain + pol.cfg.drag_per_s * v
    scale = np.minimum(1.0, 2.0 / np.linalg.norm(full, axis=1, keepdims=True))
    np.testing.assert_allclose(pol.act(obs), full * scale, atol=1e-5)


def test_shipped_pair_reproduces_its_recorded_gain_on_the_wall_scene():
    """The reason the leader broadcasts: on the wall scene (one gap at a random offset, beyond
    local sensing) SemanticBC-DecAF, with the leader-footprint map through measured perception,
    succeeds more often than DecAF with local sensing. The recorded figures (models/policy_gain.json)
    must be reproduced on the same seeded worlds, and the gain must be at least 10 points."""
    rec = json.loads((MODELS / "policy_gain.json").read_text())
    assert rec["set"] == GAIN_SET
    sem = FormationPolicy.load(MODELS / "policy_semanticbc.pt")
    dec = FormationPolicy.load(MODELS / "policy_decaf.pt")
    got = measure_gain(sem, dec, **GAIN_SET)
    slack = 2 / GAIN_SET["episodes"]
    assert abs(got["informed_success"] - rec["informed_success"]) <= slack, (got, rec)
    assert abs(got["baseline_success"] - rec["baseline_success"]) <= slack, (got, rec)
    assert got["gain"] >= 0.10, got


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_policy_flies_at_a_target_in_any_direction(name):
    """A UAV alone (no neighbour, no obstacle in view), told to fly to a far target, settles on
    the target's bearing whatever it is, from a start flying the opposite way. Every training
    mission flies north: the session 3 networks ('ned' frame) settled 26-63 degrees off a target
    to the east, south-east or west, and a UAV told to fly back out of a cul-de-sac circled."""
    pol = FormationPolicy.load(MODELS / name)
    assert pol.cfg.frame == "route"
    dim, dt, drag = pol.cfg.layout.obs_dim, pol.cfg.dt_s, pol.cfg.drag_per_s
    vmax = pol.cfg.observation.max_speed_m_s
    for n in (4, 8, 16):
        for bearing in np.radians(np.arange(0, 360, 45)):
            t = np.array([np.cos(bearing), np.sin(bearing)])
            obs = np.zeros((1, dim), np.float32)
            obs[0, 2:4], obs[0, 4], obs[0, 5] = t, 1.0, n / pol.cfg.observation.n_uavs_scale
            v = -0.8 * t
            for _ in range(300):  # 30 s; the airframe's first-order velocity response with drag
                obs[0, 0:2] = v / vmax
                v = v + (pol.act(obs)[0] - drag * v) * dt
            err = np.degrees(np.arccos(np.clip(v @ t / np.linalg.norm(v), -1, 1)))
            assert err < 10 and np.linalg.norm(v) > 0.8 * vmax, (n, np.degrees(bearing), err, v)


SEPARATION_SET = {"scenario": "dense", "n_uavs": 16, "episodes": 48, "seed": 515151}
"""Not policy-eval's test seeds (7 + 1000 N + offset) nor the validation seeds the gain was picked on (400 000 + 1000 N)."""


def test_shipped_semanticbc_separation_layer_keeps_dense_collisions_rare():
    """Session 7: the shipped SemanticBC-DecAF flies with its action's separation layer on
    (manifest gain 2 /s). On a dense seeded set at N = 16 it must keep collision episodes within
    2 of 48 and at most what the same networks have with the layer off."""
    from autonomy.policy.evaluate import evaluate

    pol = FormationPolicy.load(MODELS / "policy_semanticbc.pt")
    assert pol.cfg.separation_gain_per_s > 0
    on = evaluate(pol, **SEPARATION_SET)
    off = evaluate(pol.with_separation(0.0), **SEPARATION_SET)
    assert on["_n_collision"] <= 2, on
    assert on["_n_collision"] <= off["_n_collision"], (on["_n_collision"], off["_n_collision"])
    assert on["success_rate"] >= 0.9, on
