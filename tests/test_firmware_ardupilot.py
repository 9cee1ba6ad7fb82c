"""Real ArduCopter SITL over sitl's physics (issue 28): the motor-level quad-X model, the JSON
backend's protocol and lockstep (a test client speaks the firmware's packet format over real
UDP), and one real ArduCopter flown through it (skipped with the reason where the binary is
absent)."""

from __future__ import annotations

import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.ardupilot_json import (SERVO_MAGIC_16, SERVO_MAGIC_32, JsonBackend, JsonBackendConfig, parse_servo_packet,
                                 sensor_json)
from sitl.dynamics import GRAVITY_M_S2
from sitl.firmware_launch import free_instances, start_firmware_swarm
from sitl.rigid_body import (QUADX_PARM, QuadXParams, initial_rigid_state, motor_forces, pwm_to_command, read_parm,
                             rigid_step, rigid_step_fast, thrust_fraction)
from tests import autopilots as aps

P = QuadXParams.from_parm()
DT = 1 / 800


def _hover_pwm() -> float:
    return P.command_to_pwm(P.hover_command())


def _airborne(n: int = 1, yaw: float = 0.0):
    s = initial_rigid_state(np.zeros((n, 3)), yaw)
    s.pos_ned_m[:, 2] = -10.0
    s.on_ground[:] = False
    s.command[:] = P.hover_command()
    return s


# ---- the motor model --------------------------------------------------------------------------

def test_parameter_file_sets_the_frame_and_the_model_reads_it():
    parm = read_parm(QUADX_PARM)
    assert parm["FRAME_CLASS"] == 1 and parm["FRAME_TYPE"] == 1  # quad, X
    assert (P.thrust_expo, P.hover_thrust) == (parm["MOT_THST_EXPO"], parm["MOT_THST_HOVER"])
    assert (P.pwm_min, P.pwm_max, P.spin_min, P.spin_max) == (parm["MOT_PWM_MIN"], parm["MOT_PWM_MAX"],
                                                              parm["MOT_SPIN_MIN"], parm["MOT_SPIN_MAX"])
    # every setting says why (a comment on its line or in the block above it)
    lines = QUADX_PARM.read_text().splitlines()
    for k, line in enumerate(lines):
        if line.strip() and not line.startswith("#"):
            assert "#" in line or lines[k - 1].startswith("#"), line


def test_hover_thrust_at_mot_thst_hover_balances_gravity():
    c = np.full((1, 4), P.hover_command())
    assert thrust_fraction(c, P)[0] == pytest.approx([P.hover_thrust] * 4)
    force, torque = motor_forces(c, P)
    assert -force[0, 2] == pytest.approx(P.mass_kg * GRAVITY_M_S2)
    assert np.abs(torque).max() < 1e-9  # balanced: no roll, pitch or yaw
    # in the air at the hover PWM: no vertical acceleration, the IMU feels the thrust (-g)
    s = _airborne()
    for _ in range(800):
        s = rigid_step(s, np.full((1, 16), _hover_pwm()), P, DT)
    assert abs(s.vel_ned_m_s[0, 2]) < 1e-6 and abs(s.pos_ned_m[0, 2] + 10) < 1e-6
    assert s.accel_body_m_s2[0] == pytest.approx([0, 0, -GRAVITY_M_S2], abs=1e-6)


def test_firmware_thrust_linearisation_inverts_the_model():
    """ArduPilot's motors library turns a thrust demand t into actuator spin_min + (spin_max -
    spin_min) r, r solving (1 - e) r + e r^2 = t, and PWM linearly; the model must give t back."""
    e = P.thrust_expo
    for t in (0.1, 0.39, 0.7, 1.0):
        r = (-(1 - e) + math.sqrt((1 - e) ** 2 + 4 * e * t)) / (2 * e)
        actuator = P.spin_min + (P.spin_max - P.spin_min) * r
        pwm = P.pwm_min + (P.pwm_max - P.pwm_min) * actuator
        assert thrust_fraction(pwm_to_command(np.array([pwm]), P), P)[0] == pytest.approx(t)
    assert pwm_to_command(np.array([1000.0, 1100.0, 1150.0, 1950.0, 2000.0]), P).tolist() == [0, 0, 0, 1, 1]


