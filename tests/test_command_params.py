"""NaN parameters read as the autopilots read them (sitl.command_params), command by command
and flavour by flavour, on a vehicle with no transport: an unused parameter changes nothing
whatever it holds, a NaN with a MAVLink meaning takes it, a non-finite value in a used
parameter with no NaN meaning is DENIED and leaves the vehicle as it was."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from sitl.command_params import COMMANDS, INT32_MAX, markdown_table
from sitl.dynamics import DEFAULT_AIRFRAME
from sitl.vehicle import MavVehicle
from sitl.vehicle_types import Kinematics, VehicleConfig

ROOT = Path(__file__).resolve().parents[1]
NAN, INF = math.nan, math.inf
FLAVOURS = ("ardupilot", "px4")
HOME_AMSL_M = VehicleConfig(sysid=1).home_alt_m


def _kin(pos=(0.0, 0.0, 0.0), yaw=0.3) -> Kinematics:
    return Kinematics(np.array(pos, float), np.zeros(3), np.zeros(3), yaw)


def _vehicle(flavour: str, state: str) -> MavVehicle:
    """A vehicle on the ground (``ground``), armed on the ground in the take-off mode
    (``armed``), or flying (``air``)."""
    v = MavVehicle(VehicleConfig(sysid=1, flavour=flavour, estimator_delay_s=0.0), DEFAULT_AIRFRAME, np.zeros(3),
                   start_wall_s=0.0, unix_epoch_s=0.0)
    v.t_now_s = 1.0
    if state in ("armed", "air"):
        if flavour == "ardupilot":
            _ack(v, M.MAV_CMD_DO_SET_MODE, [1, GUIDED_ARDU, 0, 0, 0, 0, 0])
        assert _ack(v, M.MAV_CMD_COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0]) == M.MAV_RESULT_ACCEPTED
    if state == "air":
        v.landed_state = M.MAV_LANDED_STATE_IN_AIR
        v.takeoff_target_m = None
    return v


GUIDED_ARDU = 4


def _ack(v: MavVehicle, cmd: int, p: list[float], *, kin: Kinematics | None = None, command_int: bool = False) -> int:
    kin = kin or _kin()
    if command_int:
        msg = M.MAVLink_command_int_message(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, cmd, 0, 0, p[0], p[1], p[2], p[3],
                                            int(p[4]), int(p[5]), p[6])
    else:
        msg = M.MAVLink_command_long_message(1, 1, cmd, 0, *p)
    msg._header = M.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    out = v.handle(msg, v.t_now_s, 0.0, kin)
    parser = M.MAVLink(None, 255, 190)
    acks = [m for b in out for m in parser.parse_buffer(b) or [] if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == cmd
    return acks[0].result


def _state(v: MavVehicle) -> tuple:
    return (v.armed, v.mode, v.takeoff_target_m, v.landed_state, round(v.hold_yaw_rad, 6),
            tuple(np.round(v.hold_ned_m, 6)) if v.hold_ned_m is not None else None,
            tuple(sorted(v.interval_override.items())))


# a valid call of each command per flavour, and the state it is valid in
VALID = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: ("ground", {"ardupilot": [1, 0, 0, 0, 0, 0, 0], "px4": [1, 0, 0, 0, 0, 0, 0]}),
    M.MAV_CMD_NAV_TAKEOFF: ("armed", {"ardupilot": [0, 0, 0, 0, 0, 0, 3.0],
                                      "px4": [0, 0, 0, 0, NAN, NAN, HOME_AMSL_M + 3.0]}),  # PX4: AMSL
    M.MAV_CMD_NAV_LAND: ("air", {f: [0, 0, 0, 0, 0, 0, 0] for f in FLAVOURS}),
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: ("air", {f: [0, 0, 0, 0, 0, 0, 0] for f in FLAVOURS}),
    M.MAV_CMD_DO_SET_MODE: ("air", {"ardupilot": [1, 9, 0, 0, 0, 0, 0], "px4": [1, 4, 6, 0, 0, 0, 0]}),  # LAND
    M.MAV_CMD_SET_MESSAGE_INTERVAL: ("ground", {f: [M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000, 0, 0, 0, 0, 0]
                                                for f in FLAVOURS}),
    M.MAV_CMD_REQUEST_MESSAGE: ("ground", {f: [M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0]
                                           for f in FLAVOURS}),
    M.MAV_CMD_GET_HOME_POSITION: ("ground", {f: [0] * 7 for f in FLAVOURS}),
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ("ground", {f: [1, 0, 0, 0, 0, 0, 0] for f in FLAVOURS}),
}


def test_every_handled_command_has_a_valid_call_here():
    assert set(VALID) == set(COMMANDS)


def _cases(kind: str):
    for cmd, spec in COMMANDS.items():
        for f in FLAVOURS:
            used = {p.index for p in spec.used(f)}
            for i in range(1, 8):
                if kind == "unused" and i not in used:
                    yield pytest.param(cmd, f, i, id=f"{spec.name}-{f}-p{i}")
                if kind == "no-nan" and i in used and not next(p for p in spec.used(f) if p.index == i).nan_allowed:
                    yield pytest.param(cmd, f, i, id=f"{spec.name}-{f}-p{i}")
                if kind == "used" and i in used:
                    yield pytest.param(cmd, f, i, id=f"{spec.name}-{f}-p{i}")


@pytest.mark.parametrize("cmd,flavour,index", list(_cases("unused")))
@pytest.mark.parametrize("junk", [NAN, INF, -INF, 12345.0])
def test_an_unused_parameter_changes_nothing(cmd, flavour, index, junk):
    state, calls = VALID[cmd]
    base = list(calls[flavour])
    a, b = _vehicle(flavour, state), _vehicle(flavour, state)
    want = _ack(a, cmd, base)
    assert want == M.MAV_RESULT_ACCEPTED
    p = list(base)
    p[index - 1] = junk
    assert _ack(b, cmd, p) == want
    assert _state(b) == _state(a)


def _assert_denied_and_unchanged(cmd: int, flavour: str, index: int, value: float) -> None:
    """The command's valid call with ``value`` in parameter ``index``: DENIED, the vehicle as it was."""
    state, calls = VALID[cmd]
    v = _vehicle(flavour, state)
    before = _state(v)
    p = list(calls[flavour])
    p[index - 1] = value
    assert _ack(v, cmd, p) == M.MAV_RESULT_DENIED
    assert _state(v) == before


