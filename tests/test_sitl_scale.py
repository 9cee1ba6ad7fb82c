"""sitl at scale: batched telemetry framing equals pymavlink's one-by-one packing, and a real
sitl with 64 vehicles over UDP answers and streams on every vehicle. No timing is asserted."""

from __future__ import annotations

import json
import selectors
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from sitl.dynamics import DEFAULT_AIRFRAME
from sitl.server import ServerConfig, SimServer
from sitl.server_links import _Peer
from sitl.server_stats import LatencyHist
from sitl.telemetry_batch import BATCHED_MSG_IDS, obstacle_distance_frames, telemetry_frames
from sitl.vehicle import MavVehicle
from sitl.vehicle_types import Kinematics, VehicleConfig
from tests.mav_client import free_port_block, start_sitl, stop


def _vehicles(rng, n):
    vs = [MavVehicle(VehicleConfig(sysid=1 + i, flavour="px4" if i % 2 else "ardupilot", estimator_delay_s=0.0),
                     DEFAULT_AIRFRAME, np.zeros(3), start_wall_s=0.0, unix_epoch_s=0.0) for i in range(n)]
    for v in vs:
        v.mav.seq = int(rng.integers(256))
        v.t_now_s = 1.0
        v.landed_state = int(rng.integers(5))
        v.armed = bool(rng.integers(2))
    return vs


@pytest.mark.parametrize("scale", [1e-3, 1.0, 300.0])
def test_batched_telemetry_is_byte_identical_to_pymavlink(scale):
    rng = np.random.default_rng(int(scale * 1000))
    n = 120
    vs = _vehicles(rng, n)
    pos, vel, acc = rng.normal(0, scale, (n, 3)), rng.normal(0, 1, (n, 3)), rng.normal(0, 3, (n, 3))
    pos[:4] = vel[:4] = acc[:4] = 0.0  # all-zero payload tails: MAVLink 2 strips them
    yaw = rng.uniform(-np.pi, np.pi, n)
    t = float(rng.uniform(0, 5000))
    for mid in sorted(BATCHED_MSG_IDS):
        seq0 = [v.mav.seq for v in vs]
        got = telemetry_frames(mid, vs, t, pos, vel, acc, yaw)
        assert [v.mav.seq for v in vs] == [(s + 1) % 256 for s in seq0]
        for i, v in enumerate(vs):
            v.mav.seq = seq0[i]
            want = v._pack(v._message(mid, t, Kinematics(pos[i], vel[i], acc[i], float(yaw[i]))))
            assert got[i] == want, (mid, i)
    cm = rng.integers(0, 302, (n, 72))
    cm[:2] = 301
    seq0 = [v.mav.seq for v in vs]
    got = obstacle_distance_frames(vs, t, cm, sensor_type=M.MAV_DISTANCE_SENSOR_LASER, increment_deg=5, min_cm=10,
                                   max_cm=300, increment_f_deg=5.0, angle_offset_deg=0.0, frame=M.MAV_FRAME_LOCAL_NED)
    for i, v in enumerate(vs):
        v.mav.seq = seq0[i]
        want = v._pack(v.mav.obstacle_distance_encode(int(t * 1e6), M.MAV_DISTANCE_SENSOR_LASER, cm[i].tolist(), 5,
                                                      10, 300, 5.0, 0.0, M.MAV_FRAME_LOCAL_NED))
        assert got[i] == want


def test_batched_emit_matches_periodic_per_vehicle():
    """The server's batched emit_telemetry sends each vehicle what MavVehicle.periodic would."""
    n = 12
    base = free_port_block(2 * n)
    cfg = dict(n_vehicles=n, flavour="px4", estimator_delay_s=0.0, camera_hz=0.0, proximity_range_m=0.0,
               clock="lockstep")
    a, b = SimServer(ServerConfig(base_port=base, **cfg)), SimServer(ServerConfig(base_port=base + n, **cfg))
    try:
        rng = np.random.default_rng(3)
        noise = rng.normal(0, 5, (n, 3))
        for srv in (a, b):
            srv.state.pos_ned_m[0] += noise
            srv.state.vel_ned_m_s[0] += noise * 0.1
            for i, v in enumerate(srv.vehicles):
                srv.peers[i][("127.0.0.1", 9)] = _Peer(time.monotonic())
                v.next_heartbeat_wall_s = float("inf")  # heartbeats run on wall time: leave them out
                v.landed_state = i % 5
                v.unix_epoch_s = 1.7e9  # SYSTEM_TIME: the two servers started at different wall times
        got: list[list[bytes]] = [[] for _ in range(n)]
        want: list[list[bytes]] = [[] for _ in range(n)]
        a._send = lambda i, bufs, now: got[i].extend(bufs)
        for step in range(30):
            for srv in (a, b):
                srv.t_sim_s = 0.1 * step
            a.emit_telemetry()
            now = time.monotonic()
            for i, v in enumerate(b.vehicles):
                want[i].extend(v.periodic(b.t_sim_s, now, b.kin(i), connected=True))
        for i in range(n):
            assert got[i] == want[i], i
            assert len(got[i]) > 30
    finally:
        a.close()
        b.close()


