"""MAVLink conformance of the simulator over real UDP, with pymavlink as the client, both flavours."""

import math

NAN = math.nan  # NAV_TAKEOFF latitude, longitude, yaw: "here", "keep heading"
import random
import time

import pytest
from pymavlink.dialects.v20 import common as M

from tests.mav_client import Gcs, start_sitl, stop

FLAVOURS = ["ardupilot", "px4"]
VEL_ONLY = 0x0DC7


@pytest.fixture(params=FLAVOURS)
def flavour(request):
    return request.param


@pytest.fixture
def sim(flavour):
    p, base = start_sitl(3, "--flavour", flavour, "--speedup", "4")
    yield p, base, flavour
    assert stop(p) == 0


def test_heartbeats_from_each_system_id(sim):
    _, base, flavour = sim
    autopilot = 3 if flavour == "ardupilot" else 12
    for i in range(3):
        g = Gcs(base + i, target=i + 1)
        hb = g.connect()
        assert hb is not None and hb.get_srcSystem() == i + 1 and hb.get_srcComponent() == 1
        assert (hb.type, hb.autopilot, hb.base_mode & 1) == (M.MAV_TYPE_QUADROTOR, autopilot, 1)
        assert hb.system_status == M.MAV_STATE_STANDBY
        msgs = g.pump(1.5)
        kinds = {m.get_type() for m in msgs}
        assert {"SYS_STATUS", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
                "EXTENDED_SYS_STATE", "SYSTEM_TIME"} <= kinds
        st = g.last["SYS_STATUS"]
        gps = M.MAV_SYS_STATUS_SENSOR_GPS
        assert st.onboard_control_sensors_present & gps and st.onboard_control_sensors_health & gps
        assert st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        assert {m.get_srcSystem() for m in msgs} == {i + 1}
        g.close()


def test_requests_home_version_interval_timesync_and_ftp_nak(sim):
    _, base, _ = sim
    g = Gcs(base)
    g.connect()
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    av = g.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    assert g.wait("HOME_POSITION") is not None
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_UNSUPPORTED
    # 50 Hz LOCAL_POSITION_NED in simulated time (speedup 4 -> ~200 per wall second)
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000).result == 0
    msgs, end = [], time.monotonic() + 20  # collect 60 (simulated rate checked, not wall throughput)
    while len(msgs) <= 60 and time.monotonic() < end:
        msgs += [m for m in g.pump(0.25) if m.get_type() == "LOCAL_POSITION_NED"]
    stamps = [m.time_boot_ms for m in msgs]
    assert len(msgs) > 60 and 15 <= (stamps[-1] - stamps[0]) / (len(stamps) - 1) <= 25
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    g.pump(0.3)
    assert not [m for m in g.pump(0.8) if m.get_type() == "ATTITUDE"]
    g.send(g.mav.timesync_encode(0, 123456789))
    ts = g.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert ts.tc1 > 0
    ftp_open = bytearray(251)
    ftp_open[0:2] = (7).to_bytes(2, "little")
    ftp_open[3] = 4  # OpenFileRO
    g.send(g.mav.file_transfer_protocol_encode(0, 1, 1, ftp_open))
    nak = g.wait("FILE_TRANSFER_PROTOCOL")
    assert nak.payload[3] == 129 and int.from_bytes(bytes(nak.payload[0:2]), "little") == 8
    # legacy stream request switches a group off (interval 0 first: back from connect's
    # explicit interval to the stream's own rate, which the legacy request then sets)
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0).result == 0
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 0, 0))
    g.pump(0.3)
    assert not [m for m in g.pump(0.8) if m.get_type() == "GLOBAL_POSITION_INT"]
    g.close()


