"""The collision shield, flown on the sitl dynamics against an adversarial command."""

from collections import deque

import numpy as np
import pytest

from autonomy.flight.control import lag_prediction
from autonomy.flight.safety import ShieldConfig, shield_acceleration
from sitl.dynamics import MODE_ACCEL, Airframe, hold_command, initial_state, step


def _fly(cmd_fn, pos0, vel0, obstacle, radius, *, neighbour=None, steps=100, cfg=ShieldConfig()):
    af = Airframe()
    s = initial_state(np.array([[[pos0[0], pos0[1], -5.0]]]))
    s.vel_ned_m_s[0, 0, :2] = vel0
    c = hold_command(s, MODE_ACCEL)
    gaps = []
    for _ in range(steps):
        p, v = s.pos_ned_m[0, 0, :2], s.vel_ned_m_s[0, 0, :2]
        nb = np.zeros((0, 2)) if neighbour is None else np.array([neighbour])
        a, _ = shield_acceleration(cmd_fn(p, v), p, v, neighbour_ne=nb, neighbour_vel_ne=np.zeros_like(nb),
                                   obstacle_ne=np.array([obstacle]), obstacle_radius_m=np.array([radius]), cfg=cfg)
        c.accel_ned_m_s2[0, 0, :2] = a
        for _ in range(5):  # 10 Hz policy, 50 Hz physics
            s = step(s, c, af, 0.02)
        gaps.append(np.linalg.norm(s.pos_ned_m[0, 0, :2] - obstacle) - radius)
        if neighbour is not None:
            gaps[-1] = min(gaps[-1], np.linalg.norm(s.pos_ned_m[0, 0, :2] - neighbour))
    return np.array(gaps)


def _fly_lagged(cmd_fn, pos0, vel0, obstacle, radius, *, lag_s, aware, steps=100, cfg=ShieldConfig()):
    """_fly on a vehicle that makes each acceleration ``lag_s`` after it was sent (a real
    autopilot's attitude loop and jerk limit; ArduCopter ~0.25 s); ``aware``: the shield judges
    from :func:`lag_prediction`, as an agent with --actuator-lag does. Gaps at every physics step."""
    af = Airframe()
    s = initial_state(np.array([[[pos0[0], pos0[1], -5.0]]]))
    s.vel_ned_m_s[0, 0, :2] = vel0
    c = hold_command(s, MODE_ACCEL)
    sent, pipe, applied, t, gaps = deque(maxlen=10), [], np.zeros(2), 0.0, []
    for _ in range(steps):
        p, v = s.pos_ned_m[0, 0, :2].copy(), s.vel_ned_m_s[0, 0, :2].copy()
        pp, vv = lag_prediction(p, v, sent, lag_s) if aware else (p, v)
        a, _ = shield_acceleration(cmd_fn(p, v), pp, vv, neighbour_ne=np.zeros((0, 2)), neighbour_vel_ne=np.zeros((0, 2)),
                                   obstacle_ne=np.array([obstacle]), obstacle_radius_m=np.array([radius]), cfg=cfg)
        sent.append(a)
        pipe.append((t + lag_s, a))
        for _ in range(5):
            while pipe and pipe[0][0] <= t + 1e-9:
                applied = pipe.pop(0)[1]
            c.accel_ned_m_s2[0, 0, :2] = applied
            s = step(s, c, af, 0.02)
            t += 0.02
            gaps.append(np.linalg.norm(s.pos_ned_m[0, 0, :2] - obstacle) - radius)
    return np.array(gaps)


@pytest.mark.parametrize("speed", [0.5, 1.0])
@pytest.mark.parametrize("adversary", ["towards", "swerve"])
def test_a_lagging_vehicle_is_kept_off_the_disc_by_the_look_ahead(speed, adversary):
    """0.4 s of actuator lag: the shield that judges from the present lets full thrust at the disc
    (or a hard swerve into one beside the track) touch it; judged from the state the commands in
    the pipe lead to, the vehicle keeps its margin."""
    if adversary == "towards":
        cmd, obstacle = (lambda p, v: 2.0 * (np.array([3.0, 0.0]) - p) / np.linalg.norm(np.array([3.0, 0.0]) - p)), (3.0, 0.0)
    else:
        cmd, obstacle = (lambda p, v: np.array([0.0, 2.0])), (1.0, 1.2)
    blind = _fly_lagged(cmd, (0.0, 0.0), (speed, 0.0), obstacle, 0.6, lag_s=0.4, aware=False)
    ahead = _fly_lagged(cmd, (0.0, 0.0), (speed, 0.0), obstacle, 0.6, lag_s=0.4, aware=True)
    assert blind.min() < 0.16  # the body (0.1 m) and then some: the lag eats the margin
    assert ahead.min() > 0.3, (blind.min(), ahead.min())


