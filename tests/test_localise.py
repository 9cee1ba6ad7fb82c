"""Localisation: round trip through the sitl camera model, footprint tests, covariance scaling."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autonomy.perception.localise import localise, measurement_cov, points_in_footprint, points_in_view
from sitl.camera import CameraModel, CameraPose, footprint_corners_ne, project_obstacles

CAM = CameraModel()


@settings(max_examples=50, deadline=None)
@given(n=st.floats(-20, 20), e=st.floats(-20, 20), h=st.floats(2.0, 12.0), yaw=st.floats(-np.pi, np.pi),
       dn=st.floats(-3, 3), de=st.floats(-3, 3), r=st.floats(0.2, 1.5))
def test_round_trip_through_camera_model(n, e, h, yaw, dn, de, r):
    pose = CameraPose(n, e, -h, yaw)
    obs = np.array([[n + dn, e + de]])
    circles = project_obstacles(CAM, pose, obs, np.array([r]))
    dets = np.concatenate((circles, [[0.8]]), axis=1)
    ne, rad, score = localise(dets, CAM, pose)
    np.testing.assert_allclose(ne, obs, atol=1e-9)
    assert rad[0] == pytest.approx(r, rel=1e-9) and score[0] == 0.8


def test_known_geometry_north_up():
    # 90 deg hfov at 5 m: 10 m footprint, 0.15625 m/px; pixel above centre is north
    pose = CameraPose(10.0, 2.0, -5.0, 0.0)
    ne, rad, _ = localise(np.array([[32.0, 0.0, 6.4, 1.0]]), CAM, pose)
    np.testing.assert_allclose(ne, [[15.0, 2.0]])
    assert rad[0] == pytest.approx(1.0)
    pose_e = CameraPose(10.0, 2.0, -5.0, np.pi / 2)  # facing east: image up is east
    ne, _, _ = localise(np.array([[32.0, 0.0, 1.0, 1.0]]), CAM, pose_e)
    np.testing.assert_allclose(ne, [[10.0, 7.0]], atol=1e-12)


def test_empty_and_bad_shapes():
    ne, r, s = localise(np.zeros((0, 4)), CAM, CameraPose(0, 0, -5))
    assert ne.shape == (0, 2) and r.shape == (0,) and s.shape == (0,)
    with pytest.raises(ValueError, match=r"\[m, 4\]"):
        localise(np.zeros((3, 2)), CAM, CameraPose(0, 0, -5))


def test_footprint_agrees_with_pixel_test_and_margin():
    rng = np.random.default_rng(0)
    pose = CameraPose(3.0, -2.0, -6.0, 0.7)
    corners = footprint_corners_ne(CAM, pose)
    pts = rng.uniform(-10, 14, (2000, 2)) + [3, -2]
    np.testing.assert_array_equal(points_in_footprint(pts, corners), points_in_view(CAM, pose, pts))
    mpp = CAM.metres_per_pixel(6.0)
    np.testing.assert_array_equal(points_in_footprint(pts, corners, margin_m=5 * mpp),
                                  points_in_view(CAM, pose, pts, margin_px=5.0))
    # winding order does not matter
    np.testing.assert_array_equal(points_in_footprint(pts, corners[::-1]), points_in_footprint(pts, corners))


def test_measurement_cov_scales_with_height():
    c5 = measurement_cov(CAM, CameraPose(0, 0, -5), centre_std_px=0.5, radius_std_px=0.4)
    c10 = measurement_cov(CAM, CameraPose(0, 0, -10), centre_std_px=0.5, radius_std_px=0.4)
    np.testing.assert_allclose(c10, 4 * c5)
    assert c5[0, 0] == pytest.approx((0.5 * 5 / 32) ** 2)
    with pytest.raises(ValueError):
        measurement_cov(CAM, CameraPose(0, 0, -5), centre_std_px=0.0, radius_std_px=0.4)
