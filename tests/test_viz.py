"""viz: recordings written, merged and verified with the rerun CLI; covariance ellipses; review errors."""

import subprocess
import sys
import uuid

import numpy as np
import pytest

from viz.rerun_log import RunLogger, covariance_ellipse
from viz.review import merge_and_verify


def test_covariance_ellipse_matches_the_covariance():
    cov = np.array([[0.09, 0.03], [0.03, 0.04]])
    pts = covariance_ellipse(np.array([1.0, 2.0]), cov, sigma=1.0, n=400)[:-1] - [1.0, 2.0]
    # points of the 1-sigma ellipse satisfy x^T P^-1 x = 1
    q = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)
    np.testing.assert_allclose(q, 1.0, atol=1e-9)


def test_two_processes_merge_into_one_verified_recording(tmp_path):
    rec = str(uuid.uuid4())
    (tmp_path / "rrd").mkdir()
    for name in ("launcher", "agent1"):
        log = RunLogger(recording_id=rec, process=name, path=tmp_path / "rrd" / f"{name}.rrd", n_uavs=4)
        for k in range(20):
            log.time(0.1 * k)
            log.vehicles(np.random.default_rng(k).normal(size=(4, 3)))
            log.scalars("summary", {"formation_error_m": 0.1 * k, "nan_is_skipped": float("nan")})
        log.decoded(1, np.zeros((64, 64, 3), np.uint8), np.array([[10.0, 12.0, 3.0, 0.9]]))
        log.obstacle_map(1, ne_m=np.array([[5.0, 0.0]]), radius_m=np.array([0.6]), cov_ne=np.eye(2)[None] * 0.01,
                         track_ids=[7], altitude_m=5.0, confidence=np.array([0.8]))
        log.obstacle_map(1, ne_m=np.zeros((0, 2)), radius_m=np.zeros(0), cov_ne=np.zeros((0, 2, 2)), track_ids=[],
                         altitude_m=5.0, confidence=np.zeros(0))
        log.close()
    r = merge_and_verify(tmp_path)
    assert r["verified"], r
    assert (tmp_path / "run.rrd").stat().st_size > (tmp_path / "rrd" / "agent1.rrd").stat().st_size


def test_review_refuses_a_folder_that_is_not_a_run(tmp_path):
    r = subprocess.run([sys.executable, "-m", "viz.review", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "not a run folder" in r.stderr


def test_merge_reports_missing_recordings(tmp_path):
    (tmp_path / "rrd").mkdir()
    r = merge_and_verify(tmp_path)
    assert not r["verified"] and r["error"] == "no recordings"