def test_lag_prediction_integrates_the_commands_in_the_pipe():
    p, v = lag_prediction(np.zeros(2), np.array([1.0, 0.0]), [np.array([0.0, 2.0])] * 5, 0.25)
    np.testing.assert_allclose(p, [0.25, 0.0625])
    np.testing.assert_allclose(v, [1.0, 0.5])
    # only the newest command, sent one period ago, acts yet: for the last 0.15 s of a 0.25 s lag
    p, v = lag_prediction(np.zeros(2), np.zeros(2), [np.array([1.0, 0.0])], 0.25)
    np.testing.assert_allclose(v, [0.1, 0.0])
    np.testing.assert_allclose(p, [0.005, 0.0])
    # a corrective command just sent does not hide the two before it still to come: -1 for 0.15 s,
    # then +2 for 0.1 s (the newest alone held for the lag would say +0.5 m/s)
    p, v = lag_prediction(np.zeros(2), np.zeros(2), [np.array([0.0, -1.0]), np.array([0.0, -1.0]), np.array([0.0, 2.0])], 0.25)
    np.testing.assert_allclose(v, [0.0, 0.05], atol=1e-12)
    np.testing.assert_allclose(lag_prediction(np.ones(2), np.ones(2), [], 0.0)[0], np.ones(2))


@pytest.mark.parametrize("speed", [0.3, 0.7, 1.0])
def test_full_thrust_at_an_obstacle_never_reaches_the_body(speed):
    towards = lambda p, v: 2.0 * (np.array([3.0, 0.0]) - p) / np.linalg.norm(np.array([3.0, 0.0]) - p)  # noqa: E731
    gaps = _fly(towards, (0.0, 0.0), (speed, 0.0), (3.0, 0.0), 0.6)
    assert gaps.min() > 0.1  # the body (0.1 m) never touches the disc
    off = _fly(towards, (0.0, 0.0), (speed, 0.0), (3.0, 0.0), 0.6, cfg=ShieldConfig(enabled=False))
    assert off.min() < 0.1  # without it, the same command crashes: the test can fail


def test_neighbour_kept_beyond_the_safety_distance():
    at_nb = lambda p, v: 2.0 * (np.array([1.5, 0.0]) - p) / max(np.linalg.norm(np.array([1.5, 0.0]) - p), 1e-6)  # noqa: E731
    gaps = _fly(at_nb, (0.0, 0.0), (1.0, 0.0), (30.0, 30.0), 0.5, neighbour=(1.5, 0.0))
    assert gaps.min() > 0.2


def test_passes_through_outside_the_warning_band():
    a, n = shield_acceleration(np.array([1.0, 0.5]), np.zeros(2), np.array([1.0, 0.0]),
                               neighbour_ne=np.array([[2.0, 0.0]]), neighbour_vel_ne=np.zeros((1, 2)),
                               obstacle_ne=np.array([[0.0, 3.0]]), obstacle_radius_m=np.array([0.6]))
    np.testing.assert_array_equal(a, [1.0, 0.5])
    assert n == 0


def _crossing(n: int, seed: int, *, cfg: ShieldConfig, stale_steps: int = 2, steps: int = 150):
    """n UAVs on a ring round a disc, each flying at 1 m/s for the point opposite its start,
    through the disc and each other; each shields with neighbour states ``stale_steps`` policy
    periods old, reckoned forward with their (as old) velocity, as the radio gives them.
    Returns the closest any two came (centre distance, m) and the closest disc gap."""
    rng = np.random.default_rng(seed)
    while True:
        ang, rad = rng.uniform(0, 2 * np.pi, n), rng.uniform(2.0, 3.0, n)
        p0 = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
        d0 = np.linalg.norm(p0[:, None] - p0[None], axis=-1) + 9 * np.eye(n)
        if d0.min() > 0.7:
            break
    s = initial_state(np.concatenate([p0, np.full((n, 1), -5.0)], -1)[None])
    c, af = hold_command(s, MODE_ACCEL), Airframe()
    disc, r = np.zeros((1, 2)), np.array([0.6])
    past, closest, disc_gap = [], np.inf, np.inf
    for _ in range(steps):
        p, v = s.pos_ned_m[0, :, :2].copy(), s.vel_ned_m_s[0, :, :2].copy()
        past.append((p, v))
        pn, vn = past[max(0, len(past) - 1 - stale_steps)]
        for i in range(n):
            to = -p0[i] - p[i]
            err = to / max(np.linalg.norm(to), 1e-6) - v[i]  # towards 1 m/s at the far point
            cmd = 2.0 * err / max(np.linalg.norm(err), 0.5)
            o = np.arange(n) != i
            a, _ = shield_acceleration(cmd, p[i], v[i], neighbour_ne=pn[o] + vn[o] * 0.1 * stale_steps,
                                       neighbour_vel_ne=vn[o], obstacle_ne=disc, obstacle_radius_m=r, cfg=cfg)
            c.accel_ned_m_s2[0, i, :2] = a
        for _ in range(5):
            s = step(s, c, af, 0.02)
        q = s.pos_ned_m[0, :, :2]
        closest = min(closest, (np.linalg.norm(q[:, None] - q[None], axis=-1) + 9 * np.eye(n)).min())
        disc_gap = min(disc_gap, (np.linalg.norm(q - disc, axis=-1) - r).min())
    return closest, disc_gap


