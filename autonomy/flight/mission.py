"""The agent's mission phases around the formation flight: wait for the autopilot, take off (or
take over a vehicle already flying in GUIDED/OFFBOARD), engage the offboard mode, land.

:class:`MissionPhases` is a part of :class:`autonomy.flight.agent.Agent` (a mixin: it uses the
agent's ``cfg``, ``stop_requested``, ``in_control``, ``ground_z``, ``_event`` and ``_log``).
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as M

from .autopilot import AutopilotLink
from .config import POS_ONLY, PX4_AUTO_LOITER, AgentError

__all__ = ["MissionPhases"]

SETTLE_ALT_M = 0.1
"""Take-off is done once the altitude stays this close to the flight altitude..."""
SETTLE_VZ_M_S = 0.2
"""...with the vertical speed below this..."""
SETTLE_S = 1.0
"""...for this long (autopilot time)."""
SETTLE_TIMEOUT_S = 30.0


class MissionPhases:
    """Bring-up and landing, each flavour with its own conventions (ArduPilot, PX4)."""

    def _wait_heartbeat(self, ap: AutopilotLink) -> None:
        end = time.monotonic() + self.cfg.heartbeat_timeout_s
        while ap.flavour is None:
            if time.monotonic() > end:
                raise AgentError(f"no heartbeat from system {ap.target} on {self.cfg.autopilot} within "
                                 f"{self.cfg.heartbeat_timeout_s:.0f} s: check the connection string, baud and system id")
            ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt

    def _waiting_for(self, ap: AutopilotLink, *, prearm: bool) -> list[str]:
        what = []
        if ap.pos is None:
            what.append("LOCAL_POSITION_NED (the estimator has no position yet, or the autopilot ignores the "
                        "stream requests: set its stream rates, e.g. MAVn_POSITION / SRn_POSITION)")
        if ap.missing_streams(1e9).count(M.MAVLINK_MSG_ID_SYS_STATUS):
            what.append("SYS_STATUS")
        elif prearm and not ap.gps_ok:
            what.append("GPS health in SYS_STATUS")
        elif prearm and not ap.prearm_ok:
            what.append("the pre-arm checks (SYS_STATUS pre-arm bit)")
        return what

    def _wait_ready(self, ap: AutopilotLink) -> None:
        """Position estimate, health and (unless armed already) the pre-arm checks, with a
        generous timeout and a progress line every 10 s saying what is still awaited."""
        t0 = time.monotonic()
        end, next_note = t0 + self.cfg.ready_timeout_s, t0 + 10.0
        if ap.flavour == "ardupilot" and self.cfg.setpoint == "accel":
            ap.request_param("GUID_OPTIONS")  # answered while we wait: _check_guided_accel reads it
        while True:
            msgs = ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt
            waiting = self._waiting_for(ap, prearm=not ap.armed)
            if not waiting:
                # EXTENDED_SYS_STATE (landed state) is wanted but optional: give it a moment
                if ap.landed_state is not None or time.monotonic() - t0 > 3.0:
                    return
            now = time.monotonic()
            if now > end:
                raise AgentError(f"autopilot not ready within {self.cfg.ready_timeout_s:.0f} s: waiting for "
                                 + "; ".join(waiting or ["EXTENDED_SYS_STATE"]) + " (--ready-timeout sets the wait)")
            if now >= next_note and waiting:
                next_note = now + 10.0
                self._event(ap.t_boot_s, f"waiting for {'; '.join(waiting)} ({now - t0:.0f} s)")
            if msgs:
                ap.heartbeat()  # in lockstep SITL, answers the step so that simulated time moves on

    GUIDED_NO_VEL_STAB = 1 << 5
    """ArduCopter GUID_OPTIONS bit 5, DoNotStabilizeVelocityXY (sitl/params/companion_accel.parm)."""

    def _check_guided_accel(self, ap: AutopilotLink) -> None:
        """Warn where an ArduCopter would integrate the acceleration setpoints into its own velocity
        loop (GUID_OPTIONS without bit 5): the vehicle then answers ~0.4 s late and overshoots, which the
        policy was not trained for. Changing a real autopilot's parameters is its operator's call: this
        only reads them (asked for in :meth:`_wait_ready`, so nothing waits here). No answer (sitl,
        which flies accelerations as given) says nothing."""
        opts = ap.params.get("GUID_OPTIONS")
        if opts is not None and not int(opts) & self.GUIDED_NO_VEL_STAB:
            self._event(ap.t_boot_s, f"GUID_OPTIONS is {int(opts)}: without bit 5 (32, DoNotStabilizeVelocityXY) "
                                     "GUIDED integrates our acceleration setpoints into a second velocity loop and "
                                     "answers late; load sitl/params/companion_accel.parm or fly --setpoint velocity",
                        "WARN")

    def _climbing(self, ap: AutopilotLink, z0: float) -> bool:
        return ap.landed_state in (M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_IN_AIR) or (
            ap.pos is not None and ap.pos[2] < z0 - 0.3)

    def _take_off(self, ap: AutopilotLink) -> None:
        """Arm, take off with the autopilot's own take-off, then hold the flight altitude in
        GUIDED/OFFBOARD until it has settled there (:meth:`_settle`): the formation flight
        starts at its altitude, not on the tail of the climb."""
        alt_ok = True
        if ap.flavour == "px4":
            # PX4 climbs to MIS_TAKEOFF_ALT above home (NAV_TAKEOFF's altitude is AMSL): set it
            # before arming and wait for its echo, so that the take-off never reads the old value
            alt_ok = ap.set_param("MIS_TAKEOFF_ALT", self.cfg.altitude_m)
        if ap.flavour == "ardupilot" and self.cfg.setpoint == "accel":
            self._check_guided_accel(ap)
        if ap.flavour == "ardupilot" and ap.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
            raise AgentError("autopilot refused GUIDED mode")
        if ap.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            raise AgentError("autopilot refused to arm: " + (ap.texts[-1] if ap.texts else "no reason given"))
        self.in_control = True  # from here on, a stop or an error lands the vehicle
        alt = self.cfg.altitude_m if ap.flavour == "ardupilot" else math.nan
        z0 = float(ap.pos[2])
        self.ground_z = z0  # altitudes are above the take-off point (PX4's local origin sits off the ground)
        self._log({"t_s": round(ap.t_boot_s, 3), "ground_z_m": round(z0, 3),
                   "target_z_m": round(z0 - self.cfg.altitude_m, 3)})
        if not alt_ok:
            self._event(ap.t_boot_s, "MIS_TAKEOFF_ALT not confirmed: PX4 may climb to its own take-off altitude; "
                                     "OFFBOARD takes the rest of the climb", "WARN")
        # NaN latitude/longitude: "here" (PX4 reads 0, 0 as a take-off towards latitude 0,
        # longitude 0); NaN yaw: keep the heading
        nan = math.nan
        res = ap.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt)
        if res != 0:
            ap.recv(0.5)
            if not self._climbing(ap, z0):  # a retry refused because the first one is climbing is fine
                raise AgentError(f"autopilot refused to take off (result {res})"
                                 + (f": {ap.texts[-1]}" if ap.texts else ""))
        self._event(ap.t_boot_s, f"armed, taking off to {self.cfg.altitude_m:.1f} m ({ap.flavour})")
        z_target = z0 - self.cfg.altitude_m
        end = time.monotonic() + self.cfg.takeoff_timeout_s
        seen_armed = False  # the heartbeat that says so may come after the arming's acknowledgement
        while True:
            msgs = ap.recv(0.2)
            if time.monotonic() > end:
                raise AgentError(f"take-off did not reach {self.cfg.altitude_m} m in {self.cfg.takeoff_timeout_s:.0f} s "
                                 f"(at {z0 - float(ap.pos[2]):.2f} m, custom_mode {ap.custom_mode})"
                                 + (f" (last autopilot text: {ap.texts[-1]!r})" if ap.texts else ""))
            if self.stop_requested:
                raise KeyboardInterrupt
            seen_armed = seen_armed or ap.armed
            if seen_armed and not ap.armed:  # e.g. PX4's auto-disarm when the take-off never left the ground
                raise AgentError("the autopilot disarmed during the take-off"
                                 + (f" (last autopilot text: {ap.texts[-1]!r})" if ap.texts else ""))
            if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                continue
            if ap.pos[2] < z_target + 0.2:
                break
            # PX4 ends its take-off in AUTO LOITER, counting it done inside its acceptance
            # radius (seen ~0.7 m short) at MIS_TAKEOFF_ALT above home; from there OFFBOARD
            # takes the vehicle the rest of the way (and all of it, had the take-off altitude
            # not been taken)
            if (ap.flavour == "px4" and ap.custom_mode == PX4_AUTO_LOITER and ap.landed_state == M.MAV_LANDED_STATE_IN_AIR
                    and ap.pos[2] < z0 - 1.0):
                break
            ap.heartbeat()  # answers the lockstep step while climbing
        hold = ap.pos.copy()
        hold[2] = z_target
        self._engage(ap, hold)
        self._settle(ap, hold)

    def _settle(self, ap: AutopilotLink, hold) -> None:
        """Hold ``hold`` (GUIDED/OFFBOARD position setpoints, one per position report) until
        the altitude has stayed within SETTLE_ALT_M of it, climbing or sinking slower than
        SETTLE_VZ_M_S, for SETTLE_S of autopilot time. Past SETTLE_TIMEOUT_S it goes on with
        a warning: the flight altitude loop keeps working on it."""
        t_in = None
        end = time.monotonic() + SETTLE_TIMEOUT_S
        while True:
            msgs = ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt
            if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                if time.monotonic() > end:
                    break
                continue
            ap.setpoint(POS_ONLY, pos=hold)
            ok = abs(float(ap.pos[2]) - hold[2]) <= SETTLE_ALT_M and abs(float(ap.vel[2])) <= SETTLE_VZ_M_S
            t_in = (t_in if t_in is not None else ap.t_boot_s) if ok else None
            if t_in is not None and ap.t_boot_s - t_in >= SETTLE_S:
                return
            if time.monotonic() > end:
                break
        self._event(ap.t_boot_s, f"altitude not settled within {SETTLE_ALT_M} m in {SETTLE_TIMEOUT_S:.0f} s "
                                 f"(at {self.ground_z - float(ap.pos[2]):.2f} m): flying on", "WARN")

    def _engage(self, ap: AutopilotLink, hold=None) -> None:
        """Into the mode that takes our setpoints: GUIDED (ArduPilot), OFFBOARD (PX4). PX4 makes
        OFFBOARD available once it holds a setpoint younger than COM_OF_LOSS_T: send a hold
        setpoint (``hold``, else where it is), ask, and keep streaming while it refuses."""
        hold = ap.pos.copy() if hold is None else hold
        if ap.flavour == "ardupilot":
            if not ap.in_offboard_mode() and ap.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
                raise AgentError("autopilot refused GUIDED mode")
            return
        end = time.monotonic() + 10.0
        while not ap.in_offboard_mode():
            ap.setpoint(POS_ONLY, pos=hold)
            if ap.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0:
                return
            if time.monotonic() > end:
                raise AgentError("autopilot refused OFFBOARD for 10 s with setpoints streaming"
                                 + (f" (last autopilot text: {ap.texts[-1]!r})" if ap.texts else ""))
            if self.stop_requested:
                raise KeyboardInterrupt
            ap.recv(0.1)

    def _take_over(self, ap: AutopilotLink) -> None:
        """An agent (re)started while the vehicle flies: take it over in GUIDED/OFFBOARD without a
        take-off; in any other mode the pilot has it, and we leave it alone."""
        if not ap.airborne:
            raise AgentError("the vehicle is armed on the ground by someone else: not taking it over "
                             "(disarm it, or let its pilot fly)")
        if not ap.in_offboard_mode():
            raise AgentError(f"the vehicle is flying in custom_mode {ap.custom_mode}, not GUIDED/OFFBOARD: a pilot "
                             "or a failsafe (PX4: offboard loss) has it; not taking over")
        self.in_control = True
        self.ground_z = ap.home_z if ap.home_z is not None else 0.0
        self._event(ap.t_boot_s, f"vehicle already airborne at {-ap.pos[2]:.1f} m in GUIDED/OFFBOARD: taking over "
                                 "without a take-off")
        ap.setpoint(POS_ONLY, pos=ap.pos.copy())  # hold where it is until the policy runs
        self._engage(ap)

    def _land(self, ap: AutopilotLink) -> None:
        self._event(ap.t_boot_s, "commanding LAND")
        try:
            res = ap.command(M.MAV_CMD_NAV_LAND, timeout_s=0.5, retries=3)
            if res != 0:
                self._event(ap.t_boot_s, f"LAND refused (result {res})", "WARN")
        except AgentError as e:
            self._event(ap.t_boot_s, f"LAND not acknowledged: {e}", "ERROR")
