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
