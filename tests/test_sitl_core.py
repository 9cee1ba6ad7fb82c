"""sitl pure parts: dynamics against analytic solutions, collisions, camera geometry, scenarios."""

import json

import numpy as np
import pytest

from sitl.camera import (CameraModel, CameraPose, footprint_corners_ne, pixel_to_world, project_obstacles,
                         render_camera, sample_training_views, world_to_pixel)
from sitl.dynamics import (MODE_ACCEL, MODE_IDLE, MODE_POSITION, MODE_VELOCITY, Airframe, Command, WindConfig,
                           detect_collisions, hold_command, initial_state, step)
from sitl.world import SCENARIOS, ScenarioConfig, ScenarioError, generate_worlds, load_scenario, scenario_by_name, \
    start_positions

AF = Airframe()


def _airborne(b=1, n=1, alt=5.0):
    pos = np.zeros((b, n, 3))
    pos[..., 2] = -alt
    return initial_state(pos)


def _run(state, cmd, steps, dt=0.02, af=AF, **kw):
    for _ in range(steps):
        state = step(state, cmd, af, dt, **kw)
    return state


@pytest.mark.parametrize("dt", [0.005, 0.02, 0.1])
def test_velocity_setpoint_is_first_order_with_tau(dt):
    af = Airframe(max_accel_m_s2=100.0)  # keep the limit out of the way
    s = _airborne()
    cmd = hold_command(s, MODE_VELOCITY)
    cmd.vel_ned_m_s[0, 0] = [0.8, 0.0, 0.0]
    t = 0.0
    for _ in range(int(round(1.0 / dt))):
        s = step(s, cmd, af, dt)
        t += dt
        expected = 0.8 * (1 - np.exp(-t / af.tau_s))
        assert s.vel_ned_m_s[0, 0, 0] == pytest.approx(expected, abs=1e-9)


def test_speed_and_acceleration_limits():
    s = _airborne()
    cmd = hold_command(s, MODE_VELOCITY)
    cmd.vel_ned_m_s[0, 0] = [5.0, 5.0, 0.0]
    prev = s.vel_ned_m_s.copy()
    for _ in range(200):
        s = step(s, cmd, AF, 0.02)
        dv = np.linalg.norm((s.vel_ned_m_s - prev)[0, 0, :2]) / 0.02
        assert dv <= AF.max_accel_m_s2 + 1e-9
        prev = s.vel_ned_m_s.copy()
    v = s.vel_ned_m_s[0, 0, :2]
    assert np.linalg.norm(v) == pytest.approx(AF.max_speed_m_s, abs=1e-5)
    assert v[0] == pytest.approx(v[1])  # direction kept when clipping


def test_constant_acceleration_against_drag_terminal_velocity():
    af = Airframe(max_speed_m_s=10.0)
    s = _airborne()
    cmd = hold_command(s, MODE_ACCEL)
    cmd.accel_ned_m_s2[0, 0] = [0.5, 0.0, 0.0]
    dt, c = 0.001, af.drag_per_s
    for k in range(1, 4001):
        s = step(s, cmd, af, dt)
        if k % 1000 == 0:
            t = k * dt
            assert s.vel_ned_m_s[0, 0, 0] == pytest.approx(0.5 / c * (1 - np.exp(-c * t)), rel=2e-3)
    assert abs(s.pos_ned_m[0, 0, 2] + 5.0) < 1e-6  # altitude held in acceleration mode


def test_position_setpoint_converges_and_idle_on_ground_rests():
    s = _airborne()
    cmd = hold_command(s, MODE_POSITION)
    cmd.pos_ned_m[0, 0] = [2.0, -1.0, -3.0]
    s = _run(s, cmd, 1000)
    np.testing.assert_allclose(s.pos_ned_m[0, 0], [2.0, -1.0, -3.0], atol=1e-3)
    g = initial_state(np.zeros((1, 1, 3)))
    g = _run(g, hold_command(g, MODE_IDLE), 50)
    np.testing.assert_array_equal(g.pos_ned_m, 0.0)


def test_idle_in_the_air_falls_and_stops_on_the_ground():
    s = _airborne(alt=1.0)
    s = _run(s, hold_command(s, MODE_IDLE), 100)
    assert s.pos_ned_m[0, 0, 2] == 0.0 and s.vel_ned_m_s[0, 0, 2] == 0.0


