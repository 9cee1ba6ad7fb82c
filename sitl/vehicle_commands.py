"""The MAVLink requests a vehicle answers (a mixin of :class:`sitl.vehicle.MavVehicle`):
COMMAND_LONG/INT (arm/disarm, take-off, land, RTL, DO_SET_MODE, message intervals and requests),
SET_MODE, the parameter protocol and the parameter table behind it, REQUEST_DATA_STREAM, TIMESYNC
and the NAK that turns ground stations away from FTP."""

from __future__ import annotations

import math
from dataclasses import replace

from pymavlink.dialects.v20 import common as mavlink

from .command_params import command_int_params, read_params
from .flavours import (_AIRFRAME_FIELDS, DEFAULT_INTERVALS_S, GUIDED, LAND, NEEDS_POSITION, PX4_TAKEOFF_REACH_M, RTL,
                       STREAM_GROUPS, TAKEOFF, _px4, stream_param_names)
from .vehicle_types import Kinematics, global_to_ned

__all__ = ["CommandsMixin"]

M = mavlink
FORCE_DISARM_MAGIC = 21196
FTP_OPCODE_NAK = 129
FTP_ERR_FILE_NOT_FOUND = 10


class CommandsMixin:
    """Commands, modes and parameters of :class:`sitl.vehicle.MavVehicle`, whose state they use."""

    def _initial_params(self) -> dict[str, float]:
        out = {}
        for name, (fld, scale, _lo, _hi) in self.flavour.params.items():
            if fld.startswith("stream:"):
                out[name] = 0.0  # stock stream rates: nothing until a client asks
                continue
            src = self.airframe if fld in _AIRFRAME_FIELDS else self.cfg
            out[name] = float(getattr(src, fld)) / scale
        return out

    def _set_param(self, name: str, value: float) -> bool:
        spec = self.flavour.params.get(name)
        if spec is None or not math.isfinite(value):
            return False
        fld, scale, lo, hi = spec
        if not lo <= value <= hi:
            return False
        if fld.startswith("stream:"):
            _, port, group = fld.split(":")
            for n in stream_param_names(int(port), group):  # one value, both names
                self.params[n] = float(value)
            self._refresh_streams()
            return True
        if fld == "sysid":
            return value == self.cfg.sysid  # changing identity live would orphan the link
        self.params[name] = float(value)
        si = value * scale
        if fld in _AIRFRAME_FIELDS:
            self.airframe = replace(self.airframe, **{fld: si})
        else:
            try:
                self.cfg = replace(self.cfg, **{fld: si})
            except ValueError:
                self.params[name] = float(getattr(self.cfg, fld)) / scale
                return False
        return True

    def _ack(self, msg, command: int, result: int) -> None:
        if result != M.MAV_RESULT_ACCEPTED:
            self.counters.commands_refused += 1
        self.pending.append(self._pack(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                                   msg.get_srcComponent())))

    def _on_command(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        self.counters.commands += 1
        if msg.get_type() == "COMMAND_INT":
            p = command_int_params(msg)
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        before = len(self.pending)
        # the handler sees only the parameters the command uses, NaN read as MAVLink means it
        refusal, p = read_params(int(msg.command), self.flavour.name, [float(x) for x in p])
        result = refusal if refusal is not None else self._command(int(msg.command), p, t_sim_s, kin)
        self._ack(msg, msg.command, result)
        # the ACK goes first, then whatever the command produced (the requested message)
        self.pending.insert(before, self.pending.pop())

    def _command(self, cmd: int, p: list[float], t_sim_s: float, kin: Kinematics) -> int:
        R = M
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                if self.armed:
                    return R.MAV_RESULT_ACCEPTED  # idempotent under retries
                if not self.armable():
                    if not self.estimator_ready:
                        self._statustext(R.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate"
                                         if self.flavour.name == "ardupilot" else "Arming denied: no position estimate")
                    return R.MAV_RESULT_FAILED
                self.armed = True
                self.hold_ned_m = kin.pos_ned_m.copy()
                self.hold_yaw_rad = kin.yaw_rad
                self._statustext(R.MAV_SEVERITY_INFO, "Armed")
                self.pending.append(self.heartbeat())
                return R.MAV_RESULT_ACCEPTED
            if p[0] == 0:
                if not self.armed:
                    return R.MAV_RESULT_ACCEPTED
                if self.airborne and int(p[1]) != FORCE_DISARM_MAGIC:
                    return R.MAV_RESULT_DENIED
                self.armed, self.takeoff_target_m, self.setpoint = False, None, None
                self.pending.append(self.heartbeat())
                return R.MAV_RESULT_ACCEPTED
            return R.MAV_RESULT_DENIED
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], kin, lat_deg=p[4], lon_deg=p[5], yaw_deg=p[3])
        if cmd == R.MAV_CMD_NAV_LAND:
            if not self.armed:
                return R.MAV_RESULT_DENIED
            self.hold_ned_m = kin.pos_ned_m.copy()
            self._set_mode(LAND, kin)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                return R.MAV_RESULT_DENIED
            self._set_mode(RTL, kin)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_SET_MODE:
            # the gate passed only finite main / sub modes (command_params.COMMANDS)
            custom = _px4(int(p[1]), int(p[2])) if self.flavour.name == "px4" else int(p[1])
            return self._request_mode(custom, t_sim_s, kin)
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in DEFAULT_INTERVALS_S:
                return R.MAV_RESULT_UNSUPPORTED
            if interval_us < -1:
                return R.MAV_RESULT_DENIED
            if interval_us == -1:
                self.interval_override[msg_id] = 0.0
            elif interval_us == 0:
                self.interval_override.pop(msg_id, None)  # back to the flavour's own rate
            else:
                self.interval_override[msg_id] = max(interval_us * 1e-6, 0.002)
            self._refresh_streams()
            self.next_due_s[msg_id] = t_sim_s
            self._next_any_due_s = -math.inf
            return R.MAV_RESULT_ACCEPTED
        if cmd in (R.MAV_CMD_REQUEST_MESSAGE, R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, R.MAV_CMD_GET_HOME_POSITION):
            msg_id = {R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: R.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                      R.MAV_CMD_GET_HOME_POSITION: R.MAVLINK_MSG_ID_HOME_POSITION}.get(cmd, p[0])
            msg = self._message(int(msg_id), t_sim_s, kin)
            if msg is None:
                # known but not available yet (no position estimate, no home): FAILED
                return R.MAV_RESULT_FAILED if int(msg_id) in NEEDS_POSITION else R.MAV_RESULT_UNSUPPORTED
            self.pending.append(self._pack(msg))
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED

    def _takeoff(self, alt_param: float, kin: Kinematics, *, lat_deg: float = math.nan,
                 lon_deg: float = math.nan, yaw_deg: float = math.nan) -> int:
        R = M
        px4 = self.flavour.name == "px4"
        if not self.armed:
            return R.MAV_RESULT_DENIED
        below = False  # PX4: a finite altitude (AMSL) below the vehicle
        if math.isnan(alt_param):
            alt = self.cfg.takeoff_alt_m  # the take-off altitude parameter, above home
        elif px4:
            # PX4's navigator reads param7 as AMSL (COMMAND_INT's frame too) and never goes
            # down: below the vehicle it says so and stays (the real SIH does the same)
            alt = alt_param - self.cfg.home_alt_m
            below = alt < -float(kin.pos_ned_m[2]) + 0.1
            alt = max(alt, 0.5)
        else:
            alt = alt_param
        if not (math.isfinite(alt) and 0.5 <= alt <= 100.0):
            return R.MAV_RESULT_DENIED
        if self.takeoff_target_m is not None:
            if px4 or kin.pos_ned_m[2] > self.home_ned_m[2] - 0.25:
                return R.MAV_RESULT_ACCEPTED  # a retry of the take-off in progress
            return R.MAV_RESULT_FAILED  # ArduCopter: no take-off once off the ground (land_complete false)
        if self.airborne:
            return R.MAV_RESULT_DENIED if px4 else R.MAV_RESULT_FAILED
        if not px4 and self.mode != GUIDED:
            return R.MAV_RESULT_FAILED  # ArduCopter takes off from GUIDED
        self.hold_ned_m = kin.pos_ned_m.copy()
        # PX4 turns to a finite param4 yaw on the way up (NaN: keeps its heading); the
        # gate hands ArduPilot's handler NaN there, as ArduCopter ignores it
        self.hold_yaw_rad = math.radians(yaw_deg) if math.isfinite(yaw_deg) else kin.yaw_rad
        self.takeoff_abort = False
        if below:
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
            self.takeoff_abort = True  # done at once, then disarmed on the ground (auto preflight disarm)
            alt = max(-float(kin.pos_ned_m[2]), 0.0)
        elif px4 and math.isfinite(lat_deg) and math.isfinite(lon_deg):
            # PX4 reads param5/param6 literally: a take-off towards that latitude/longitude
            # (only NaN means "here")
            ne = global_to_ned(self.cfg, lat_deg, lon_deg)
            if math.hypot(*(ne - kin.pos_ned_m[:2])) > PX4_TAKEOFF_REACH_M:
                self.takeoff_abort = True
                alt = 0.5
            else:
                self.hold_ned_m[:2] = ne
        self.takeoff_target_m = float(alt)
        self.landed_state = M.MAV_LANDED_STATE_TAKEOFF
        if px4:
            self._set_mode(TAKEOFF, kin)
        return R.MAV_RESULT_ACCEPTED

    def _request_mode(self, custom: int, t_sim_s: float, kin: Kinematics) -> int:
        mode = self.flavour.mode_from_custom(custom)
        if mode is None:
            return M.MAV_RESULT_DENIED
        if mode == self.mode:
            return M.MAV_RESULT_ACCEPTED
        if mode == GUIDED and self.flavour.name == "px4" and not self.offboard_available(t_sim_s):
            # PX4 (commander's offboardCheck): OFFBOARD is available while the latest offboard
            # setpoint that controls something is younger than COM_OF_LOSS_T; one is enough
            self._statustext(M.MAV_SEVERITY_WARNING, "Switching to Offboard is currently not available")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == TAKEOFF:
            return self._takeoff(float("nan"), kin)
        if mode in (LAND, RTL) and not self.airborne:
            return M.MAV_RESULT_DENIED
        keep_setpoint = self.setpoint if (mode == GUIDED and self.flavour.name == "px4") else None
        self._set_mode(mode, kin)
        if keep_setpoint is not None:
            self.setpoint = keep_setpoint  # PX4 flies the setpoint that was streaming
        return M.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        self._request_mode(int(msg.custom_mode), t_sim_s, kin)

    def _on_param_request_list(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        for i, name in enumerate(self.params):
            self.pending.append(self._param_value(name, i))

    def _param_value(self, name: str, index: int) -> bytes:
        return self._pack(self.mav.param_value_encode(name.encode(), self.params[name], M.MAV_PARAM_TYPE_REAL32,
                                                      len(self.params), index))

    def _on_param_request_read(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        names = list(self.params)
        name = _param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self.pending.append(self._param_value(names[msg.param_index], msg.param_index))
        elif name in self.params:
            self.pending.append(self._param_value(name, names.index(name)))

    def _on_param_set(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            return  # both stacks stay silent on unknown names; the client times out
        if not self._set_param(name, float(msg.param_value)):
            self._statustext(M.MAV_SEVERITY_WARNING, f"Param {name} out of range")
        self.pending.append(self._param_value(name, list(self.params).index(name)))

    def _on_request_data_stream(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        sid = msg.req_stream_id
        groups = [g for g, (gid, _ids) in STREAM_GROUPS.items() if sid in (gid, M.MAV_DATA_STREAM_ALL)]
        rate = 0.0 if msg.start_stop == 0 else float(min(msg.req_message_rate, 50))
        for g in groups:
            if self.flavour.name == "ardupilot":
                # ArduPilot sets the port's stream-rate parameter of the group
                for n in stream_param_names(self.cfg.serial_port, g):
                    self.params[n] = rate
            else:
                for msg_id in STREAM_GROUPS[g][1]:
                    self.interval_override[msg_id] = 1.0 / rate if rate > 0 else 0.0
        self._refresh_streams()

    def _on_timesync(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        if msg.tc1 == 0:
            self.pending.append(self._pack(self.mav.timesync_encode(int(t_sim_s * 1e9), msg.ts1)))

    def _on_ftp(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        # NAK every FTP request at once, so ground stations fall back to the PARAM protocol
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little") if len(req) >= 2 else 0
        session = req[2] if len(req) > 2 else 0
        req_opcode = req[3] if len(req) > 3 else 0
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2], reply[3], reply[4], reply[5] = session, FTP_OPCODE_NAK, 1, req_opcode
        reply[12] = FTP_ERR_FILE_NOT_FOUND
        self.pending.append(self._pack(self.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(),
                                                                              msg.get_srcComponent(), reply)))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]
