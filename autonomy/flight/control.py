"""One control step of the agent: the obstacle list (the broadcast map, else local sensing), the
observation the policy was trained with, the policy's action, the shield, and the setpoint.

:class:`ControlStep` is a part of :class:`autonomy.flight.agent.Agent` (a mixin: it uses the
agent's ``cfg``, ``policy``, ``map``, ``stats`` and neighbours).
"""

from __future__ import annotations

import numpy as np

from ..policy.observation import build_observation
from .autopilot import AutopilotLink
from .config import ACCEL_ONLY, ACCEL_XY_POS_Z, ALT_ACCEL_MAX, ALT_KD, ALT_KP, ALT_KV, POLICY_DT_S, VEL_ONLY, VEL_XY_POS_Z
from .safety import shield_acceleration
from .sensing import discs_from_ranges, ranges_from_obstacle_distance

__all__ = ["ControlStep", "PX4_ALT_LEAD", "PX4_ALT_LEAD_MAX_M"]

# PX4 takes each axis of SET_POSITION_TARGET_LOCAL_NED on its own: the altitude from z, its
# position controller asking for a vertical velocity of MPC_Z_P (1/s by default) times the
# error. Its EKF's vertical velocity wanders from the derivative of its own height in SIH (the
# integrated velocity ran 1.8 m away from the height in 15 s): the velocity loop tracks that
# velocity, and the height drifts until MPC_Z_P's pull balances it, 0.2-0.3 m off at 1/s. The
# z sent leads the target by PX4_ALT_LEAD times the error, doubling the pull; z alone keeps the
# masks (and a simulator that reads them as PX4 does) as they were.
PX4_ALT_LEAD = 1.0
"""z sent = target + PX4_ALT_LEAD * (target - z): the altitude loop's gain times 1 + this."""
PX4_ALT_LEAD_MAX_M = 0.5