def test_wind_gusts_have_configured_statistics_and_seed_determinism():
    s = _airborne(b=400, n=1)
    w = WindConfig(gust_std_m_s=0.5, gust_time_s=1.0)
    cmd = hold_command(s, MODE_POSITION)
    a = _run(s, cmd, 300, dt=0.05, wind=w, rng=np.random.default_rng(3))
    b = _run(s, cmd, 300, dt=0.05, wind=w, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)
    assert np.std(a.wind_ned_m_s[..., 0]) == pytest.approx(0.5, rel=0.15)


def test_batched_step_equals_per_environment_steps():
    rng = np.random.default_rng(0)
    pos = rng.normal(0, 2, (5, 3, 3))
    pos[..., 2] = -4
    s = initial_state(pos)
    cmd = Command(rng.integers(1, 4, (5, 3)), pos + rng.normal(0, 1, pos.shape), rng.normal(0, 1, pos.shape),
                  rng.normal(0, 1, pos.shape), rng.normal(0, 1, (5, 3)))
    full = _run(s, cmd, 20)
    for b in range(5):
        sb = initial_state(pos[b:b + 1])
        cb = Command(cmd.mode[b:b + 1], cmd.pos_ned_m[b:b + 1], cmd.vel_ned_m_s[b:b + 1], cmd.accel_ned_m_s2[b:b + 1],
                     cmd.yaw_rad[b:b + 1])
        np.testing.assert_allclose(_run(sb, cb, 20).pos_ned_m[0], full.pos_ned_m[b], atol=1e-12)


def test_collisions_obstacles_pairs_bounds():
    w = generate_worlds(SCENARIOS["empty"], 1, np.random.default_rng(0))
    w = type(w)(config=w.config, target_ne_m=w.target_ne_m, obstacle_ne_m=np.array([[[5.0, 0.0]]]),
                obstacle_radius_m=np.array([[1.0]]), obstacle_valid=np.array([[True]]))
    p = np.array([[[5.0, 1.05], [0.0, 0.0], [0.0, 0.15], [0.0, 30.0], [10.0, 10.0]]])
    c = detect_collisions(p, w, safety_distance_m=0.2, body_radius_m=0.1)
    assert c.obstacle[0].tolist() == [True, False, False, False, False]
    assert c.uav[0].tolist() == [False, True, True, False, False]
    assert c.bounds[0].tolist() == [False, False, False, True, False]
    assert c.min_separation_m[0] == pytest.approx(0.15)
    inactive = detect_collisions(p, w, active=np.array([[True, True, False, True, True]]))
    assert not inactive.uav[0].any()


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_camera_pixel_world_round_trip_and_geometry(yaw):
    cam = CameraModel()
    pose = CameraPose(3.0, -2.0, -5.0, yaw)
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 64, (100, 2))
    np.testing.assert_allclose(world_to_pixel(cam, pose, pixel_to_world(cam, pose, uv)), uv, atol=1e-9)
    corners = footprint_corners_ne(cam, pose)
    side = np.linalg.norm(corners[1] - corners[0])
    assert side == pytest.approx(2 * 5.0 * np.tan(cam.hfov_rad / 2))  # 10 m at 5 m, 90 deg
    centre = world_to_pixel(cam, pose, np.array([3.0, -2.0]))
    np.testing.assert_allclose(centre, [32.0, 32.0])
    ahead = world_to_pixel(cam, pose, np.array([3.0 + np.cos(yaw), -2.0 + np.sin(yaw)]))
    assert ahead[1] < 32.0 and ahead[0] == pytest.approx(32.0)  # forward is image-up


def test_render_puts_obstacles_where_the_model_says():
    cam = CameraModel(noise_std=0.0)
    pose = CameraPose(0.0, 0.0, -5.0, 0.3)
    obs, rad = np.array([[2.0, 1.0]]), np.array([0.8])
    img = render_camera(cam, pose, obs, rad, texture_seed=1).astype(float)
    bare = render_camera(cam, pose, obs[:0], rad[:0], texture_seed=1).astype(float)
    diff = np.abs(img - bare).sum(-1) > 30
    u, v, r = project_obstacles(cam, pose, obs, rad)[0]
    vv, uu = np.nonzero(diff)
    assert np.hypot(uu.mean() + 0.5 - u, vv.mean() + 0.5 - v) < 0.5
    assert diff.sum() == pytest.approx(np.pi * r * r, rel=0.25)