@pytest.mark.parametrize("yaw", [0.0, 1.2])
def test_at_rest_on_the_ground_the_imu_reads_minus_g_and_nothing_moves(yaw):
    s = initial_rigid_state(np.array([[1.0, 2.0, 0.0]]), yaw)
    assert s.accel_body_m_s2[0] == pytest.approx([0, 0, -GRAVITY_M_S2])
    for pwm in (1000.0, 1100.0, 1400.0):  # disarmed, armed idle, spinning up below the weight
        for _ in range(800):
            s = rigid_step(s, np.full((1, 16), pwm), P, DT)
        assert s.on_ground[0]
        assert s.pos_ned_m[0] == pytest.approx([1, 2, 0]) and not s.vel_ned_m_s.any() and not s.rates_rad_s.any()
        assert s.accel_body_m_s2[0] == pytest.approx([0, 0, -GRAVITY_M_S2])
        assert math.atan2(2 * (s.quat[0, 0] * s.quat[0, 3]), 1 - 2 * s.quat[0, 3] ** 2) == pytest.approx(yaw)
    # above the weight it lifts off, and comes back to rest without bouncing
    for _ in range(800):
        s = rigid_step(s, np.full((1, 16), 1700.0), P, DT)
    assert not s.on_ground[0] and s.pos_ned_m[0, 2] < -0.5
    for _ in range(4000):
        s = rigid_step(s, np.full((1, 16), 1000.0), P, DT)
    assert s.on_ground[0] and s.pos_ned_m[0, 2] == 0 and not s.vel_ned_m_s.any()


def _rates_after(delta: dict[int, float], steps: int = 40) -> np.ndarray:
    s = _airborne()
    pwm = np.full((1, 16), _hover_pwm())
    for motor, d in delta.items():
        pwm[0, motor - 1] += d
    for _ in range(steps):
        s = rigid_step(s, pwm, P, DT)
    return s.rates_rad_s[0]


def test_quad_x_motor_order_and_yaw_torque_sign():
    # MOT_1 front-right and MOT_2 rear-left turn CCW: their reaction yaws the nose right (+z, NED)
    p, q, r = _rates_after({1: 40, 2: 40})
    assert r > 0.02 and abs(p) < 1e-9 and abs(q) < 1e-9
    p, q, r = _rates_after({3: 40, 4: 40})  # MOT_3 front-left and MOT_4 rear-right: CW
    assert r < -0.02 and abs(p) < 1e-9 and abs(q) < 1e-9


def test_a_step_in_one_motor_pair_rolls_and_pitches_the_right_way():
    p, q, r = _rates_after({1: 40, 4: 40})  # right side (front-right, rear-right) up: roll left
    assert p < -0.5 and abs(q) < 1e-9 and abs(r) < 1e-9
    p, q, r = _rates_after({2: 40, 3: 40})  # left side up: roll right
    assert p > 0.5
    p, q, r = _rates_after({1: 40, 3: 40})  # front pair up: nose up
    assert q > 0.5 and abs(p) < 1e-9
    # and the thrust then carries the vehicle towards the low side
    s = _airborne()
    pwm = np.full((1, 16), _hover_pwm())
    pwm[0, [1, 2]] += 30  # left side up: rolls right, drifts east
    for _ in range(400):
        s = rigid_step(s, pwm, P, DT)
    assert s.vel_ned_m_s[0, 1] > 0.05


def test_compiled_step_matches_the_reference():
    rng = np.random.default_rng(3)
    a, b = _airborne(4, 0.4), _airborne(4, 0.4)
    a.pos_ned_m[:, 2] = b.pos_ned_m[:, 2] = -0.5
    for k in range(2400):
        pwm = _hover_pwm() + rng.normal(0, 60, (4, 16))
        active = np.array([True, True, True, k < 1200])
        a = rigid_step(a, pwm, P, DT, active=active)
        b = rigid_step_fast(b, pwm, P, DT, active=active)
    for name in ("pos_ned_m", "vel_ned_m_s", "quat", "rates_rad_s", "accel_body_m_s2", "command"):
        assert np.allclose(getattr(a, name), getattr(b, name), atol=1e-9), name
    assert (a.on_ground == b.on_ground).all() and a.on_ground[3]


