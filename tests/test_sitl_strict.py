"""sitl as strict as the real autopilots (issue 14): what a stock ArduCopter streams unasked,
stream-rate parameters per port in both name generations, the estimator's start-up, NAV_TAKEOFF
refused in the air, PX4's literal take-off latitude/longitude and its OFFBOARD rule
(COM_OF_LOSS_T decides entry and loss). Real UDP, real pymavlink, the simulator as a process."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from tests.mav_client import Gcs, start_sitl, stop

NAN = math.nan
LPN = "LOCAL_POSITION_NED"
OFFBOARD = 6 << 16


def _types(msgs) -> set[str]:
    return {m.get_type() for m in msgs}


def _param(g: Gcs, name: str, value: float | None = None) -> float | None:
    if value is None:
        g.send(g.mav.param_request_read_encode(1, 1, name.encode(), -1))
    else:
        g.send(g.mav.param_set_encode(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32))
    m = g.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s=2.0)
    return None if m is None else m.param_value


def test_stock_ardupilot_streams_nothing_unasked_until_its_stream_rates_are_set():
    p, base = start_sitl(1, "--speedup", "4")
    try:
        g = Gcs(base)
        assert g.connect(streams=False) is not None
        seen = _types(g.pump(1.5))
        assert seen <= {"HEARTBEAT", "HOME_POSITION", "TIMESYNC"}, seen
        # SERIAL2's rates, current name; the old name is the same parameter
        assert _param(g, "MAV3_POSITION", 10.0) == 10.0
        assert _param(g, "SR2_POSITION") == 10.0
        assert LPN in _types(g.pump(1.0))
        # another port's rate does not feed this link
        assert _param(g, "SR0_EXTRA1", 10.0) == 10.0
        assert "ATTITUDE" not in _types(g.pump(1.0))
        # the old name on this port
        assert _param(g, "SR2_EXTRA1", 4.0) == 4.0 and _param(g, "MAV3_EXTRA1") == 4.0
        assert "ATTITUDE" in _types(g.pump(1.0))
        # REQUEST_DATA_STREAM sets the port's rate too
        g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1))
        assert g.wait("SYS_STATUS", timeout_s=3.0) is not None
        assert _param(g, "MAV3_EXT_STAT") == 2.0
        g.close()
    finally:
        stop(p)


def test_estimator_start_up_gates_position_health_and_arming():
    p, base = start_sitl(1, "--estimator-delay", "6", "--speedup", "2")
    try:
        g = Gcs(base)
        g.connect()  # asks for every stream
        st = g.wait("SYS_STATUS", timeout_s=3.0)
        assert st is not None and not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
        assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        assert LPN not in _types(g.pump(0.5))
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == 0
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_FAILED
        assert any("Need Position Estimate" in t for t in g.texts)
        lp = g.wait(LPN, timeout_s=10.0)
        assert lp is not None and lp.time_boot_ms >= 6000
        st = g.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK,
                    timeout_s=3.0)
        assert st is not None and st.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        g.close()
    finally:
        stop(p)


def test_ardupilot_refuses_take_off_in_the_air():
    p, base = start_sitl(1, "--speedup", "4")
    try:
        g = Gcs(base)
        g.connect()
        assert g.take_off("ardupilot", 2.0) is not None
        assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 4.0).result == M.MAV_RESULT_FAILED
        g.close()
    finally:
        stop(p)


def test_px4_reads_takeoff_latitude_longitude_literally():
    """0, 0 is latitude 0, longitude 0: the vehicle rises ~0.5 m, sinks back and is disarmed
    (as PX4 SIH SITL did with the agent's old zeros); NaN is "here"."""
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "4")
    try:
        g = Gcs(base)
        g.connect()
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, NAN).result == 0
        assert g.wait("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=15.0) is not None
        top = min(m.z for m in g.backlog + g.pump(0.2) if m.get_type() == LPN)
        assert any("Disarmed by auto preflight disarming" in t for t in g.texts)
        assert top > -0.7
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3).result == 0  # out of LAND (HOLD) to arm again
        assert g.take_off("px4", 2.0) is not None  # NaN latitude/longitude: here
        g.close()
    finally:
        stop(p)


def _offboard_session(g: Gcs) -> None:
    g.connect()
    assert g.take_off("px4", 2.0) is not None


def test_px4_offboard_one_setpoint_then_the_mode_request_is_enough():
    """What the SDKs' offboard examples do: one setpoint, then DO_SET_MODE OFFBOARD. Accepted
    within 1 s of simulated time after the first setpoint. Real time: COM_OF_LOSS_T (1 s) must
    not pass between two setpoints on a loaded machine."""
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "1")
    try:
        g = Gcs(base)
        _offboard_session(g)
        t0 = g.wait(LPN, fresh=True).time_boot_ms
        g.setpoint(0x0DC7, vel=(0.5, 0.0, 0.0))
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
        hb = g.wait("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD, timeout_s=2.0)
        t1 = g.wait(LPN, fresh=True).time_boot_ms
        assert hb is not None and (t1 - t0) < 1000 + 200  # one telemetry period of slack
        for _ in range(40):  # the stream continues: the vehicle flies it
            g.setpoint(0x0DC7, vel=(0.5, 0.0, 0.0))
            g.pump(0.05)
        assert g.wait(LPN).vx > 0.3
        g.close()
    finally:
        stop(p)


def test_px4_offboard_refused_without_any_setpoint_and_lost_after_com_of_loss_t():
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "1")
    try:
        g = Gcs(base)
        _offboard_session(g)
        # SET_MODE (the message, no ACK) with no setpoint ever: the mode does not change
        g.send(g.mav.set_mode_encode(1, 1, OFFBOARD))
        g.pump(0.5)
        assert g.wait("HEARTBEAT", fresh=True).custom_mode != OFFBOARD
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_TEMPORARILY_REJECTED
        # COM_OF_LOSS_T governs entry and loss
        assert _param(g, "COM_OF_LOSS_T", 2.0) == 2.0
        g.setpoint(0x0DC7, vel=(0.0, 0.0, 0.0))
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
        t_last = g.wait(LPN, fresh=True).time_boot_ms
        hold = (4 << 16) | (3 << 24)
        hb = g.wait("HEARTBEAT", lambda m: m.custom_mode == hold, timeout_s=6.0)
        t_hold = g.wait(LPN, fresh=True).time_boot_ms
        assert hb is not None and 2000 - 300 <= t_hold - t_last
        g.close()
    finally:
        stop(p)


@pytest.mark.parametrize("mask", [0x0D3B, 0x0DE3])
def test_px4_takes_each_setpoint_axis_on_its_own(mask):
    """North/east acceleration (0x0D3B) or velocity (0x0DE3) with the altitude as a z position,
    as the agent sends PX4: the vehicle flies north and goes to the commanded altitude.
    Real time: COM_OF_LOSS_T (1 s) must not pass between two setpoints on a loaded machine."""
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "1")
    try:
        g = Gcs(base)
        _offboard_session(g)
        g.setpoint(mask, pos=(0.0, 0.0, -3.0), vel=(0.6, 0.0, 0.0), acc=(1.0, 0.0, 0.0))
        assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == M.MAV_RESULT_ACCEPTED
        for _ in range(60):
            g.setpoint(mask, pos=(0.0, 0.0, -3.0), vel=(0.6, 0.0, 0.0), acc=(1.0, 0.0, 0.0))
            g.pump(0.05)
        lp = g.wait(LPN, fresh=True)
        assert lp.vx > 0.3 and abs(lp.z + 3.0) < 0.3
        g.close()
    finally:
        stop(p)