class ControlStep:
    """The agent's per-step control, from the obstacles it knows to the setpoint it sends."""

    def obstacles(self, ap: AutopilotLink, t_s: float) -> tuple[np.ndarray, np.ndarray, str]:
        """The obstacle list for the observation: the broadcast map while fresh, else local sensing."""
        fresh = self.last_payload_s is not None and t_s - self.last_payload_s <= self.cfg.payload_fallback_s
        if self.cfg.role == "leader" and self.use_payload:
            fresh = self.map.time_s is not None and t_s - self.map.time_s <= self.cfg.payload_fallback_s
        if fresh:
            if self.in_fallback:
                self._event(t_s, "obstacle map from the leader's broadcast")
            self.in_fallback = False
            self.map.predict(t_s)
            tracks = self.map.tracks()
            ne = np.array([tr.ne_m for tr in tracks]).reshape(-1, 2)
            rad = np.array([tr.radius_m for tr in tracks])
            return ne, rad, "map"
        if not self.in_fallback:
            self.stats.fallback_events += 1
            self._event(t_s, "no payload for %.1f s: local sensing only (DecAF)" % self.cfg.payload_fallback_s, "WARN")
        self.in_fallback = True
        if self.use_payload:
            self.stats.fallback_steps += 1
        ne, rad = self._local_discs(ap)
        return ne, rad, "local"

    def _local_discs(self, ap: AutopilotLink) -> tuple[np.ndarray, np.ndarray]:
        """The proximity sensor's discs; one fit per reading and position (a control step asks
        for them for the observation and again for the shield)."""
        prox = ap.proximity
        if prox is None:
            return np.zeros((0, 2)), np.zeros(0)
        key = ap.pos[:2].tobytes()
        memo = getattr(self, "_local_memo", None)  # (reading, position, discs): the reading held, so `is` is exact
        if memo is not None and memo[0] is prox and memo[1] == key:
            return memo[2]
        bearing, rng = ranges_from_obstacle_distance(prox.distances, increment_deg=prox.increment_f or prox.increment,
                                                     angle_offset_deg=prox.angle_offset,
                                                     max_distance_cm=prox.max_distance)
        discs = discs_from_ranges(ap.pos[:2], bearing, rng, sensing_radius_m=self.cfg.sensing_radius_m,
                                  max_range_m=prox.max_distance / 100.0)
        self._local_memo = (prox, key, discs)
        return discs

    def _act(self, obs: np.ndarray, policy=None):
        """One actor pass of ``policy`` (default the agent's): the formation and avoidance parts,
        the acceleration action, and (for a 'velocity' policy) the desired velocity it stands for."""
        policy = policy or self.policy
        # through the process's models: in an agent host one pass serves all its UAVs' steps
        f, a, accel, v_des = self.models.act_parts(policy, obs)
        cfg = policy.cfg
        scale = cfg.max_accel_m_s2 if cfg.action == "accel" else cfg.observation.max_speed_m_s
        return f[None] * scale, a[None] * scale, accel, v_des

    def _velocity_command(self, vel: np.ndarray, accel: np.ndarray, v_des, policy_accel: np.ndarray,
                          policy=None) -> np.ndarray:
        """The velocity setpoint. A 'velocity' policy: its desired velocity (after the action's
        separation layer, as in training), plus the shield's change of the acceleration turned
        into velocity through the action model (a = (v_cmd - v) x gain + drag x v, so a change
        da is a change da / gain). The shield thus edits the policy's command rather than
        replacing it; before session 7 a shielded step sent the one-step velocity of the clipped
        acceleration instead (a 1 m/s command became ~0.4 m/s and back the next step), and
        shield-on flights had UAV-UAV contacts that shield-off flights did not.
        An 'accel' policy integrates its accelerations on the command, not on the measured
        velocity (measured + a*dt brakes weakly behind a lagging velocity loop: 18 m became
        22.8 m on PX4)."""
        vmax = self.obs_cfg.max_speed_m_s
        policy = policy or self.policy  # the one flying this step (the agent's or its fallback)
        actor = policy.actor
        if policy.cfg.action == "velocity":
            cmd = v_des + (accel - policy_accel) / float(actor.loop_gain)
        else:
            base = self.vel_cmd if self.stats.steps else vel
            cmd = np.clip(base + accel * POLICY_DT_S, vel - 1.0, vel + 1.0)  # never far from what it flies
        n = np.linalg.norm(cmd)
        return cmd * min(1.0, vmax / max(n, 1e-9))

    def flying_policy(self, t_s: float):
        """The policy for this step: the fallback policy (a follower's DecAF) once no payload has
        decoded for payload_fallback_s, counting the first step as one (policy-eval's rule), else
        the agent's. Returns (policy, its planner setting)."""
        if self.fallback_policy is None:
            return self.policy, self.planner
        if self._policy_t0 is None:
            self._policy_t0 = t_s
        last = self.last_payload_s if self.last_payload_s is not None else self._policy_t0
        if t_s - last > self.cfg.payload_fallback_s:
            self.stats.fallback_policy_steps += 1
            return self.fallback_policy, self.fallback_planner
        return self.policy, self.planner

    def route_target(self, pos: np.ndarray, ob_ne: np.ndarray, ob_r: np.ndarray,
                     nb_pos: np.ndarray | None = None, planner: bool | None = None) -> np.ndarray:
        """The point the policy's target block takes: the mission target, or with the planner
        the route target round the obstacles this UAV knows (autonomy.policy.route, as in training):
        with ``route_reference`` 'centroid' on the swarm's path, from the centroid of this UAV
        and the neighbours ``nb_pos`` it hears."""
        target = np.asarray(self.cfg.target_ne_m, np.float64)
        if not (self.planner if planner is None else planner) or len(ob_r) == 0:
            return target
        from ..policy.route import route_targets
        g = self.cfg.geofence_ne_m or (-1e3, 1e3, -1e3, 1e3)
        ref = None
        if self.route_reference == "centroid":
            swarm = pos[None] if nb_pos is None or not len(nb_pos) else np.concatenate((pos[None], nb_pos))
            ref = swarm.mean(0)[None]
        # the map changes at the camera rate, the plan is re-used in between (same known discs)
        version = np.array([hash((ob_ne.tobytes(), ob_r.tobytes())) % (1 << 62)])
        return route_targets(pos[None], target[None], ob_ne[None], ob_r[None], np.ones((1, len(ob_r)), bool),
                             arena_north=(g[0], g[1]), arena_east=(g[2], g[3]), cfg=self.route_cfg,
                             groups=np.zeros(1, np.int64), cache=self._route_cache, versions=version,
                             reference_ne=ref)[0]

    def control(self, ap: AutopilotLink, t_s: float) -> dict:
        pos, vel = ap.pos[:2], ap.vel[:2]
        live = [nb for sid, nb in self.neighbours.items() if t_s - nb.t_s <= 1.0]
        nb_pos = np.array([nb.pos_at(t_s) for nb in live]).reshape(-1, 2)
        nb_vel = np.array([nb.vel for nb in live]).reshape(-1, 2)
        ob_ne, ob_r, source = self.obstacles(ap, t_s)
        policy, planner = self.flying_policy(t_s)
        route_t = self.route_target(pos, ob_ne, ob_r, nb_pos, planner)  # planned on the broadcast map (or local discs)
        if source == "map":
            # the observation rows add the proximity sensor's discs that the map lacks, as in
            # training (formation_env's footprint source): outside the leader's footprint a
            # follower is not blind
            loc_ne, loc_r = self._local_discs(ap)
            if len(loc_r):
                new = np.ones(len(loc_r), bool) if not len(ob_r) else \
                    (np.linalg.norm(loc_ne[:, None] - ob_ne[None], axis=-1) >= 0.5).all(1)
                ob_ne, ob_r = np.concatenate((ob_ne, loc_ne[new])), np.concatenate((ob_r, loc_r[new]))
        obs = build_observation(pos, vel, nb_pos, nb_vel, np.ones(len(live), bool), route_t,
                                ob_ne, ob_r, np.ones(len(ob_r), bool), self.cfg.n_uavs, self.obs_cfg)
        form, avoid, policy_accel, v_des = self._act(obs, policy)
        # the shield sees what the policy saw plus the proximity sensor, which is always there
        loc_ne, loc_r = self._local_discs(ap)
        accel, acted = shield_acceleration(policy_accel, pos, vel, neighbour_ne=nb_pos, neighbour_vel_ne=nb_vel,
                                           obstacle_ne=np.concatenate((ob_ne, loc_ne)),
                                           obstacle_radius_m=np.concatenate((ob_r, loc_r)),
                                           fence_ne_m=self.cfg.geofence_ne_m, cfg=self.shield)
        self.stats.shield_steps += acted > 0
        z_target = self.ground_z - self.cfg.altitude_m  # local NED: the estimator's origin need not be the ground
        z_err = z_target - float(ap.pos[2])  # > 0 means too high
        z_px4 = z_target + float(np.clip(PX4_ALT_LEAD * z_err, -PX4_ALT_LEAD_MAX_M, PX4_ALT_LEAD_MAX_M))
        if self.cfg.setpoint == "accel":
            # an acceleration-only setpoint leaves nothing holding altitude on PX4 (it crept
            # 1 m in a minute there): the vertical component is our own altitude loop
            if ap.flavour == "px4":
                ap.setpoint(ACCEL_XY_POS_Z, pos=(0.0, 0.0, z_px4), acc=(accel[0], accel[1], 0.0))
            else:  # ArduPilot integrates the acceleration into its targets: az closes our loop
                az = float(np.clip(ALT_KP * z_err - ALT_KD * float(ap.vel[2]), -ALT_ACCEL_MAX, ALT_ACCEL_MAX))
                ap.setpoint(ACCEL_ONLY, acc=(accel[0], accel[1], az))
        else:
            self.vel_cmd = self._velocity_command(vel, accel, v_des, policy_accel, policy)
            if ap.flavour == "px4":  # PX4 holds the altitude itself from a z position (led: PX4_ALT_LEAD)
                ap.setpoint(VEL_XY_POS_Z, pos=(0.0, 0.0, z_px4), vel=(self.vel_cmd[0], self.vel_cmd[1], 0.0))
            else:
                ap.setpoint(VEL_ONLY, vel=(self.vel_cmd[0], self.vel_cmd[1], float(np.clip(ALT_KV * z_err, -0.5, 0.5))))
        self.stats.steps += 1
        return {"t_s": round(t_s, 3), "pos_ned_m": np.round(ap.pos, 3).tolist(), "vel_ned_m_s": np.round(ap.vel, 3).tolist(),
                "accel_cmd": np.round(accel, 3).tolist(), "policy_accel": np.round(policy_accel, 3).tolist(),
                "shield": int(acted), "formation_part": np.round(form[0], 3).tolist(),
                "avoidance_part": np.round(avoid[0], 3).tolist(), "neighbours": len(live), "obstacles": len(ob_r),
                "route_target": np.round(route_t, 2).tolist(),
                "source": source, **({"obs": np.round(obs, 3).tolist()} if self.cfg.log_observation else {})}