def test_arm_takeoff_move_land_disarm(sim):
    _, base, flavour = sim
    g = Gcs(base)
    g.connect()
    # retries of the same command are idempotent
    if flavour == "ardupilot":
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    hb = g.wait("HEARTBEAT", lambda m: m.base_mode & 128)
    assert hb.system_status == M.MAV_STATE_ACTIVE
    alt = 3.0 if flavour == "ardupilot" else math.nan
    if flavour == "px4":
        g.send(g.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 3.0, M.MAV_PARAM_TYPE_REAL32))
        assert g.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 3.0
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, alt).result == 0
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, alt).result == 0
    assert g.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_TAKEOFF) is not None
    lp = g.wait("LOCAL_POSITION_NED", lambda m: m.z < -2.85, timeout_s=10)
    assert lp is not None
    assert g.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR) is not None
    start = g.wait("LOCAL_POSITION_NED")
    # a velocity setpoint east moves the vehicle east
    for k in range(25):
        g.setpoint(VEL_ONLY, vel=(0.0, 0.8, 0.0))
        if k == 8 and flavour == "px4":
            assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0  # OFFBOARD after streaming
        g.pump(0.05)
    end = g.wait("LOCAL_POSITION_NED")
    assert end.y - start.y > 1.0 and abs(end.x - start.x) < 0.3 and abs(end.z - start.z) < 0.3
    assert 0.6 < end.vy <= 1.0 + 1e-6
    hb = g.wait("HEARTBEAT")
    assert hb.custom_mode == (4 if flavour == "ardupilot" else 6 << 16) or "Setpoint timeout: brake and hold" in g.texts
    assert g.command(M.MAV_CMD_NAV_LAND).result == 0
    at_land = g.wait("LOCAL_POSITION_NED")
    assert g.command(M.MAV_CMD_NAV_LAND).result == 0
    assert g.wait("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=10) is not None
    assert g.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND) is not None
    down = g.wait("LOCAL_POSITION_NED")
    # both stacks land where LAND found the vehicle (once it has braked), not where it took off
    assert math.hypot(down.x - at_land.x, down.y - at_land.y) < 0.5, (down, at_land)
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0
    assert "Landed, disarmed" in g.texts
    g.close()


def test_acceleration_and_position_setpoints_and_command_int(sim):
    _, base, flavour = sim
    g = Gcs(base + 1, target=2)
    g.connect()
    assert g.take_off(flavour, 2.0) is not None
    if flavour == "px4":
        for _ in range(10):
            g.setpoint(0x0DF8, pos=(0.0, 0.0, -2.0))
            g.pump(0.05)
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, use_int=True).result == 0
    start = g.wait("LOCAL_POSITION_NED")
    for _ in range(20):
        g.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))  # north acceleration
        g.pump(0.05)
    mid = g.wait("LOCAL_POSITION_NED")
    assert mid.vx > 0.3 and mid.x > start.x
    target = (start.x - 1.0, start.y + 1.0, -2.5)
    for _ in range(60):
        g.setpoint(0x0DF8, pos=target)
        g.pump(0.05)
    end = g.wait("LOCAL_POSITION_NED")
    assert math.dist((end.x, end.y, end.z), target) < 0.25
    g.close()


def test_px4_refuses_offboard_without_setpoint_stream():
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "4")
    try:
        g = Gcs(base)
        g.connect()
        assert g.take_off("px4", 2.0) is not None
        ack = g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
        g.close()
    finally:
        stop(p)


def test_params_list_read_set_and_effect(sim):
    _, base, flavour = sim
    g = Gcs(base)
    g.connect()
    g.send(g.mav.param_request_list_encode(1, 1))
    got = {}
    while True:
        m = g.wait("PARAM_VALUE", timeout_s=1.0)
        if m is None:
            break
        got[m.param_id] = m
    count = next(iter(got.values())).param_count
    assert len(got) == count >= 6
    speed = "WPNAV_SPEED" if flavour == "ardupilot" else "MPC_XY_VEL_MAX"
    new = 50.0 if flavour == "ardupilot" else 0.5  # 0.5 m/s either way
    g.send(g.mav.param_set_encode(1, 1, speed.encode(), new, M.MAV_PARAM_TYPE_REAL32))
    assert g.wait("PARAM_VALUE", lambda m: m.param_id == speed).param_value == pytest.approx(new)
    g.send(g.mav.param_set_encode(1, 1, speed.encode(), float("nan"), M.MAV_PARAM_TYPE_REAL32))
    assert g.wait("PARAM_VALUE", lambda m: m.param_id == speed).param_value == pytest.approx(new)
    g.send(g.mav.param_request_read_encode(1, 1, speed.encode(), -1))
    assert g.wait("PARAM_VALUE", lambda m: m.param_id == speed).param_value == pytest.approx(new)
    # the parameter is real: the vehicle now flies at most 0.5 m/s
    assert g.take_off(flavour, 2.0) is not None
    for k in range(40):
        g.setpoint(VEL_ONLY, vel=(2.0, 0.0, 0.0))
        if k == 8 and flavour == "px4":
            g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        g.pump(0.05)
    lp = g.wait("LOCAL_POSITION_NED")
    assert 0.4 < lp.vx <= 0.5 + 1e-5
    g.close()


