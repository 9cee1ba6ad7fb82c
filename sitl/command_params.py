"""What each command the simulator handles reads from its seven parameters, and what a NaN
there means: the one table that the command gate, the handlers and ``docs/sitl.md`` follow.

MAVLink's rule (common.xml, MAV_CMD): NaN in a float parameter, and INT32_MAX in COMMAND_INT's
integer ``x`` / ``y``, mark a parameter left at its default ("use the current yaw / position").
Clients lean on it: MAVSDK sends every parameter it does not set as NaN (ARM_DISARM with
params 2-7 NaN, NAV_TAKEOFF with all seven NaN on PX4, SET_MESSAGE_INTERVAL with params 3-7
NaN). The autopilots read it so, parameter by parameter:

- a parameter the command does not use is ignored, whatever it holds (NaN, inf, anything);
- a used parameter that MAVLink (or the flavour's firmware) gives a NaN meaning takes that
  meaning: ARM_DISARM's force field NaN is "not forced" (PX4 and ArduPilot both compare it
  with 21196); NAV_TAKEOFF's altitude NaN is the take-off altitude parameter (PX4's
  MIS_TAKEOFF_ALT), and on PX4 its yaw NaN the current heading and its latitude/longitude
  NaN "here" (a finite PX4 altitude is AMSL, as its navigator reads it);
- a non-finite value in a used parameter with no NaN meaning is refused with
  MAV_RESULT_DENIED before the handler runs, and so is +-inf anywhere it is used.

Which parameters are used differs by flavour where the firmware differs: ArduCopter's
NAV_TAKEOFF reads only the altitude (its source marks yaw, latitude and longitude "not
supported"), PX4's reads yaw, latitude, longitude and altitude; PX4's DO_SET_MODE reads a
sub mode in param3, ArduPilot's does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as M

__all__ = ["CommandSpec", "Param", "COMMANDS", "INT32_MAX", "read_params", "command_int_params", "markdown_table"]

INT32_MAX = 2**31 - 1
"""COMMAND_INT's "unset" value for its integer parameters x (param5) and y (param6)."""

FLAVOURS = ("ardupilot", "px4")


@dataclass(frozen=True)
class Param:
    """One used parameter: its index (1-7, as MAVLink numbers them), what it is, and what NaN
    means there (``nan_value``: the value the handler sees instead; ``nan_keep``: the handler
    reads NaN itself; neither: NaN is refused)."""

    index: int
    meaning: str
    nan_rule: str = ""
    nan_value: float | None = None
    nan_keep: bool = False
    flavours: tuple[str, ...] = FLAVOURS

    @property
    def nan_allowed(self) -> bool:
        return self.nan_keep or self.nan_value is not None


@dataclass(frozen=True)
class CommandSpec:
    name: str
    params: tuple[Param, ...] = ()
    note: str = ""

    def used(self, flavour: str) -> tuple[Param, ...]:
        return tuple(p for p in self.params if flavour in p.flavours)


