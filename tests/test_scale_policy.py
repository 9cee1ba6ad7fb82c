"""Issue 13: the episode time limit of swarms beyond 16 UAVs, and policy-eval beyond a policy's
trained swarm sizes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autonomy.policy.env_config import EnvConfig, EnvConfigError
from autonomy.policy.formation_env import FormationEnv


@pytest.mark.parametrize("n, ref, limit", [(8, 16, 400), (16, 16, 400), (32, 16, 566), (64, 16, 800), (64, 0, 400)])
def test_time_limit_grows_as_sqrt_n_beyond_the_reference_size(n, ref, limit):
    env = FormationEnv(EnvConfig(n_uavs=n, batch_size=2, scenario="empty", size_time_ref_n=ref),
                       np.random.default_rng(0))
    env.reset()
    assert (env.max_steps_w == limit).all()


def test_route_scale_and_size_scale_multiply():
    small = FormationEnv(EnvConfig(n_uavs=16, batch_size=4, scenario="wall"), np.random.default_rng(3))
    big = FormationEnv(EnvConfig(n_uavs=64, batch_size=4, scenario="wall"), np.random.default_rng(3))
    small.reset(), big.reset()
    assert (small.max_steps_w >= 400).all() and (small.max_steps_w > 400).any()  # the wall forces detours
    assert (big.max_steps_w >= 800).all() and (big.max_steps_w > 800).any()      # and x 2 at N = 64


def test_negative_reference_size_is_refused():
    with pytest.raises(EnvConfigError, match="size_time_ref_n"):
        EnvConfig(size_time_ref_n=-1)


def test_policy_eval_flies_beyond_the_trained_range_only_when_asked(tmp_path):
    base = [sys.executable, "-m", "autonomy.policy.evaluate", "models/policy_decaf.pt", "--scenes", "empty",
            "--n-uavs", "20", "--episodes", "2"]
    r = subprocess.run(base, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "outside the trained range" in r.stderr, r.stderr
    r = subprocess.run(base + ["--beyond-trained-range", "--out", str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "policy_eval.json").read_text())
    assert len(rows) == 1 and rows[0]["n_uavs"] == 20 and "beyond trained N 4..16" in rows[0]["label"]
