"""Real PX4 SITL over sitl's physics (issue 28, part 2): the HIL messages the backend sends
(units, fields_updated, the sign of gravity), its TCP lockstep against a test client that speaks
PX4's side (no PX4 binary), and one real PX4 (none_iris, airframe 10016) flown through it: boot,
ready, OFFBOARD take-off, a 10 s hold and a 5 m move measured on our truth log, land (skipped with
the reason where the PX4 build is absent)."""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.dynamics import GRAVITY_M_S2
from sitl.px4_backend import (ACCEL_BITS, BARO_BITS, GYRO_BITS, MAG_BITS, PX4_IRIS, Px4Backend, Px4BackendConfig,
                              earth_field_ned, hil_gps_msg, hil_sensor_msg, isa_pressure_hpa)
from sitl.px4_launch import start_px4_swarm
from sitl.rigid_body import initial_rigid_state, motor_forces, quat_to_dcm, rigid_step, thrust_fraction

# ---- the messages -------------------------------------------------------------------------------


def _roundtrip(msg):
    """Pack as MAVLink 2 and parse back, as PX4's parser would see it."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
    data = msg.pack(mav)
    assert data[0] == 0xFD  # MAVLink 2
    out = mavlink2.MAVLink(None).parse_buffer(data)
    assert len(out) == 1
    return out[0]


def test_hil_sensor_at_rest_reads_minus_g_and_flags_its_fields():
    s = initial_rigid_state(np.zeros((1, 3)))
    m = _roundtrip(hil_sensor_msg(4000, s.accel_body_m_s2[0], s.rates_rad_s[0]))
    assert m.get_type() == "HIL_SENSOR" and m.id == 0 and m.time_usec == 4000
    assert (m.xacc, m.yacc) == (0, 0) and m.zacc == pytest.approx(-GRAVITY_M_S2)  # specific force, FRD: up is -z
    assert m.fields_updated == ACCEL_BITS | GYRO_BITS == 0x3F
    mag = np.array([0.23, 0.05, -0.53])
    m = _roundtrip(hil_sensor_msg(8000, s.accel_body_m_s2[0], np.array([0.1, -0.2, 0.3]), mag, 584.0))
    assert m.fields_updated == 0x3F | MAG_BITS | BARO_BITS == 0x1BFF
    assert [m.xgyro, m.ygyro, m.zgyro] == pytest.approx([0.1, -0.2, 0.3])
    assert [m.xmag, m.ymag, m.zmag] == pytest.approx(mag.tolist())  # gauss
    assert m.abs_pressure == pytest.approx(945.0, abs=0.5)  # hPa at 584 m AMSL (ISA)
    assert m.pressure_alt == pytest.approx(584.0) and m.temperature == pytest.approx(15 - 0.0065 * 584, abs=1e-3)
    assert isa_pressure_hpa(0.0) == pytest.approx(1013.25)
    # climbing 10 m drops the pressure by ~1.1 hPa (PX4 turns it back into altitude)
    assert float(isa_pressure_hpa(584.0) - isa_pressure_hpa(594.0)) == pytest.approx(1.12, abs=0.05)


def test_hil_gps_units():
    m = _roundtrip(hil_gps_msg(1_000_000, -35.363261, 149.16523, 589.25, np.array([1.0, -2.0, 0.5])))
    assert m.get_type() == "HIL_GPS" and m.fix_type == 3 and m.satellites_visible == 10
    assert (m.lat, m.lon, m.alt) == (-353632610, 1491652300, 589250)  # 1e7 deg, mm
    assert (m.eph, m.epv) == (30, 40)  # cm
    assert (m.vn, m.ve, m.vd, m.vel) == (100, -200, 50, 224)  # cm/s; vel is the ground speed
    assert m.cog == round((math.degrees(math.atan2(-2, 1)) % 360) * 100)  # cdeg
    assert _roundtrip(hil_gps_msg(0, 0, 0, 0, np.zeros(3))).cog == 65535  # standing still: unknown


def test_earth_field_and_its_body_rotation():
    f = earth_field_ned(-35.363261, 149.16523)  # Canberra: ~0.58 gauss, pointing up (south), 12.8 deg east
    assert np.linalg.norm(f) == pytest.approx(0.58, abs=0.02)
    assert f[2] < 0 and math.degrees(math.atan2(f[1], f[0])) == pytest.approx(12.8, abs=0.5)
    # the rotation the backend applies (body = R^T ned), facing east: north is on the left (-y)
    q = initial_rigid_state(np.zeros((1, 3)), math.pi / 2).quat
    body = np.einsum("nji,j->ni", quat_to_dcm(q), f)[0]
    assert body == pytest.approx([f[1], -f[0], f[2]], abs=1e-9)


def test_iris_model_hovers_at_half_throttle_with_px4s_rotor_layout():
    c = np.full((1, 4), 0.5)
    assert thrust_fraction(c, PX4_IRIS)[0] == pytest.approx([0.5] * 4)
    force, torque = motor_forces(c, PX4_IRIS)
    assert -force[0, 2] == pytest.approx(PX4_IRIS.mass_kg * GRAVITY_M_S2)
    assert np.abs(torque[0, :2]).max() < 0.02 and abs(torque[0, 2]) < 1e-9  # the wide Iris: nearly balanced
    r = PX4_IRIS.motor_positions()
    # PX4's rotor 0 front-right, 1 rear-left, 2 front-left, 3 rear-right (10016's CA_ROTORn_PX/PY)
    assert (np.sign(r[:, 0]) == [1, -1, 1, -1]).all() and (np.sign(r[:, 1]) == [1, -1, -1, 1]).all()
    # rotors 0 and 1 spin CCW (CA_ROTORn_KM > 0): more on them yaws the nose right
    s = initial_rigid_state(np.zeros((1, 3)))
    s.pos_ned_m[:, 2] = -10.0
    s.on_ground[:] = False
    s.command[:] = 0.5
    for _ in range(100):
        s = rigid_step(s, np.array([[0.55, 0.55, 0.45, 0.45]]), PX4_IRIS, 0.001)
    assert s.rates_rad_s[0, 2] > 0.05


# ---- the lockstep, against a client speaking PX4's side -------------------------------------------


class _FakePx4:
    """Connects like simulator_mavlink (TCP client) and answers each HIL_SENSOR with
    HIL_ACTUATOR_CONTROLS stamped with that sensor's time."""

    def __init__(self, port: int, controls=(0.0,) * 4, armed: bool = False) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.controls, self.armed = list(controls) + [0.0] * 12, armed
        self.got: list = []

    def read(self) -> list:
        out = []
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            if not data:
                break
            out += self.mav.parse_buffer(data) or []
        self.got += out
        return out

    def answer(self, time_usec: int) -> None:
        msg = self.mav.hil_actuator_controls_encode(time_usec, self.controls, 128 | 1 if self.armed else 1, 1)
        self.sock.sendall(msg.pack(self.mav))

    def close(self) -> None:
        self.sock.close()