# ---- the protocol -----------------------------------------------------------------------------

def _servo(count: int, pwm: float | list, *, magic: int = SERVO_MAGIC_16, rate: int = 800) -> bytes:
    n = 16 if magic == SERVO_MAGIC_16 else 32
    vals = [pwm] * n if not isinstance(pwm, list) else pwm + [0] * (n - len(pwm))
    return struct.pack(f"<HHI{n}H", magic, rate, count, *[int(v) for v in vals])


def _ardupilot_parse(line: str) -> dict:
    """Read a reply the way SIM_JSON does: find each key by substring, then the numbers after
    ``"key":`` (its scanf skips blanks; the reply has none)."""
    out = {}
    for section, key, size in (("", "timestamp", 1), ("imu", "gyro", 3), ("imu", "accel_body", 3), ("", "position", 3),
                               ("", "velocity", 3), ("", "quaternion", 4)):
        p = line.find(section) + len(section) + 1 if section else 1
        p = line.find(key, p)
        assert p >= 0, key
        p += len(key) + 2
        nums = re.match(r"\[?([-\d.e]+)(?:,([-\d.e]+))?(?:,([-\d.e]+))?(?:,([-\d.e]+))?", line[p:])
        out[key] = [float(x) for x in nums.groups()[:size]]
    return out


def test_servo_packets_both_magics_and_bad_ones():
    rate, count, pwm = parse_servo_packet(_servo(7, 1234))
    assert (rate, count, pwm.shape, pwm[0]) == (800, 7, (16,), 1234)
    rate, count, pwm = parse_servo_packet(_servo(8, 1500, magic=SERVO_MAGIC_32))
    assert pwm.shape == (32,) and count == 8
    assert parse_servo_packet(_servo(1, 1000)[:-2]) == "size"
    assert parse_servo_packet(struct.pack("<HHI16H", 1234, 800, 1, *[1000] * 16)) == "magic"
    assert parse_servo_packet(_servo(1, 1000, magic=SERVO_MAGIC_32)[:40]) == "size"


def test_reply_is_compact_newline_framed_json_that_ardupilot_reads():
    msg = sensor_json(1.25, np.array([0.1, -0.2, 0.3]), np.array([0, 0, -9.80665]), np.array([1, 2, -3.0]),
                      np.array([0.5, 0, 0]), np.array([1.0, 0, 0, 0]), rng=np.array([3.5, 10.0])).decode()
    assert msg.startswith("\n") and msg.endswith("}\n") and msg.count("\n") == 2 and " " not in msg
    data = json.loads(msg)
    assert data["imu"]["accel_body"] == [0, 0, -9.80665] and data["rng_1"] == 3.5 and data["rng_2"] == 10.0
    got = _ardupilot_parse(msg.strip())
    assert got["timestamp"] == [1.25] and got["gyro"] == [0.1, -0.2, 0.3] and got["position"] == [1, 2, -3]
    assert got["quaternion"] == [1, 0, 0, 0]