@pytest.mark.parametrize("cmd,flavour,index", list(_cases("no-nan")))
def test_nan_in_a_used_parameter_without_a_meaning_is_denied_and_changes_nothing(cmd, flavour, index):
    _assert_denied_and_unchanged(cmd, flavour, index, NAN)


@pytest.mark.parametrize("cmd,flavour,index", list(_cases("used")))
@pytest.mark.parametrize("inf", [INF, -INF])
def test_infinity_in_a_used_parameter_is_denied(cmd, flavour, index, inf):
    _assert_denied_and_unchanged(cmd, flavour, index, inf)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_arm_with_mavsdk_nan_padding_arms_and_nan_force_is_not_forced(flavour):
    v = _vehicle(flavour, "ground")
    assert _ack(v, M.MAV_CMD_COMPONENT_ARM_DISARM, [1, NAN, NAN, NAN, NAN, NAN, NAN]) == M.MAV_RESULT_ACCEPTED
    assert v.armed
    v.landed_state = M.MAV_LANDED_STATE_IN_AIR  # in the air, a disarm needs the force value
    assert _ack(v, M.MAV_CMD_COMPONENT_ARM_DISARM, [0, NAN, NAN, NAN, NAN, NAN, NAN]) == M.MAV_RESULT_DENIED
    assert v.armed
    assert _ack(v, M.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196, NAN, NAN, NAN, NAN, NAN]) == M.MAV_RESULT_ACCEPTED
    assert not v.armed


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_takeoff_altitude_nan_is_the_takeoff_altitude_parameter(flavour):
    v = _vehicle(flavour, "armed")
    name = "MIS_TAKEOFF_ALT" if flavour == "px4" else "TKOFF_ALT"
    assert v._set_param(name, 7.5)
    kin = _kin((1.0, 2.0, 0.0), yaw=0.7)
    assert _ack(v, M.MAV_CMD_NAV_TAKEOFF, [NAN] * 7, kin=kin) == M.MAV_RESULT_ACCEPTED
    assert v.takeoff_target_m == 7.5
    assert tuple(v.hold_ned_m[:2]) == (1.0, 2.0)           # latitude/longitude NaN: here
    assert v.hold_yaw_rad == pytest.approx(0.7)            # yaw NaN: the current heading