def test_latency_hist_percentiles():
    h = LatencyHist()
    for x in np.linspace(0.001, 0.1, 1000):
        h.add(float(x))
    s = h.summary()
    assert s["count"] == 1000
    assert 50 <= s["p50_ms"] <= 50 * 1.13 and 99 <= s["p99_ms"] <= 100.0 + 1e-9
    assert s["max_ms"] == pytest.approx(100.0)
    assert sum(s["hist"].values()) == 1000 and s["hist"][">1000ms"] == 0


def test_64_vehicles_over_udp_all_answer_and_stream(tmp_path):
    n = 64
    summary = tmp_path / "s.json"
    sim, base = start_sitl(n, "--flavour", "px4", "--camera-hz", "0", "--summary", str(summary))
    socks, sel = [], selectors.DefaultSelector()
    mav = M.MAVLink(None, 255, 190)
    parser = M.MAVLink(None)
    try:
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setblocking(False)
            s.connect(("127.0.0.1", base + i))
            sel.register(s, selectors.EVENT_READ, i)
            socks.append(s)
            s.send(mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav))
        lpn = [0] * n
        boot_ms: list[set] = [set() for _ in range(n)]
        acks = [False] * n
        asked = False
        end = time.monotonic() + 60
        while time.monotonic() < end and not (all(acks) and min(lpn) >= 10):
            if not asked and min(lpn) >= 1:
                asked = True
                for i in range(n):
                    socks[i].send(mav.command_long_encode(i + 1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                          M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(mav))
            for key, _ in sel.select(0.1):
                i = key.data
                while True:
                    try:
                        data = key.fileobj.recv(65535)
                    except BlockingIOError:
                        break
                    for m in parser.parse_buffer(data) or []:
                        assert m.get_srcSystem() == i + 1
                        if m.get_type() == "LOCAL_POSITION_NED":
                            lpn[i] += 1
                            boot_ms[i].add(m.time_boot_ms)
                            # answer it as the agent does: a setpoint echoing its time_boot_ms
                            key.fileobj.send(mav.set_position_target_local_ned_encode(
                                m.time_boot_ms, i + 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111000111, 0, 0, 0,
                                0, 0, 0, 0, 0, 0, 0, 0).pack(mav))
                        elif m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_REQUEST_MESSAGE:
                            acks[i] = m.result == M.MAV_RESULT_ACCEPTED
        assert all(acks), [i for i in range(n) if not acks[i]]
        assert min(lpn) >= 10, lpn
        # real time staggers the vehicles' telemetry over the physics ticks of a period (5 phases; the
        # first LOCAL_POSITION_NED goes when the link comes up, the later ones on the phase)
        phases = {(max(ms) + 10) % 100 // 20 for ms in boot_ms}  # ms truncated: 39.99 -> 39
        assert len(phases) == 5, phases
    finally:
        for s in socks:
            s.close()
        stop(sim)
    s = json.loads(summary.read_text())
    for v in s["vehicles"]:
        c = v["control"]
        assert c["telemetry_sent"] >= 10 and c["on_time"] + c["late"] >= 1, v
    assert s["control_steps"]["latency"]["count"] >= n


def test_control_steps_matched_by_echoed_time_boot_ms():
    """A setpoint echoing a telemetry's time_boot_ms (or the millisecond below: the agent's
    float round trip) answers it; older unanswered steps are then skipped; repeats count once."""
    base = free_port_block(1)
    srv = SimServer(ServerConfig(n_vehicles=1, base_port=base, camera_hz=0.0))
    try:
        now = time.monotonic()
        for k, t in enumerate((4.35, 4.45, 4.55, 4.65)):
            srv.t_sim_s = t
            srv._control_due(0, now + 0.1 * k)
        first = next(iter(srv.unanswered[0]))
        srv._answered(0, first - 1, now + 0.02)  # echoed a millisecond low: still answers it, on time
        srv._answered(0, first - 1, now + 0.03)  # a repeat: ignored
        srv._answered(0, list(srv.unanswered[0])[-1], now + 0.3 + 0.25)  # skips 4.45 and 4.55; 250 ms: late
        c = srv.control[0]
        assert (c.telemetry_sent, c.on_time, c.late, c.skipped) == (4, 1, 1, 2)
        assert not srv.unanswered[0]
        assert srv.answer_latency.n == 2
    finally:
        srv.close()


def test_proximity_near_discs_only_equals_the_full_ray_cast():
    """The server's ray cast skips discs beyond the sensor's range: the same ranges, bit for bit,
    as proximity_ranges over every disc (vehicles on range edges and inside discs included)."""
    from sitl.server_sensors import proximity_ranges, proximity_ranges_near
    rng = np.random.default_rng(0)
    for k in range(1500):
        n, m = int(rng.integers(0, 40)), int(rng.integers(0, 20))
        pos, obs, rad = rng.uniform(-10, 10, (n, 2)), rng.uniform(-10, 10, (m, 2)), rng.uniform(0.1, 2.0, m)
        if k % 3 == 0 and n and m:
            j, ang = rng.integers(m, size=n), rng.uniform(0, 2 * np.pi, n)
            dist = rad[j] + rng.choice([0.0, 3.0, -0.05, 3.0 + 1e-9, 3.0 - 1e-9], n)
            pos = obs[j] + np.stack([np.cos(ang), np.sin(ang)], -1) * dist[:, None]
        assert np.array_equal(proximity_ranges_near(pos, obs, rad, 3.0), proximity_ranges(pos, obs, rad, 3.0)), k