COMMANDS: dict[int, CommandSpec] = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: CommandSpec("COMPONENT_ARM_DISARM", (
        Param(1, "1 arm, 0 disarm"),
        Param(2, "21196 forces a disarm in flight", "not forced", nan_value=0.0),
    )),
    M.MAV_CMD_NAV_TAKEOFF: CommandSpec("NAV_TAKEOFF", (
        Param(4, "yaw (deg)", "current heading", nan_keep=True, flavours=("px4",)),
        Param(5, "latitude (deg)", "here (with param6)", nan_keep=True, flavours=("px4",)),
        Param(6, "longitude (deg)", "here (with param5)", nan_keep=True, flavours=("px4",)),
        Param(7, "altitude above home (m)", "TKOFF_ALT", nan_keep=True, flavours=("ardupilot",)),
        Param(7, "altitude AMSL (m; below the vehicle: stays, 'Already higher than takeoff altitude')",
              "MIS_TAKEOFF_ALT above home", nan_keep=True, flavours=("px4",)),
    ), "ArduCopter takes off from GUIDED only; PX4 switches to TAKEOFF itself"),
    M.MAV_CMD_NAV_LAND: CommandSpec("NAV_LAND", (), "lands where it is, as PX4 does ('Landing at current position')"),
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: CommandSpec("NAV_RETURN_TO_LAUNCH"),
    M.MAV_CMD_DO_SET_MODE: CommandSpec("DO_SET_MODE", (
        Param(1, "base mode (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)"),
        Param(2, "custom mode", flavours=("ardupilot",)),
        Param(2, "main mode", flavours=("px4",)),
        Param(3, "sub mode", flavours=("px4",)),
    )),
    M.MAV_CMD_SET_MESSAGE_INTERVAL: CommandSpec("SET_MESSAGE_INTERVAL", (
        Param(1, "message id"),
        Param(2, "interval (us; -1 off, 0 default)"),
    ), "streams go to every peer, whatever the response target"),
    M.MAV_CMD_REQUEST_MESSAGE: CommandSpec("REQUEST_MESSAGE", (
        Param(1, "message id"),
    ), "the answer goes to the sender"),
    M.MAV_CMD_GET_HOME_POSITION: CommandSpec("GET_HOME_POSITION"),
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: CommandSpec("REQUEST_AUTOPILOT_CAPABILITIES", (),
                                                          "answers AUTOPILOT_VERSION whatever param1 holds"),
}


def read_params(cmd: int, flavour: str, params: list[float]) -> tuple[int | None, list[float]]:
    """``(refusal, params)``: MAV_RESULT_DENIED and the input where a used parameter is
    non-finite with no NaN meaning (or infinite); else None and the parameters as the handler
    reads them (unused ones NaN, NaN-with-a-value replaced by that value). Commands not in
    :data:`COMMANDS` pass unchanged: the handler answers UNSUPPORTED."""
    spec = COMMANDS.get(cmd)
    if spec is None:
        return None, list(params)
    out = [math.nan] * 7
    for p in spec.used(flavour):
        v = float(params[p.index - 1])
        if math.isinf(v) or (math.isnan(v) and not p.nan_allowed):
            return M.MAV_RESULT_DENIED, list(params)
        if math.isnan(v) and p.nan_value is not None:
            v = p.nan_value
        out[p.index - 1] = v
    return None, out


def command_int_params(msg) -> list[float]:
    """COMMAND_INT's seven parameters as COMMAND_LONG carries them: x / y (degrees E7 for the
    global commands handled here) in degrees, INT32_MAX ("unset") as NaN."""
    xy = [math.nan if v == INT32_MAX else v * 1e-7 for v in (msg.x, msg.y)]
    return [msg.param1, msg.param2, msg.param3, msg.param4, *xy, msg.z]


def markdown_table() -> str:
    """The table ``docs/sitl.md`` holds (a test keeps the two equal)."""
    rows = ["| command | flavour | used parameters | NaN there means | not used: any value ignored | note |",
            "|---|---|---|---|---|---|"]
    for spec in COMMANDS.values():
        by_flavour = {f: spec.used(f) for f in FLAVOURS}
        same = [(p.index, p.meaning, p.nan_rule) for p in by_flavour["ardupilot"]] == \
            [(p.index, p.meaning, p.nan_rule) for p in by_flavour["px4"]]
        for flavour, used in ([("both", by_flavour["px4"])] if same else list(by_flavour.items())):
            used_txt = "; ".join(f"{p.index}: {p.meaning}" for p in used) or "none"
            nan_txt = "; ".join(f"{p.index}: {p.nan_rule if p.nan_allowed else 'DENIED'}" for p in used) or "-"
            idx = {p.index for p in used}
            unused = ", ".join(str(i) for i in range(1, 8) if i not in idx) or "-"
            rows.append(f"| {spec.name} | {flavour} | {used_txt} | {nan_txt} | {unused} | {spec.note or '-'} |")
    return "\n".join(rows)