def _free_instance0(n: int) -> int:
    # instances 10.. : TCP 4570+; a real PX4 uses 0..9
    for k0 in range(20, 200, 7):
        try:
            socks = []
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("127.0.0.1", 4560 + k0 + i))
            return k0
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free ports")


def _serve(b: Px4Backend, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b.poll(0.002)
        b._check_lost(time.monotonic())


def _sensors(f: _FakePx4, msgs=None) -> list:
    return [m for m in (f.read() if msgs is None else msgs) if m.get_type() == "HIL_SENSOR"]


def test_lockstep_over_tcp_one_reply_per_sensor_and_a_silent_firmware_is_waited_out():
    cfg = Px4BackendConfig(n_vehicles=2, instance0=_free_instance0(2), status_s=0, stall_timeout_s=0.1,
                           lost_timeout_s=0.5, speed=1000.0)
    b = Px4Backend(cfg)
    f0 = f1 = None
    try:
        f0 = _FakePx4(b.ports[0])
        _serve(b, 0.05)  # before its first actuators: sensors paced (at 1000x here), not waited for
        first = _sensors(f0)
        assert len(first) > 3 and first[0].time_usec == 4000 and first[0].id == 0
        assert all(m.fields_updated & 0x3F == 0x3F for m in first)
        assert [m.time_usec for m in first] == [4000 * (k + 1) for k in range(len(first))]  # its clock, 250 Hz
        f1 = _FakePx4(b.ports[1])
        f0.answer(first[-1].time_usec)  # vehicle 0 enters lockstep
        _serve(b, 0.05)
        s0, s1 = _sensors(f0), _sensors(f1)
        assert len(s0) == 1 and len(s1) == 1 and s1[0].time_usec == 4000  # one step, then it waits for vehicle 0
        for _ in range(20):
            f1.answer(s1[-1].time_usec)
            f0.answer(s0[-1].time_usec)
            _serve(b, 0.01)
            s0, s1 = _sensors(f0), _sensors(f1)
            assert len(s0) == 1 and len(s1) == 1  # exactly one HIL_SENSOR per reply, for both
        assert b.stats.stalls == 0 and b.locked.all()
        # HIL_GPS at 10 Hz arrives before the sensor of its step
        allmsgs = f0.got + f1.got
        assert any(m.get_type() == "HIL_GPS" and m.fix_type == 3 for m in allmsgs)
        # a stale reply (older than the last sensor) does not step the world
        steps = b.stats.steps
        f0.answer(s0[-1].time_usec - 4000)
        f1.answer(s1[-1].time_usec)
        _serve(b, 0.03)
        assert b.stats.steps == steps
        # vehicle 1 falls silent: waited out once after the stall timeout, then lost; vehicle 0 flies on
        f0.answer(s0[-1].time_usec)
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            msgs = _sensors(f0)
            if msgs:
                f0.answer(msgs[-1].time_usec)
            _serve(b, 0.005)
        assert b.stats.stalls == 1 and b.stats.lost == [1] and b.connected[0] and not b.connected[1]
        assert b.stats.steps > steps + 20
        # vehicle 1's firmware restarts (a new connection): reset, its clock from zero
        f1.close()
        f1 = _FakePx4(b.ports[1])
        end = time.monotonic() + 0.05
        while time.monotonic() < end:  # vehicle 0 keeps answering
            msgs = _sensors(f0)
            if msgs:
                f0.answer(msgs[-1].time_usec)
            _serve(b, 0.005)
        assert b.stats.resets == [1] and _sensors(f1)[0].time_usec == 4000
    finally:
        for f in (f0, f1):
            if f is not None:
                f.close()
        b.close()


def test_armed_motors_lift_the_vehicle_and_the_accelerometer_feels_it():
    cfg = Px4BackendConfig(n_vehicles=1, instance0=_free_instance0(1), status_s=0, speed=1000.0, noise=0.0)
    b = Px4Backend(cfg)
    f = _FakePx4(b.ports[0], controls=(0.7,) * 4, armed=True)
    try:
        zs = []
        end = time.monotonic() + 3.0
        last = None
        while time.monotonic() < end and b.t_s < 1.0:
            msgs = _sensors(f)
            if msgs:
                last = msgs[-1]
                f.answer(last.time_usec)
            b.poll(0.002)
            zs.append(b.state.pos_ned_m[0, 2])
        assert b.t_s >= 1.0 and b.state.pos_ned_m[0, 2] < -0.5  # 0.7 of full thrust: 1.4 g up
        assert last.zacc < -1.2 * GRAVITY_M_S2  # the thrust less the drag (body up is -z)
        f.controls = [0.0] * 16
        f.armed = False  # disarmed: PX4 sends zeros; the vehicle falls back and rests on the ground
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not b.state.on_ground[0]:
            msgs = _sensors(f)
            if msgs:
                f.answer(msgs[-1].time_usec)
            b.poll(0.002)
        assert b.state.on_ground[0]
    finally:
        f.close()
        b.close()


# ---- the real PX4 -----------------------------------------------------------------------------------


def _truth(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def _last_truth(path: Path) -> dict:
    with open(path, "rb") as f:
        f.seek(0, 2)
        f.seek(max(0, f.tell() - 4000))
        lines = [t for t in f.read().decode().splitlines() if t.endswith("}")]
    return json.loads(lines[-1])


PX4_OFFBOARD = 6
_POS_ONLY = 0b110111111000  # SET_POSITION_TARGET_LOCAL_NED: position (and yaw) only


@pytest.mark.slow
def test_real_px4_takes_off_holds_moves_and_lands_over_our_physics(tmp_path, px4_dir):
    from pymavlink import mavutil

    try:
        swarm = start_px4_swarm(tmp_path / "run", 1, px4_dir=px4_dir)
    except RuntimeError as e:  # its ports held (a PX4 of another run): not this backend's failure
        pytest.skip(f"PX4 instance 0 not free here: {e}")
    texts: list[str] = []
    report: dict = {}
    t_start = time.monotonic()
    try:
        ready = swarm.wait_ready(90)
        report["ready_s"] = round(ready[0], 1)
        v = swarm.vehicles[0]
        m = mavutil.mavlink_connection(v.companion_link(), source_system=v.sysid, source_component=191)
        assert m.wait_heartbeat(timeout=10) is not None
        sp = [0.0, 0.0, -5.0]
        next_sp = [0.0]

        def pump(seconds: float, until=None) -> bool:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                now = time.monotonic()
                if now >= next_sp[0]:  # OFFBOARD wants a setpoint stream (> 2 Hz) and our heartbeat
                    next_sp[0] = now + 0.05
                    m.mav.set_position_target_local_ned_send(0, v.sysid, 1, 1, _POS_ONLY, *sp, 0, 0, 0, 0, 0, 0, 0, 0)
                    if int(now * 2) != int((now - 0.05) * 2):
                        m.mav.heartbeat_send(18, 8, 0, 0, 0)
                msg = m.recv_match(type=["STATUSTEXT", "HEARTBEAT"], blocking=True, timeout=0.05)
                if msg is not None and msg.get_type() == "STATUSTEXT":
                    texts.append(msg.text)
                if until is not None and until():
                    return True
            return until is None

        # local NED: PX4's EKF origin is where it booted (the vehicle's start), z from its baro/GPS
        pump(1.0)
        for _ in range(10):  # OFFBOARD, then arm; each answered by COMMAND_ACK (retry: the first may be early)
            m.mav.command_long_send(v.sysid, 1, 176, 0, 1, PX4_OFFBOARD, 0, 0, 0, 0, 0)
            pump(0.5)
            m.mav.command_long_send(v.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            if pump(1.0, lambda: m.motors_armed()):
                break
        assert m.motors_armed(), texts[-10:]
        t_arm = time.monotonic()
        climbed = pump(40, lambda: _last_truth(swarm.truth_log)["pos_ned_m"][0][2] < -4.7)
        assert climbed, (texts[-10:], _last_truth(swarm.truth_log))
        report["takeoff_s"] = round(time.monotonic() - t_arm, 1)
        pump(4)  # settle
        t_a = _last_truth(swarm.truth_log)["t_s"]
        pump(10.5)
        window = [t for t in _truth(swarm.truth_log) if t_a <= t["t_s"] <= t_a + 10.0]
        pos = np.array([t["pos_ned_m"][0] for t in window])
        err = np.linalg.norm(pos - pos.mean(0), axis=1)
        report.update(hold_max_m=round(float(err.max()), 3), hold_alt_m=round(float(-pos[:, 2].mean()), 2),
                      hold_window_s=round(window[-1]["t_s"] - window[0]["t_s"], 2))
        start = pos.mean(0)
        sp[0] += 5.0  # 5 m north

        def arrived() -> bool:
            t = _last_truth(swarm.truth_log)
            return abs(t["pos_ned_m"][0][0] - start[0] - 5.0) < 0.25 and np.linalg.norm(t["vel_ned_m_s"][0]) < 0.2
        t_mv = time.monotonic()
        assert pump(30, arrived), (_last_truth(swarm.truth_log), texts[-10:])
        report["move_s"] = round(time.monotonic() - t_mv, 1)
        pump(3)
        moved = np.array(_last_truth(swarm.truth_log)["pos_ned_m"][0]) - start
        report["moved_m"] = moved.round(3).tolist()
        m.mav.command_long_send(v.sysid, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0)  # MAV_CMD_NAV_LAND
        landed = pump(40, lambda: not m.motors_armed() and _last_truth(swarm.truth_log)["on_ground"][0])
        report["landed"] = landed
        st = swarm.backend_status()
        report["stalls"] = st[-1]["stalls"] if st else None
        report["total_s"] = round(time.monotonic() - t_start, 1)
        print(json.dumps(report))
        assert report["hold_window_s"] >= 9.9 and err.max() < 0.3, report
        assert abs(moved[0] - 5.0) < 0.3 and abs(moved[1]) < 0.3, report
        assert landed, (report, texts[-10:])
        m.close()
    finally:
        procs = swarm.procs + [swarm.backend]
        swarm.close()
    assert all(p.poll() is not None for p in procs)


@pytest.mark.slow
def test_real_px4_that_dies_does_not_stall_the_other(tmp_path, px4_dir):
    try:
        swarm = start_px4_swarm(tmp_path / "run", 2, px4_dir=px4_dir)
    except RuntimeError as e:
        pytest.skip(f"PX4 instances 0..1 not free here: {e}")
    try:
        swarm.wait_ready(90)
        swarm.vehicles[1].proc.kill()  # no goodbye: its TCP connection just closes
        swarm.vehicles[1].proc.wait()
        t0 = _last_truth(swarm.truth_log)
        time.sleep(6.0)
        t1 = _last_truth(swarm.truth_log)
        st = swarm.backend_status()[-1]
        rtf = (t1["t_s"] - t0["t_s"]) / (t1["wall_s"] - t0["wall_s"])
        print(json.dumps({"rtf_after_loss": round(rtf, 3), "status": st}))
        assert 1 in st["lost"] and st["connected"] == [True, False] and st["lockstep"][0]
        assert rtf > 0.9 and swarm.alive()[0]
    finally:
        procs = swarm.procs + [swarm.backend]
        swarm.close()
    assert all(p.poll() is not None for p in procs)
