"""Flight logic of a vehicle (a mixin of :class:`sitl.vehicle.MavVehicle`): mode changes, the
setpoint a controller streams (SET_POSITION_TARGET_LOCAL_NED; PX4's offboard availability), the
row of setpoints it flies each physics step through take-off, hold, land and RTL, and the
setpoint-timeout (brake) and link-loss (land) failsafes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .authorise import settle_disarmed
from .dynamics import MODE_ACCEL, MODE_IDLE, MODE_POSITION, MODE_VELOCITY
from .flavours import BRAKE, GUIDED, HOLD, LAND, RTL, TAKEOFF
from .vehicle_types import ControlRow, Kinematics

__all__ = ["FlightMixin"]

M = mavlink


@dataclass
class _Setpoint:
    kind: int               # MODE_POSITION / MODE_VELOCITY / MODE_ACCEL
    vec_ned: np.ndarray     # position, velocity or acceleration, NED
    z_hold_m: float         # altitude to hold when z is not commanded
    yaw_rad: float | None
    t_sim_s: float
    hold_z: bool = False    # PX4 per-axis setpoint: altitude from z_hold_m, not from the vector


class FlightMixin:
    """Setpoints, phases and failsafes of :class:`sitl.vehicle.MavVehicle`, whose state they use."""

    def _set_mode(self, mode: str, kin: Kinematics) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self.braking = False
        if mode == LAND:  # both stacks land where the mode found the vehicle, not at an older hold point
            self.hold_ned_m = kin.pos_ned_m.copy()
        if mode in (HOLD, BRAKE) or (mode == GUIDED and self.setpoint is None):
            self.hold_ned_m = kin.pos_ned_m.copy()
            self.hold_yaw_rad = kin.yaw_rad
        if mode == GUIDED:
            self.setpoint = None  # a fresh GUIDED/OFFBOARD session starts from a hold
            self.hold_ned_m = kin.pos_ned_m.copy()
        if mode in (LAND, RTL) and self.airborne:
            self.landed_state = M.MAV_LANDED_STATE_LANDING if mode == LAND else M.MAV_LANDED_STATE_IN_AIR
        self.pending.append(self.heartbeat())  # clients read the new mode from the next heartbeat

    # ---- flight logic ----------------------------------------------------------------------

    def armable(self) -> bool:
        return self.estimator_ready and not self.armed and not self.airborne and self.mode not in (LAND, RTL)

    def control(self, t_sim_s: float, now_wall_s: float, kin: Kinematics) -> ControlRow:
        """This vehicle's setpoint row for the next physics step; runs failsafes and phases."""
        self.t_now_s = t_sim_s
        z = np.zeros(3)
        if not self.armed:
            settle_disarmed(self, float(kin.pos_ned_m[2]))  # a forced disarm must not leave it "airborne" for good
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        self._failsafes(t_sim_s, now_wall_s, kin)
        if self.landed_state == M.MAV_LANDED_STATE_ON_GROUND and self.takeoff_target_m is None:
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        if self.takeoff_target_m is not None:
            target = np.array([self.hold_ned_m[0], self.hold_ned_m[1], -self.takeoff_target_m])
            if abs(kin.pos_ned_m[2] - target[2]) < 0.1:
                self.takeoff_target_m = None
                self.landed_state = M.MAV_LANDED_STATE_IN_AIR
                self.hold_ned_m = target
                if self.takeoff_abort:
                    self.hold_ned_m = kin.pos_ned_m.copy()
                    self._set_mode(LAND, kin)  # sinks back; disarmed on the ground
                    return self._descend_or_return(kin)
                if self.mode == TAKEOFF:
                    self._set_mode(HOLD, kin)
                self._statustext(M.MAV_SEVERITY_INFO, "Takeoff complete")
            return ControlRow(MODE_POSITION, target, z, z.copy(), self.hold_yaw_rad)
        if self.mode in (LAND, RTL):
            return self._descend_or_return(kin)
        if self.mode == GUIDED and self.setpoint is not None and not self.braking:
            sp = self.setpoint
            yaw = self.hold_yaw_rad if sp.yaw_rad is None else sp.yaw_rad
            pos = np.array([kin.pos_ned_m[0], kin.pos_ned_m[1], sp.z_hold_m])
            if sp.kind == MODE_POSITION:
                return ControlRow(MODE_POSITION, sp.vec_ned.copy(), z, z.copy(), yaw)
            if sp.kind == MODE_VELOCITY:
                vel = sp.vec_ned.copy()
                if sp.hold_z:
                    vel[2] = (sp.z_hold_m - kin.pos_ned_m[2]) * self.airframe.pos_gain_per_s
                return ControlRow(MODE_VELOCITY, pos, vel, z.copy(), yaw)
            return ControlRow(MODE_ACCEL, pos, z, sp.vec_ned.copy(), yaw)
        return ControlRow(MODE_POSITION, self.hold_ned_m.copy(), z, z.copy(), self.hold_yaw_rad)

    def _descend_or_return(self, kin: Kinematics) -> ControlRow:
        z = np.zeros(3)
        if self.mode == RTL:
            home = np.array([self.home_ned_m[0], self.home_ned_m[1], min(kin.pos_ned_m[2], -2.0)])
            if np.hypot(*(kin.pos_ned_m[:2] - home[:2])) > 0.3:
                return ControlRow(MODE_POSITION, home, z, z.copy(), self.hold_yaw_rad)
            self.hold_ned_m = home
            self.landed_state = M.MAV_LANDED_STATE_LANDING
        if kin.pos_ned_m[2] > -0.05:  # touchdown: both stacks disarm after landing
            self.landed_state = M.MAV_LANDED_STATE_ON_GROUND
            self.armed = False
            self.setpoint = None
            self._statustext(M.MAV_SEVERITY_INFO, "Disarmed by auto preflight disarming" if self.takeoff_abort
                             else "Landed, disarmed")
            self.takeoff_abort = False
            self.pending.append(self.heartbeat())
            return ControlRow(MODE_IDLE, kin.pos_ned_m.copy(), z, z.copy(), kin.yaw_rad)
        self.landed_state = M.MAV_LANDED_STATE_LANDING
        vel = np.array([0.0, 0.0, self.airframe.max_descent_m_s])
        pos = np.array([self.hold_ned_m[0], self.hold_ned_m[1], 0.0])
        # horizontal position hold while descending: velocity from the position error
        vel[:2] = (pos[:2] - kin.pos_ned_m[:2]) * self.airframe.pos_gain_per_s
        return ControlRow(MODE_VELOCITY, pos, vel, z, self.hold_yaw_rad)

    def _failsafes(self, t_sim_s: float, now_wall_s: float, kin: Kinematics) -> None:
        if not self.airborne or self.mode in (LAND, RTL):
            return
        if self.last_heard_wall_s is not None and now_wall_s - self.last_heard_wall_s > self.cfg.link_timeout_s:
            self.counters.failsafe_land += 1
            self.hold_ned_m = kin.pos_ned_m.copy()
            self._statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe: link lost, landing")
            self._set_mode(LAND, kin)
            return
        sp = self.setpoint
        if self.mode == GUIDED and sp is not None and not self.braking and t_sim_s - sp.t_sim_s > self.cfg.setpoint_timeout_s:
            self.counters.failsafe_brake += 1
            self.hold_ned_m = kin.pos_ned_m.copy()
            self.hold_ned_m[2] = sp.z_hold_m if sp.kind != MODE_POSITION else sp.vec_ned[2]
            self.hold_yaw_rad = kin.yaw_rad
            self._statustext(M.MAV_SEVERITY_WARNING, "Setpoint timeout: brake and hold")
            if self.flavour.name == "px4":
                self._set_mode(HOLD, kin)  # PX4 leaves OFFBOARD on setpoint loss
            else:
                self.braking = True        # ArduPilot stays in GUIDED and stops

    # ---- setpoints ---------------------------------------------------------------------------

    def offboard_available(self, t_sim_s: float) -> bool:
        t = self.last_offboard_sp_s
        return t is not None and t_sim_s - t <= self.cfg.setpoint_timeout_s

    def _on_setpoint(self, msg, t_sim_s: float, kin: Kinematics) -> None:
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED) or mask & 512:
            self.counters.bad_setpoints += 1  # other frames, and force setpoints, are not supported
            return
        pos_used, vel_used, acc_used = (mask & 0x7) != 0x7, (mask & 0x38) != 0x38, (mask & 0x1C0) != 0x1C0
        z_only = None
        if self.flavour.name == "px4" and (mask & 0x3) == 0x3 and not mask & 0x4 and (vel_used or acc_used):
            # PX4 takes each axis on its own (NaN where ignored): north/east from the velocity or
            # acceleration, altitude from z. ArduPilot takes position as all three or none.
            z_only, pos_used = float(msg.z), False
        if pos_used:
            kind, vec = MODE_POSITION, np.array([msg.x, msg.y, msg.z], np.float64)
        elif vel_used:
            kind, vec = MODE_VELOCITY, np.array([msg.vx, msg.vy, msg.vz], np.float64)
        elif acc_used:
            kind, vec = MODE_ACCEL, np.array([msg.afx, msg.afy, msg.afz], np.float64)
        else:
            kind, vec = None, None
        yaw = None if mask & 1024 else float(msg.yaw)
        if (vec is not None and not all(map(math.isfinite, vec))) or (yaw is not None and not math.isfinite(yaw)):
            self.counters.bad_setpoints += 1
            return
        if kind is not None or yaw is not None:
            self.last_offboard_sp_s = t_sim_s
        if kind is None:
            if self.setpoint is not None and yaw is not None:
                self.setpoint.yaw_rad, self.setpoint.t_sim_s = yaw, t_sim_s
            return
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            c, s = math.cos(kin.yaw_rad), math.sin(kin.yaw_rad)
            vec = np.array([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2]])
        if kind == MODE_POSITION and frame != M.MAV_FRAME_LOCAL_NED:
            vec = vec + kin.pos_ned_m
        if self.setpoint is not None:
            z_hold = self.setpoint.z_hold_m
        elif self.takeoff_target_m is not None:
            z_hold = -self.takeoff_target_m  # a setpoint during the climb: hold the take-off altitude
        else:
            z_hold = float(kin.pos_ned_m[2])  # velocity/acceleration setpoints keep the current altitude
        if kind == MODE_POSITION:
            z_hold = float(vec[2])
        if z_only is not None:
            if not math.isfinite(z_only):
                self.counters.bad_setpoints += 1
                return
            z_hold = z_only
        if self.flavour.name == "ardupilot" and (self.mode != GUIDED or not self.armed):
            return  # ArduPilot ignores guided setpoints outside GUIDED
        self.setpoint = _Setpoint(kind, vec, z_hold, yaw, t_sim_s, hold_z=z_only is not None)
        if self.braking:
            self.braking = False
            self._statustext(M.MAV_SEVERITY_INFO, "Setpoint stream resumed")