def test_training_views_are_seeded_and_labelled():
    cam = CameraModel()
    a, ma = sample_training_views(cam, 6, np.random.default_rng(5))
    b, _ = sample_training_views(cam, 6, np.random.default_rng(5))
    assert a.dtype == np.uint8 and a.shape == (6, 64, 64, 3)
    np.testing.assert_array_equal(a, b)
    for m in ma:
        assert m["circles_px"].shape[1] == 3


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_named_scenario_generates_clear_worlds(name):
    cfg = SCENARIOS[name]
    w = generate_worlds(cfg, 20, np.random.default_rng(0), n_uavs=16)
    starts = start_positions(cfg, 16)
    assert np.min(np.linalg.norm(starts[:, None] - starts[None] + np.eye(16)[..., None] * 9, axis=-1)) >= 0.2
    for b in range(20):
        c, r = w.obstacles(b)
        if cfg.n_obstacles and cfg.layout == "random":
            assert len(c) == cfg.n_obstacles
        if len(c):
            d_start = np.linalg.norm(c[:, None] - starts[None], axis=-1) - r[:, None]
            assert d_start.min() >= cfg.clearance_m - 1e-9 or cfg.layout == "corridor"
            assert (np.linalg.norm(c - w.target_ne_m[b], axis=-1) - r).min() >= cfg.clearance_m - 1e-9 or \
                cfg.layout == "corridor"
    again = generate_worlds(cfg, 20, np.random.default_rng(0), n_uavs=16)
    np.testing.assert_array_equal(w.obstacle_ne_m, again.obstacle_ne_m)


def test_scenario_files_and_errors(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('base = "dense"\nn_obstacles = 3\narena_east_m = [-9, 9]\n')
    cfg = load_scenario(f)
    assert cfg.n_obstacles == 3 and cfg.arena_east_m == (-9.0, 9.0) and cfg.name == "mine"
    j = tmp_path / "x.json"
    j.write_text(json.dumps(SCENARIOS["sparse"].to_dict()))
    assert scenario_by_name(str(j)) == SCENARIOS["sparse"]
    bad = tmp_path / "bad.toml"
    bad.write_text('n_obstacle = 3\n')
    with pytest.raises(ScenarioError, match=r"unknown keys.*n_obstacle.*allowed keys.*n_obstacles"):
        load_scenario(bad)
    bad.write_text('layout = "spiral"\n')
    with pytest.raises(ScenarioError, match=r"layout must be one of \('random', 'corridor', 'cul_de_sac', 'lane'\)"):
        load_scenario(bad)
    bad.write_text('arena_north_m = [5, 1]\n')
    with pytest.raises(ScenarioError, match="arena_north_m"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="choose one of"):
        scenario_by_name("nowhere")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        bad.write_text("= =")
        load_scenario(bad)
    with pytest.raises(ScenarioError):
        ScenarioConfig(target_ne_m=(100.0, 0.0))


def test_scalar_mode_fast_path_equals_the_per_vehicle_path():
    rng = np.random.default_rng(7)
    pos = rng.normal(0, 2, (4, 3, 3))
    pos[..., 2] = -4
    s = initial_state(pos)
    for mode in (MODE_ACCEL, MODE_VELOCITY, MODE_POSITION):
        cmd = Command(mode, pos + rng.normal(0, 1, pos.shape), rng.normal(0, 1, pos.shape),
                      rng.normal(0, 1, pos.shape), rng.normal(0, 3, (4, 3)))
        arr = Command(np.full((4, 3), mode), cmd.pos_ned_m, cmd.vel_ned_m_s, cmd.accel_ned_m_s2, cmd.yaw_rad)
        a, b = _run(s, cmd, 30), _run(s, arr, 30)
        np.testing.assert_allclose(a.pos_ned_m, b.pos_ned_m, atol=1e-12)
        np.testing.assert_allclose(a.yaw_rad, b.yaw_rad, atol=1e-12)


def test_uav_pairs_are_separated_in_3d_when_altitudes_are_given():
    w = generate_worlds(SCENARIOS["empty"], 1, np.random.default_rng(0))
    over = np.array([[[0.0, 0.0, -5.0], [0.05, 0.0, -2.0]]])  # one climbing 3 m below the other
    assert not detect_collisions(over, w).uav.any()
    assert detect_collisions(over[..., :2], w).uav.all()  # the 2-D check (training) sees a contact