@pytest.mark.parametrize("n", [6, 10])
def test_a_crowd_crossing_through_each_other_never_touches(n):
    """Many contacts at once (the case the session 7 flights failed): the shield's bounds hold
    jointly. The shield before session 8 (one edit and one push per contact, summed) let 2-8
    of 10 such crossings touch (centre distance < 0.2 m, the sitl's contact) at N = 10."""
    on = [_crossing(n, seed, cfg=ShieldConfig()) for seed in range(10)]
    assert min(c for c, _ in on) > 0.2 and min(g for _, g in on) > 0.1
    off = [_crossing(n, seed, cfg=ShieldConfig(enabled=False))[0] for seed in range(3)]
    assert max(off) < 0.2  # the same commands collide without it: the test can fail


def test_command_that_keeps_its_distance_passes_unchanged_inside_the_band():
    """Inside the warning band the shield changes nothing the bounds allow: a UAV flying past
    a disc (moving tangentially) keeps the policy's command exactly."""
    a, n = shield_acceleration(np.array([0.0, 1.0]), np.zeros(2), np.array([0.0, 0.8]),
                               neighbour_ne=np.zeros((0, 2)), neighbour_vel_ne=np.zeros((0, 2)),
                               obstacle_ne=np.array([[1.2, 0.0]]), obstacle_radius_m=np.array([0.5]))
    np.testing.assert_array_equal(a, [0.0, 1.0])
    assert n == 0


def test_config_is_validated():
    with pytest.raises(ValueError):
        ShieldConfig(safety_m=0.6, warning_m=0.5)


def test_geofence_walls_hold_the_vehicle_inside():
    north = lambda p, v: np.array([2.0, 0.0])  # noqa: E731  full thrust north, towards the fence
    af_gaps = []
    from sitl.dynamics import MODE_ACCEL, Airframe, hold_command, initial_state, step
    s = initial_state(np.array([[[20.0, 0.0, -5.0]]]))
    s.vel_ned_m_s[0, 0, 0] = 1.0
    c = hold_command(s, MODE_ACCEL)
    for _ in range(100):
        p, v = s.pos_ned_m[0, 0, :2], s.vel_ned_m_s[0, 0, :2]
        a, _ = shield_acceleration(north(p, v), p, v, neighbour_ne=np.zeros((0, 2)), neighbour_vel_ne=np.zeros((0, 2)),
                                   obstacle_ne=np.zeros((0, 2)), obstacle_radius_m=np.zeros(0),
                                   fence_ne_m=(-4.0, 24.0, -12.0, 12.0))
        c.accel_ned_m_s2[0, 0, :2] = a
        for _ in range(5):
            s = step(s, c, Airframe(), 0.02)
        af_gaps.append(24.0 - s.pos_ned_m[0, 0, 0])
    assert min(af_gaps) > 0.1