def test_px4_takeoff_turns_to_a_finite_yaw_and_ardupilot_ignores_it():
    px4, ardu = _vehicle("px4", "armed"), _vehicle("ardupilot", "armed")
    kin = _kin(yaw=0.2)
    assert _ack(px4, M.MAV_CMD_NAV_TAKEOFF, [NAN, NAN, NAN, 90.0, NAN, NAN, 3.0], kin=kin) == M.MAV_RESULT_ACCEPTED
    assert px4.hold_yaw_rad == pytest.approx(math.pi / 2)
    assert _ack(ardu, M.MAV_CMD_NAV_TAKEOFF, [NAN, NAN, NAN, 90.0, NAN, NAN, 3.0], kin=kin) == M.MAV_RESULT_ACCEPTED
    assert ardu.hold_yaw_rad == pytest.approx(0.2)


def test_command_int_unset_coordinates_mean_here_and_real_ones_are_read():
    v = _vehicle("px4", "armed")
    kin = _kin((0.5, -0.5, 0.0))
    assert _ack(v, M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, NAN, INT32_MAX, INT32_MAX, HOME_AMSL_M + 3.0], kin=kin,
                command_int=True) == M.MAV_RESULT_ACCEPTED
    assert not v.takeoff_abort and tuple(v.hold_ned_m[:2]) == (0.5, -0.5)
    far = _vehicle("px4", "armed")  # latitude/longitude 0, 0: PX4 reads them literally, a take-off towards there
    assert _ack(far, M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, NAN, 0, 0, HOME_AMSL_M + 3.0], kin=kin, command_int=True) == \
        M.MAV_RESULT_ACCEPTED
    assert far.takeoff_abort


def test_an_unknown_command_is_unsupported_whatever_its_parameters():
    v = _vehicle("px4", "ground")
    assert _ack(v, M.MAV_CMD_DO_SET_SERVO, [NAN, INF, 0, 0, 0, 0, 0]) == M.MAV_RESULT_UNSUPPORTED


def test_the_docs_table_is_the_code_table():
    doc = (ROOT / "docs" / "sitl.md").read_text()
    block = re.search(r"<!-- command-params:begin -->\n(.*?)\n<!-- command-params:end -->", doc, re.S)
    assert block is not None, "docs/sitl.md lost its command-params block"
    assert block.group(1).strip() == markdown_table().strip(), \
        "docs/sitl.md's command table differs from sitl.command_params: paste markdown_table()'s output"


def test_px4_reads_a_finite_takeoff_altitude_as_amsl_and_never_goes_down():
    v = _vehicle("px4", "armed")
    assert _ack(v, M.MAV_CMD_NAV_TAKEOFF, [NAN, NAN, NAN, NAN, NAN, NAN, HOME_AMSL_M + 4.0]) == M.MAV_RESULT_ACCEPTED
    assert v.takeoff_target_m == pytest.approx(4.0) and not v.takeoff_abort
    # 3 m "above home" sent as PX4 reads it, 3 m above sea level: below the vehicle, so it
    # says so and stays (MAVProxy's `long NAV_TAKEOFF ... 3` on the real SIH does the same)
    low = _vehicle("px4", "armed")
    msg = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, NAN, NAN, NAN, NAN, NAN, NAN, 3.0)
    msg._header = M.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    parser = M.MAVLink(None, 255, 190)
    got = [m for b in low.handle(msg, low.t_now_s, 0.0, _kin()) for m in parser.parse_buffer(b) or []]
    assert [m.result for m in got if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    assert "Already higher than takeoff altitude" in [m.text for m in got if m.get_type() == "STATUSTEXT"]
    assert low.takeoff_abort and low.takeoff_target_m == 0.0
