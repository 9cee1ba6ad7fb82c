"""Pure parts of the flying system: local sensing, mission logic, camera frames over MAVLink."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from autonomy.agent import AgentConfig, MavlinkCamera
from autonomy.launcher import LaunchConfig, Mission
from autonomy.sensing import discs_from_ranges, ranges_from_obstacle_distance
from sitl.camera import CameraModel, CameraPose, png_with_pose, render_camera
from sitl.server import PROXIMITY_SECTOR_DEG, PROXIMITY_SECTORS, SimServer, proximity_ranges
from sitl.vehicle import MavVehicle, VehicleConfig
from sitl.dynamics import Airframe


def test_proximity_ray_cast_against_geometry():
    r = proximity_ranges(np.array([[0.0, 0.0]]), np.array([[2.0, 0.0]]), np.array([0.5]), 3.0)[0]
    assert r[0] == pytest.approx(1.5)
    # sector k points k*5 deg clockwise from north: the east-pointing sector 18 sees nothing
    assert np.isinf(r[18])
    # tangent angle asin(0.5/2) = 14.5 deg: sectors 0..2 and 70..71 hit, sector 3 (15 deg) misses
    assert np.isfinite(r[[0, 1, 2, 70, 71]]).all() and np.isinf(r[[3, 69]]).all()
    inside = proximity_ranges(np.array([[2.0, 0.1]]), np.array([[2.0, 0.0]]), np.array([0.5]), 3.0)[0]
    assert (inside == 0).all()


def test_discs_recovered_from_proximity_ranges():
    rng = np.random.default_rng(0)
    bearing = np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG)
    errors = []
    for _ in range(100):
        pos = rng.uniform(-1, 1, 2)
        ang = rng.uniform(0, 2 * np.pi)
        rad = rng.uniform(0.45, 0.9)
        dist = rng.uniform(0.3, 1.3) + rad  # surface within the 1.5 m sensing radius
        centre = pos + dist * np.array([np.cos(ang), np.sin(ang)])
        r = proximity_ranges(pos[None], centre[None], np.array([rad]), 3.0)[0]
        ne, rr = discs_from_ranges(pos, bearing, r, sensing_radius_m=1.5)
        assert len(ne) == 1
        errors.append(np.linalg.norm(ne[0] - centre))
        assert abs(rr[0] - rad) < 0.2
    assert np.mean(errors) < 0.08 and np.max(errors) < 0.4


def test_far_obstacles_are_outside_local_sensing():
    bearing = np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG)
    r = proximity_ranges(np.zeros((1, 2)), np.array([[2.9, 0.0]]), np.array([0.6]), 3.0)[0]
    ne, _ = discs_from_ranges(np.zeros(2), bearing, r, sensing_radius_m=1.5)
    assert len(ne) == 0


def test_obstacle_distance_fields_decode():
    b, rng = ranges_from_obstacle_distance([150, 301, 65535, 0], increment_deg=5, angle_offset_deg=0,
                                           max_distance_cm=300)
    assert rng[0] == 1.5 and np.isinf(rng[1]) and np.isinf(rng[2]) and rng[3] == 0
    assert b[1] == pytest.approx(np.deg2rad(5))


def test_mission_success_needs_target_and_formation():
    m = Mission(np.array([10.0, 0.0]), 0.8, 1.0, 0.5, 4, 5.0)
    square = np.array([[0.4, 0.4], [0.4, -0.4], [-0.4, 0.4], [-0.4, -0.4]])
    alt = np.full((4, 1), -5.0)
    m.feed({"t_s": 1.0, "pos_ned_m": np.hstack((square, alt)).tolist(), "contacts": []})
    assert m.started_s == 1.0 and m.success_s is None
    line = np.array([[10.0, -1.2], [10.0, -0.4], [10.0, 0.4], [10.0, 1.2]])  # at the target, wrong shape
    m.feed({"t_s": 2.0, "pos_ned_m": np.hstack((line, alt)).tolist(), "contacts": [2]})
    assert m.success_s is None and m.collisions == [{"t_s": 2.0, "uav": 2}]
    m.feed({"t_s": 3.0, "pos_ned_m": np.hstack((square + [10.0, 0.0], alt)).tolist(), "contacts": []})
    assert m.success_s == 3.0
    assert m.min_separation_m == pytest.approx(0.8)


def test_mission_waits_until_everyone_is_airborne():
    m = Mission(np.array([10.0, 0.0]), 0.8, 1.0, 0.5, 2, 5.0)
    m.feed({"t_s": 0.5, "pos_ned_m": [[0, 0, -5], [0, 1, -3.0]], "contacts": []})  # one still climbing
    assert m.started_s is None and not m.formation_error_m


def test_mavlink_camera_reassembles_sim_frames_and_pose():
    v = MavVehicle(VehicleConfig(sysid=1), Airframe(), np.zeros(3), start_wall_s=0.0, unix_epoch_s=0.0)
    cam = CameraModel()
    pose = CameraPose(3.0, 1.0, -5.0, 0.2)
    img = render_camera(cam, pose, np.array([[4.0, 1.0]]), np.array([0.6]), texture_seed=1)
    bufs = SimServer.image_messages(v, png_with_pose(img, pose, 12.5))
    parser = M.MAVLink(None, 255, 191)
    rx = MavlinkCamera()
    msgs = [m for b in bufs for m in parser.parse_buffer(b)]
    for m in msgs[:-1]:
        rx.feed(m)
    assert rx.take() is None  # last fragment missing: no frame
    for m in msgs:
        rx.feed(m)
    frame = rx.take()
    np.testing.assert_array_equal(frame.image_rgb, img)  # PNG is lossless
    assert frame.pose == pose and frame.t_s == 12.5


def test_configs_refuse_bad_values():
    with pytest.raises(ValueError, match="leader is uav_index 0"):
        AgentConfig(role="leader", uav_index=2)
    with pytest.raises(ValueError, match="scheme"):
        AgentConfig(scheme="carrier-pigeon")
    with pytest.raises(ValueError, match="n_uavs"):
        LaunchConfig(n_uavs=40)
