"""Pure parts of the flying system: local sensing, mission logic, camera frames over MAVLink."""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from autonomy.flight import AgentConfig, MavlinkCamera
from autonomy.flight.launcher import LaunchConfig
from autonomy.flight.run_summary import Mission
from autonomy.flight.sensing import discs_from_ranges, ranges_from_obstacle_distance
from sitl.camera import CameraModel, CameraPose, png_with_pose, render_camera
from sitl.server import SimServer
from sitl.server_sensors import PROXIMITY_SECTOR_DEG, PROXIMITY_SECTORS, proximity_ranges
from sitl.vehicle import MavVehicle
from sitl.vehicle_types import VehicleConfig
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


def test_a_row_of_touching_discs_is_recovered_disc_by_disc():
    """A wall of touching discs is one run of hits; one circle fitted across several landed
    between them, nearer than either (0.8 m mean centre error), and made the policy swerve."""
    bearing = np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG)
    wall = np.array([[7.45, e] for e in np.arange(-6.0, 6.01, 1.2)])
    rad = np.full(len(wall), 0.6)
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(200):
        pos = np.array([rng.uniform(4.5, 6.3), rng.uniform(-3, 3)])
        r = proximity_ranges(pos[None], wall, rad, 3.0)[0]
        ne, rr = discs_from_ranges(pos, bearing, r, sensing_radius_m=1.5, max_range_m=3.0)
        for c, x in zip(ne, rr):
            errors.append(np.linalg.norm(wall - c, axis=1).min())
            # no disc reaches into space a ray saw through: its surface is no nearer than the wall's
            assert np.linalg.norm(c - pos) - x >= (np.linalg.norm(wall - pos, axis=1) - 0.6).min() - 0.06
    assert np.mean(errors) < 0.1 and np.max(errors) < 0.3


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


def test_neighbour_states_are_reckoned_from_when_they_were_sampled():
    """States queue on a busy shared radio (0.3-0.4 s in N = 8 flights); reckoning only from
    the receive time left every neighbour 0.35 m behind where it was."""
    from autonomy.flight.neighbours import _Neighbour, _SenderClock
    clock = _SenderClock()
    offset = 1000.0  # the sender's autopilot booted 1000 s after ours: clocks are not shared
    rng = np.random.default_rng(0)
    for k in range(50):  # mostly 20 ms on the air, now and then queued 0.4 s
        stamp = 0.1 * k
        delay = 0.02 + (0.4 if rng.random() < 0.3 else 0.0)
        sent = clock.sent_at(stamp, stamp + offset + delay)
    assert sent == pytest.approx(stamp + offset + 0.02, abs=1e-9)  # the fastest delivery seen
    stamp += 0.1
    recv = stamp + offset + 0.42  # this one queued
    nb = _Neighbour(np.array([0.0, 0.0]), np.array([1.0, 0.0]), recv, sent_s=clock.sent_at(stamp, recv))
    truth = 1.0 * (recv + 0.05 - (stamp + offset))  # where it is 50 ms after we heard it
    assert nb.pos_at(recv + 0.05)[0] == pytest.approx(truth - 0.02, abs=1e-6)
    old = _Neighbour(np.array([0.0, 0.0]), np.array([1.0, 0.0]), recv)  # receive-time reckoning
    assert abs(old.pos_at(recv + 0.05)[0] - truth) > abs(nb.pos_at(recv + 0.05)[0] - truth)
    # a reboot (stamps start again) drops the old offset
    assert clock.sent_at(0.5, recv + 1.0) == pytest.approx(recv + 1.0)