def test_failsafes_brake_then_land_on_silence(flavour):
    p, base = start_sitl(1, "--flavour", flavour, "--speedup", "4", "--setpoint-timeout", "1", "--link-timeout", "3")
    try:
        g = Gcs(base)
        g.connect()
        assert g.take_off(flavour, 2.0) is not None
        for k in range(20):
            g.setpoint(VEL_ONLY, vel=(1.0, 0.0, 0.0))
            if k == 8 and flavour == "px4":
                g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            g.pump(0.05)
        # setpoints stop, link stays up: brake and hold
        g.pump(1.5)
        lp = g.wait("LOCAL_POSITION_NED")
        assert math.hypot(lp.vx, lp.vy) < 0.1
        assert "Setpoint timeout: brake and hold" in g.texts
        # the link goes silent: after link_timeout (wall) the vehicle lands
        g.pump(4.0, heartbeat=False)
        msgs = g.pump(3.0, heartbeat=False)
        assert "Failsafe: link lost, landing" in g.texts
        hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
        assert hb.custom_mode == (9 if flavour == "ardupilot" else (4 << 16) | (6 << 24)) or not hb.base_mode & 128
        g.close()
    finally:
        stop(p)


def test_bad_commands_and_setpoints_are_refused_not_fatal(sim):
    _, base, flavour = sim
    g = Gcs(base)
    g.connect()
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0).result != 0  # not armed
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 12345, 77).result == M.MAV_RESULT_DENIED
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, float("nan"), 1000).result == M.MAV_RESULT_DENIED
    assert g.command(31999).result == M.MAV_RESULT_UNSUPPORTED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 7).result == M.MAV_RESULT_DENIED
    # a command for system 9 is not for us: no ACK
    g.send(g.mav.command_long_encode(9, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert g.wait("COMMAND_ACK", timeout_s=0.6) is None
    assert g.wait("HEARTBEAT", lambda m: not m.base_mode & 128) is not None
    assert g.take_off(flavour, 2.0) is not None
    before = g.wait("LOCAL_POSITION_NED")
    for _ in range(10):
        g.setpoint(VEL_ONLY, vel=(float("nan"), float("inf"), 0.0))
        g.pump(0.05)
    after = g.wait("LOCAL_POSITION_NED")
    assert all(map(math.isfinite, (after.x, after.y, after.z))) and math.dist((before.x, before.y), (after.x, after.y)) < 0.2
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_DENIED  # in the air, not forced
    g.close()


def test_fuzz_random_and_mutated_datagrams(sim):
    _, base, flavour = sim
    g = Gcs(base)
    g.connect()
    rnd = random.Random(1234)
    valid = [g.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
             g.mav.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0),
             g.mav.param_set_encode(1, 1, b"WPNAV_SPEED", 1e30, 9),
             g.mav.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 1e12, -5, 0, 0, 0, 0, 0),
             g.mav.param_request_read_encode(1, 1, b"", 30000),
             g.mav.file_transfer_protocol_encode(0, 1, 1, [255] * 251)]
    packed = [m.pack(g.mav) for m in valid]
    for k in range(3000):
        kind = k % 4
        if kind == 0:
            data = bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 300)))
        elif kind == 1:
            data = bytearray(rnd.choice(packed))
            for _ in range(rnd.randint(1, 6)):
                data[rnd.randrange(len(data))] = rnd.getrandbits(8)
            data = bytes(data)
        elif kind == 2:
            data = rnd.choice(packed)[: rnd.randint(1, 20)]
        else:
            data = b"\xfd" + bytes(rnd.getrandbits(8) for _ in range(rnd.randint(8, 280)))
        g.send_raw(data)
        if k % 200 == 0:
            g.pump(0.01)
    # the simulator still serves
    assert g.connect() is not None
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    assert g.wait("LOCAL_POSITION_NED") is not None
    g.close()


def test_acceleration_setpoint_during_the_last_of_the_climb_keeps_the_takeoff_altitude():
    # regression: a first acceleration setpoint sent while the take-off was still finishing
    # inherited the ground as its altitude hold and brought the vehicle down
    p, base = start_sitl(1, "--speedup", "4")
    try:
        g = Gcs(base)
        g.connect()
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0).result == 0
        assert g.wait("LOCAL_POSITION_NED", lambda m: m.z < -2.85, timeout_s=15) is not None
        for _ in range(60):
            g.setpoint(0x0C3F, acc=(0.3, 0.0, 0.0))
            g.pump(0.05)
        lp = g.wait("LOCAL_POSITION_NED")
        assert abs(lp.z + 3.0) < 0.2 and lp.x > 0.2
        g.close()
    finally:
        stop(p)