class _Firmware:
    """A client that speaks the firmware's side of the protocol: one packet, wait for the reply."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.0)
        self.port = port
        self.count = 0

    def send(self, pwm: float = 1000.0, *, count: int | None = None, raw: bytes | None = None) -> None:
        self.count = self.count + 1 if count is None else count
        self.sock.sendto(raw if raw is not None else _servo(self.count, pwm), ("127.0.0.1", self.port))

    def replies(self) -> list[dict]:
        out = []
        while True:
            try:
                out += [json.loads(t) for t in self.sock.recv(4096).decode().split("\n") if t]
            except BlockingIOError:
                return out


def _backend(n: int, **kw) -> JsonBackend:
    cfg = JsonBackendConfig(n_vehicles=n, instance0=free_instances(n), status_s=0, **kw)
    return JsonBackend(cfg)


def _poll(b: JsonBackend, seconds: float = 0.02) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b.poll(0.002)
        b._check_lost(time.monotonic())


def test_lockstep_waits_for_every_live_firmware_and_drops_a_silent_one():
    b = _backend(2, stall_timeout_s=0.1, lost_timeout_s=0.4, scenario="sparse")
    f0, f1 = _Firmware(b.ports[0]), _Firmware(b.ports[1])
    try:
        f0.send()
        _poll(b)
        assert b.stats.steps == 1 and len(f0.replies()) == 1  # vehicle 1 has no firmware yet: not waited for
        f1.send()  # vehicle 1's firmware joins: from now on each step waits for both
        _poll(b)
        assert b.stats.steps == 1
        f0.send()
        _poll(b)
        assert b.stats.steps == 2 and f1.replies()[0]["timestamp"] == pytest.approx(1 / 800)  # its own clock from 0
        assert f0.replies()[0]["timestamp"] == pytest.approx(2 / 800)
        for _ in range(5):  # both live: a step each time both have sent, not before
            f0.send()
            _poll(b, 0.01)
            assert not f0.replies()
            f1.send()
            _poll(b, 0.01)
            assert len(f0.replies()) == 1 and len(f1.replies()) == 1
        assert b.stats.steps == 7 and b.stats.stalls == 0
        t0 = b.t_s
        f0.send()  # vehicle 1 goes silent: after the stall timeout the world goes on without it
        _poll(b, 0.15)
        assert b.stats.steps == 8 and b.stats.stalls == 1 and len(f0.replies()) == 1
        for _ in range(10):  # and does not wait for it again
            f0.send()
            _poll(b, 0.01)
        assert b.stats.steps == 18 and f0.replies()[-1]["timestamp"] == pytest.approx(b.t_s)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:  # vehicle 0's firmware keeps flying; vehicle 1's stays silent
            f0.send()
            _poll(b, 0.01)
        assert b.stats.lost == [1] and not b.connected[1] and b.connected[0]
        assert b.t_s == pytest.approx(b.stats.steps / 800) and b.t_s > t0
        assert b.stats.stalls == 1  # waited out once; after that it was not waited for
        # world positions are relative to each vehicle's home (its start)
        r = f0.replies()
        assert r and r[-1]["position"] == [0, 0, 0] and b.starts[0, :2].tolist() != b.starts[1, :2].tolist()
    finally:
        b.close()


def test_frame_count_drop_resets_the_vehicle_and_bad_packets_are_counted():
    b = _backend(1)
    f = _Firmware(b.ports[0])
    try:
        r = []
        for _ in range(800):  # climb for a second
            f.send(1800)
            b.poll(0.005)
            r += f.replies()
        assert len(r) == 800
        assert r[-1]["position"][2] < -0.5 and r[-1]["timestamp"] == pytest.approx(b.t_s)
        f.send(raw=_servo(1, 1000)[:20])
        f.send(raw=struct.pack("<HHI16H", 1, 800, 1, *[1000] * 16))
        f.send(1000, count=1)  # restarted firmware: frame_count falls
        _poll(b, 0.05)
        r = f.replies()
        assert b.stats.bad_size == 1 and b.stats.bad_magic == 1 and b.stats.resets == [0]
        assert r[-1]["position"] == [0, 0, 0] and r[-1]["timestamp"] == pytest.approx(1 / 800)
        assert r[-1]["imu"]["accel_body"] == [0, 0, -9.80665]
        f.send(1000, raw=_servo(2, 1000, magic=SERVO_MAGIC_32))  # 32 channels work as well
        _poll(b, 0.05)
        assert len(f.replies()) == 1
    finally:
        b.close()


def test_rangefinders_see_the_worlds_discs():
    b = _backend(1, scenario="sparse", rangefinders_deg=(0.0, 90.0, 180.0, 270.0), rangefinder_max_m=30.0)
    try:
        c, r = b.world.obstacles(0)
        # put the vehicle due south of the first disc, 3 m from its edge, facing north
        b.state.pos_ned_m[0, :2] = c[0] - np.array([r[0] + 3.0, 0.0])
        d = b._rangefinders()[0]
        assert d[0] == pytest.approx(3.0, abs=1e-6) or d[0] < 3.0  # another disc may sit closer on the ray
        assert (d <= 30.0).all() and d.shape == (4,)
    finally:
        b.close()


# ---- the real firmware ------------------------------------------------------------------------

def _truth(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def _last_truth(path: Path) -> dict:
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 4000))
        lines = [t for t in f.read().decode().splitlines() if t.endswith("}")]
    return json.loads(lines[-1])


@pytest.mark.slow
def test_real_arducopter_hovers_moves_and_loiters_over_our_physics(tmp_path):
    found = aps.ardupilot_sitl()
    if isinstance(found, str):
        pytest.skip(found)
    from pymavlink import mavutil

    exe, parm = found
    swarm = start_firmware_swarm(tmp_path / "run", 1, exe=exe, copter_parm=parm, speedup=1.0)
    texts: list[str] = []
    mavproxy = None
    try:
        v = swarm.vehicles[0]
        # MAVProxy on SERIAL0, as a ground station sees the vehicle
        site = Path(os.environ.get("SWARM_MAVPROXY", aps.ROOT / ".venv" / "mavproxy"))
        if (site / "bin" / "mavproxy.py").is_file():
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
            mavproxy = subprocess.Popen([sys.executable, str(site / "bin" / "mavproxy.py"), f"--master={v.link(0)}",
                                         "--no-state", "--default-modules=param,mode,arm,cmdlong,misc"],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        env=env, bufsize=1)
            mp_lines: list[str] = []
            threading.Thread(target=lambda: [mp_lines.append(x.rstrip()) for x in mavproxy.stdout], daemon=True).start()
        swarm.wait_ready(120)
        m = mavutil.mavlink_connection(v.link(1), source_system=255, source_component=190)
        assert m.wait_heartbeat(timeout=10) is not None
        last_rc = [0.0]

        def pump(seconds: float, until=None) -> bool:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if time.monotonic() - last_rc[0] > 0.2:  # sticks centred: LOITER holds its height
                    last_rc[0] = time.monotonic()
                    m.mav.rc_channels_override_send(1, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
                msg = m.recv_match(type=["STATUSTEXT", "HEARTBEAT"], blocking=True, timeout=0.1)
                if msg is not None and msg.get_type() == "STATUSTEXT":
                    texts.append(msg.text)
                if until is not None and until():
                    return True
            return until is None

        m.set_mode(4)  # GUIDED
        for _ in range(20):
            m.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            if pump(1.5, lambda: m.motors_armed()):
                break
        assert m.motors_armed(), texts[-10:]
        m.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 5.0)
        assert pump(30, lambda: _last_truth(swarm.truth_log)["pos_ned_m"][0][2] < -4.7), texts[-10:]
        pump(3)
        start = np.array(_last_truth(swarm.truth_log)["pos_ned_m"][0])
        swarm_start = np.zeros(3)  # vehicle 0 of one starts at the world's origin, its home
        m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0b110111111000, 5.0, 0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0)

        def arrived() -> bool:
            t = _last_truth(swarm.truth_log)
            return (abs(t["pos_ned_m"][0][0] - start[0] - 5.0) < 0.25 and np.linalg.norm(t["vel_ned_m_s"][0]) < 0.15)
        assert pump(30, arrived), (_last_truth(swarm.truth_log), texts[-10:])
        pump(3)  # settled where the firmware put it: 5 m north of home in its EKF's frame
        moved = np.array(_last_truth(swarm.truth_log)["pos_ned_m"][0]) - start
        settled = np.array(_last_truth(swarm.truth_log)["pos_ned_m"][0]) - swarm_start
        m.set_mode(5)  # LOITER
        pump(2)
        t_a = _last_truth(swarm.truth_log)["t_s"]
        pump(10.5)
        window = [t for t in _truth(swarm.truth_log) if t_a <= t["t_s"] <= t_a + 10.0]
        pos = np.array([t["pos_ned_m"][0] for t in window])
        err = np.linalg.norm(pos - pos[0], axis=1)
        report = {"moved_m": moved.round(3).tolist(), "target_error_m": (settled - [5, 0, -5]).round(3).tolist(),
                  "hold_max_m": round(float(err.max()), 3),
                  "hold_window_s": round(window[-1]["t_s"] - window[0]["t_s"], 2),
                  "stalls": swarm.backend_status()[-1]["stalls"]}
        print(json.dumps(report))
        assert report["hold_window_s"] >= 9.9 and err.max() < 0.3, report
        assert abs(moved[0] - 5.0) < 0.3 and abs(moved[1]) < 0.3, report
        assert np.abs(settled - [5, 0, -5]).max() < 0.3, report
        bad = [t for t in texts if "EKF variance" in t or "failsafe" in t.lower() or "EKF primary changed" in t]
        assert not bad, bad
        if mavproxy is not None:  # a normal ArduCopter on SERIAL0
            joined = "\n".join(mp_lines)
            assert "online system 1" in joined and ("GUIDED" in joined or "LOITER" in joined), joined[-3000:]
        m.set_mode(9)  # LAND
        m.close()
    finally:
        if mavproxy is not None:
            mavproxy.kill()
            mavproxy.wait(timeout=10)
        procs = swarm.procs + [swarm.backend]
        swarm.close()
    assert all(p.poll() is not None for p in procs)


@pytest.mark.slow
def test_companion_parm_makes_guided_pass_accelerations_through_and_the_agent_checks_it(tmp_path):
    """sitl/params/companion_accel.parm's names are this firmware's (a misspelt name in a defaults
    file is dropped without a word), and the agent's start-up check tells stock GUIDED (GUID_OPTIONS
    0: our acceleration setpoints would be integrated into a second velocity loop) from ours."""
    found = aps.ardupilot_sitl()
    if isinstance(found, str):
        pytest.skip(found)
    from autonomy.flight.autopilot import AutopilotLink
    from autonomy.flight.mission import MissionPhases
    from sitl.firmware_launch import COMPANION_PARM

    class Probe(MissionPhases):
        def __init__(self) -> None:
            self.events: list[tuple[str, str]] = []

        def _event(self, t_s: float, text: str, level: str = "INFO") -> None:
            self.events.append((level, text))

    exe, parm = found
    wanted = {name: float(value) for name, value in (line.split("#")[0].split() for line in
              COMPANION_PARM.read_text().splitlines() if line.split("#")[0].strip())}
    assert "GUID_OPTIONS" in wanted
    seen = {}
    for name, extra in (("stock", None), ("companion", COMPANION_PARM)):
        swarm = start_firmware_swarm(tmp_path / name, 1, exe=exe, copter_parm=parm, extra_parm=extra)
        try:
            ap = AutopilotLink(swarm.vehicles[0].link(2), sysid=1)
            end = time.monotonic() + 60
            while ap.flavour is None and time.monotonic() < end:
                ap.recv(0.2)
                ap.heartbeat()
            assert ap.flavour == "ardupilot"
            probe = Probe()
            assert ap.get_param("GUID_OPTIONS") is not None  # what _wait_ready asks for, answered
            probe._check_guided_accel(ap)
            seen[name] = ({k: ap.get_param(k) for k in wanted}, probe.events)
            ap.close()
        finally:
            swarm.close()
    values, events = seen["stock"]
    assert values["GUID_OPTIONS"] == 0, seen
    assert [lvl for lvl, text in events] == ["WARN"] and "GUID_OPTIONS is 0" in events[0][1], events
    values, events = seen["companion"]
    for k, want in wanted.items():  # every line took: the firmware has the name and holds the value
        assert values[k] is not None and abs(values[k] - want) <= 1e-4 * max(1.0, abs(want)), (k, values[k], want)
    assert events == [], events