def test_flying_command_is_the_policy_desired_velocity_with_its_separation_layer_and_the_shield_edit():
    """The agent's velocity setpoint for a 'velocity' policy is the actor's desired velocity,
    separation layer included (session 7: flight used the raw network output, so with the
    shield off the shipped layer never flew), and a shield change of the acceleration adds
    da / loop gain on top of it instead of replacing the command."""
    from types import SimpleNamespace

    from autonomy.flight.control import ControlStep
    from autonomy.flight.models import Models
    from autonomy.policy.observation import build_observation

    models = Models()
    policy = models.policy("models/policy_semanticbc.pt")
    assert policy.cfg.separation_gain_per_s > 0
    vel = np.array([0.8, 0.0])
    # a neighbour 0.35 m ahead flying at us at 1 m/s, the target far beyond it
    obs = build_observation(np.zeros(2), vel, np.array([[0.35, 0.0]]), np.array([[-1.0, 0.0]]), np.ones(1, bool),
                            np.array([15.0, 0.0]), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool), 8,
                            policy.cfg.observation)
    f, a, accel, v_des = models.act_parts(policy, obs)
    raw = (f + a) * policy.cfg.observation.max_speed_m_s
    raw *= min(1.0, policy.cfg.observation.max_speed_m_s / np.linalg.norm(raw))
    cap = policy.cfg.separation_gain_per_s * (0.35 - policy.cfg.separation_min_m) - 1.0  # on v . north
    assert v_des[0] <= cap + 1e-4 < raw[0]  # the layer capped the closing speed the networks asked for
    step = SimpleNamespace(obs_cfg=policy.cfg.observation, policy=policy, stats=SimpleNamespace(steps=1), vel_cmd=vel)
    vmax = policy.cfg.observation.max_speed_m_s

    def clipped(v):  # the setpoint never exceeds the speed limit
        return v * min(1.0, vmax / np.linalg.norm(v))
    np.testing.assert_allclose(ControlStep._velocity_command(step, vel, accel, v_des, accel), clipped(v_des), atol=1e-9)
    da = np.array([0.5, 0.2])
    np.testing.assert_allclose(ControlStep._velocity_command(step, vel, accel + da, v_des, accel),
                               clipped(v_des + da / float(policy.actor.loop_gain)), atol=1e-9)


def test_batched_shield_is_the_one_uav_shield_row_by_row():
    """shield_accelerations (an agent host's tick at once) against shield_acceleration per UAV,
    on seeded crowds: padded rows, geofence on some UAVs, nothing near for others (which pass
    unclipped, as alone). Bit-identical."""
    from autonomy.flight.safety import shield_accelerations
    rng = np.random.default_rng(26)
    changed = 0
    for _ in range(150):
        rows = []
        for _ in range(int(rng.integers(1, 9))):
            m, k = int(rng.integers(0, 8)), int(rng.integers(0, 6))
            pos = rng.uniform(-2, 2, 2)
            rows.append((rng.normal(0, 2.0, 2), pos, rng.normal(0, 0.7, 2), pos + rng.uniform(-1.5, 1.5, (m, 2)),
                         rng.normal(0, 0.7, (m, 2)), pos + rng.uniform(-2.5, 2.5, (k, 2)), rng.uniform(0.3, 1.0, k),
                         (-3.0, 3.0, -3.0, 3.0) if rng.random() < 0.5 else None))

        def pad(xs, tail=()):
            w = max(len(x) for x in xs)
            out, ok = np.zeros((len(xs), w) + tail), np.zeros((len(xs), w), bool)
            for i, x in enumerate(xs):
                out[i, :len(x)], ok[i, :len(x)] = x, True
            return out, ok
        nb, nb_ok = pad([r[3] for r in rows], (2,))
        nb_vel, _ = pad([r[4] for r in rows], (2,))
        ob, ob_ok = pad([r[5] for r in rows], (2,))
        ob_r, _ = pad([r[6] for r in rows])
        a, n = shield_accelerations(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                                    np.array([r[2] for r in rows]), neighbour_ne=nb, neighbour_vel_ne=nb_vel,
                                    neighbour_valid=nb_ok, obstacle_ne=ob, obstacle_radius_m=ob_r, obstacle_valid=ob_ok,
                                    fence_ne_m=[r[7] for r in rows])
        for i, r in enumerate(rows):
            want, k = shield_acceleration(r[0], r[1], r[2], neighbour_ne=r[3], neighbour_vel_ne=r[4],
                                          obstacle_ne=r[5], obstacle_radius_m=r[6], fence_ne_m=r[7])
            np.testing.assert_array_equal(a[i], want)
            assert n[i] == k
            changed += k > 0
    assert changed > 100  # the shield acted on many of them: the comparison is not of pass-throughs
    off = shield_accelerations(np.ones((2, 2)) * 9, np.zeros((2, 2)), np.zeros((2, 2)), neighbour_ne=np.zeros((2, 0, 2)),
                               neighbour_vel_ne=np.zeros((2, 0, 2)), neighbour_valid=np.zeros((2, 0), bool),
                               obstacle_ne=np.zeros((2, 0, 2)), obstacle_radius_m=np.zeros((2, 0)),
                               obstacle_valid=np.zeros((2, 0), bool), fence_ne_m=[None, None], cfg=ShieldConfig(enabled=False))
    np.testing.assert_array_equal(off[0], np.ones((2, 2)) * 9)
