"""One control step of the agent: the obstacle list (the broadcast map, else local sensing), the
observation the policy was trained with, the policy's action, the shield, and the setpoint.

:class:`ControlStep` is a part of :class:`autonomy.flight.agent.Agent` (a mixin: it uses the
agent's ``cfg``, ``policy``, ``map``, ``stats`` and neighbours): each UAV's own stages.
:func:`control_batch` runs the steps of several UAVs (an agent host's tick) as one pass, the
planner, observation, actor and shield once for all; a lone agent's step is a batch of one.
"""

from __future__ import annotations

import time

import numpy as np

from ..policy.observation import build_observation
from .autopilot import AutopilotLink
from .config import ACCEL_ONLY, ACCEL_XY_POS_Z, ALT_ACCEL_MAX, ALT_KD, ALT_KP, ALT_KV, POLICY_DT_S, VEL_ONLY, VEL_XY_POS_Z
from .safety import shield_accelerations
from .sensing import discs_from_ranges, ranges_from_obstacle_distance

__all__ = ["ControlStep", "control_batch", "share_route_bank", "PX4_ALT_LEAD", "PX4_ALT_LEAD_MAX_M"]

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
        and the neighbours ``nb_pos`` it hears. (One UAV's; :func:`control_batch` asks for a
        tick's UAVs in one call.)"""
        q = self._route_query(pos, ob_ne, ob_r, nb_pos, planner)
        if q is None:
            return np.asarray(self.cfg.target_ne_m, np.float64)
        return _route_targets([q])[0]

    def _route_query(self, pos, ob_ne, ob_r, nb_pos, planner) -> tuple | None:
        """This UAV's planner query (position, target, known discs, reference, map version,
        arena, route config, field bank and row), or None when it flies straight at the target
        (no planner, or no discs)."""
        if not (self.planner if planner is None else planner) or len(ob_r) == 0:
            return None
        target = np.asarray(self.cfg.target_ne_m, np.float64)
        g = self.cfg.geofence_ne_m or (-1e3, 1e3, -1e3, 1e3)
        ref = None
        if self.route_reference == "centroid":
            swarm = pos[None] if nb_pos is None or not len(nb_pos) else np.concatenate((pos[None], nb_pos))
            ref = swarm.mean(0)
        # the map changes at the camera rate, the plan is re-used in between (same known discs)
        version = hash((ob_ne.tobytes(), ob_r.tobytes())) % (1 << 62)
        return (pos, target, ob_ne, ob_r, ref, version, ((g[0], g[1]), (g[2], g[3])), self.route_cfg,
                self.route_bank, self.route_row)

    def control(self, ap: AutopilotLink, t_s: float) -> dict:
        """This UAV's control step (a batch of one of :func:`control_batch`)."""
        out = control_batch([(self, ap, t_s)])[0]
        if isinstance(out, BaseException):
            raise out
        return out

    def _begin(self, ap: AutopilotLink, t_s: float) -> "_Step":
        """The step's inputs: position, the neighbours heard within 1 s (dead-reckoned), the
        obstacle list, the policy flying it and its planner query."""
        st = _Step(self, ap, t_s)
        st.pos, st.vel = ap.pos[:2], ap.vel[:2]
        st.live = [nb for sid, nb in self.neighbours.items() if t_s - nb.t_s <= 1.0 and sid not in self.piloted_uavs]
        st.nb_pos = np.array([nb.pos_at(t_s) for nb in st.live]).reshape(-1, 2)
        st.nb_vel = np.array([nb.vel for nb in st.live]).reshape(-1, 2)
        if self.cfg.lag_scope == "all":
            # a Smith predictor: the policy, planner and shield see the swarm as it will be when
            # this step's command takes effect (training's vehicle makes it at once)
            st.pos, st.vel, st.nb_pos = self._ahead(st.pos, st.vel, st.nb_pos, st.nb_vel)
        st.ob_ne, st.ob_r, st.source = self.obstacles(ap, t_s)
        st.policy, planner = self.flying_policy(t_s)
        # planned on the broadcast map (or local discs)
        st.route_q = self._route_query(st.pos, st.ob_ne, st.ob_r, st.nb_pos, planner)
        st.route_t = np.asarray(self.cfg.target_ne_m, np.float64)
        return st

    def _ahead(self, pos, vel, nb_pos, nb_vel):
        """(position, velocity, neighbour positions) --actuator-lag ahead: this UAV on the
        commands still in the pipe (:func:`lag_prediction`), the neighbours dead-reckoned; as
        they are without a lag."""
        lag = self.cfg.actuator_lag_s
        if lag <= 0:
            return pos, vel, nb_pos
        pos, vel = lag_prediction(pos, vel, self.accel_sent, lag)
        return pos, vel, nb_pos + nb_vel * lag

    def _observation_discs(self, st: "_Step") -> tuple[np.ndarray, np.ndarray]:
        """The obstacle rows of the observation: on the map, plus the proximity sensor's discs
        that the map lacks, as in training (formation_env's footprint source): outside the
        leader's footprint a follower is not blind."""
        ob_ne, ob_r = st.ob_ne, st.ob_r
        pil_ne, pil_r = self._piloted_discs(st.t_s)
        if len(pil_r):
            ob_ne, ob_r = np.concatenate((ob_ne.reshape(-1, 2), pil_ne)), np.concatenate((ob_r, pil_r))
        if st.source == "map":
            loc_ne, loc_r = self._local_discs(st.ap)
            if len(loc_r):
                new = np.ones(len(loc_r), bool) if not len(ob_r) else \
                    (np.linalg.norm(loc_ne[:, None] - ob_ne[None], axis=-1) >= 0.5).all(1)
                ob_ne, ob_r = np.concatenate((ob_ne, loc_ne[new])), np.concatenate((ob_r, loc_r[new]))
        return ob_ne, ob_r

    def _shield_discs(self, st: "_Step") -> tuple[np.ndarray, np.ndarray]:
        """What the shield keeps clear of: what the policy saw plus the proximity sensor, which
        is always there."""
        loc_ne, loc_r = self._local_discs(st.ap)
        return np.concatenate((st.obs_ne, loc_ne)), np.concatenate((st.obs_r, loc_r))

    PILOTED_DISC_M = 0.5
    """Radius of the disc a piloted neighbour is avoided as: its body (sitl's 0.25 m) and the
    shield's clearance of a moving object no longer in the formation."""

    def _piloted_discs(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Neighbours taken over by a pilot, heard within 2 s and still within 1.5 m of the
        flight altitude, as obstacle discs at their dead-reckoned positions (once down, or
        climbed away, they are out of the swarm's layer)."""
        pts = [nb.pos_at(t_s) for sid, nb in self.neighbours.items()
               if sid in self.piloted_uavs and t_s - nb.t_s <= 2.0 and abs(nb.down_m + self.cfg.altitude_m) <= 1.5]
        return np.array(pts).reshape(-1, 2), np.full(len(pts), self.PILOTED_DISC_M)

    def _finish(self, st: "_Step", accel: np.ndarray, acted: int) -> dict:
        """The setpoint of the shielded acceleration, sent, and the step's record."""
        ap, vel, policy = st.ap, st.vel, st.policy
        form, avoid, policy_accel, v_des = st.parts
        self.stats.shield_steps += acted > 0
        z_target = self.ground_z - self.cfg.altitude_m  # local NED: the estimator's origin need not be the ground
        z_err = z_target - float(ap.pos[2])  # > 0 means too high
        z_px4 = z_target + float(np.clip(PX4_ALT_LEAD * z_err, -PX4_ALT_LEAD_MAX_M, PX4_ALT_LEAD_MAX_M))
        self.accel_sent.append(np.asarray(accel, np.float64)[:2].copy())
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
        return {"t_s": round(st.t_s, 3), "pos_ned_m": np.round(ap.pos, 3).tolist(),
                "vel_ned_m_s": np.round(ap.vel, 3).tolist(),
                "accel_cmd": np.round(accel, 3).tolist(), "policy_accel": np.round(policy_accel, 3).tolist(),
                "shield": int(acted), "formation_part": np.round(form[0], 3).tolist(),
                "avoidance_part": np.round(avoid[0], 3).tolist(), "neighbours": len(st.live), "obstacles": len(st.obs_r),
                "route_target": np.round(st.route_t, 2).tolist(),
                "source": st.source, **({"obs": np.round(st.obs, 3).tolist()} if self.cfg.log_observation else {})}


class _Step:
    """One UAV's control step in flight through :func:`control_batch`'s stages."""

    __slots__ = ("agent", "ap", "t_s", "pos", "vel", "live", "nb_pos", "nb_vel", "ob_ne", "ob_r", "source",
                 "policy", "route_q", "route_t", "obs_ne", "obs_r", "obs", "parts")

    def __init__(self, agent, ap, t_s: float) -> None:
        self.agent, self.ap, self.t_s = agent, ap, t_s


def _pad(rows: list[np.ndarray], width: int, tail: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    """Rows of different lengths ``[k_i, *tail]`` -> ``[B, width, *tail]`` (zeros past each row's
    end) and the valid mask ``[B, width]``."""
    out = np.zeros((len(rows), width) + tail)
    valid = np.zeros((len(rows), width), bool)
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
        valid[i, :len(r)] = True
    return out, valid


def _route_targets(queries: list[tuple]) -> np.ndarray:
    """Route targets [M, 2] of the planner queries (:meth:`ControlStep._route_query`): one
    ``route_targets_batched`` call per field bank, arena and route config (one for a host's
    UAVs), each UAV's map its own group, its field cached in its own row of the bank. That
    planner gives :func:`autonomy.policy.route.route_targets`' answers (one map at a time),
    every query's on its own (``tests/test_control_batch.py`` checks both)."""
    from ..policy.route import route_targets_batched
    out = np.zeros((len(queries), 2))
    by_kind: dict = {}
    for i, q in enumerate(queries):
        # RouteConfig is frozen (equal configs batch); centroid and own-position routes apart
        by_kind.setdefault((q[6], q[7], id(q[8]), q[4] is None), []).append(i)
    for idx in by_kind.values():
        qs = [queries[i] for i in idx]
        k = max(len(q[3]) for q in qs)
        centres, valid = _pad([q[2] for q in qs], k, (2,))
        radii, _ = _pad([q[3] for q in qs], k)
        (arena_n, arena_e), cfg, bank = qs[0][6], qs[0][7], qs[0][8]
        rows = np.array([q[9] for q in qs])
        versions = np.zeros(bank.rows, np.int64)
        versions[rows] = [q[5] for q in qs]
        out[idx] = route_targets_batched(np.array([q[0] for q in qs]), np.array([q[1] for q in qs]), centres, radii,
                                         valid, arena_north=arena_n, arena_east=arena_e, cfg=cfg, bank=bank,
                                         groups=rows, versions=versions,
                                         reference_ne=None if qs[0][4] is None else np.array([q[4] for q in qs]))
    return out


def share_route_bank(agents: list) -> None:
    """Give ``agents`` (one host's) one planner field bank, a row each, so that
    :func:`control_batch` plans for all of them in one call; agents whose route resolution
    differs from the first's keep their own."""
    from ..policy.geodesic import FieldBank
    if not agents:
        return
    res = agents[0].route_cfg.resolution_m
    same = [a for a in agents if a.route_cfg.resolution_m == res]
    bank = FieldBank(len(same), res)
    for row, a in enumerate(same):
        a.route_bank, a.route_row = bank, row


def _rowwise(fn, rows: list, one) -> list:
    """``fn(rows)`` -> a result per row; if it raises, ``one(row)`` for each row, so that a
    row's error (its exception as its result) fails that row only."""
    try:
        return fn(rows)
    except Exception:  # noqa: BLE001 - find the row at fault
        if len(rows) == 1:
            raise
    out = []
    for r in rows:
        try:
            out.append(one(r))
        except Exception as e:  # noqa: BLE001
            out.append(e)
    return out


def control_batch(items: list[tuple]) -> list:
    """The control steps of several UAVs of one process, ``(agent, autopilot link, t_s)`` each,
    in one pass: per UAV its inputs (neighbours, the map predicted to its time, local sensing),
    then for all at once the planner (one call), the observation (one ``build_observation``
    over the padded rows), the actor (one pass per policy) and the shield (one
    ``shield_accelerations``), then per UAV its setpoint. Returns each UAV's step record, or
    the exception its step raised (one UAV's bad input fails its own step only). Each stage
    computes every row on its own, so a UAV's step is the one it takes alone (up to the actor's
    float32 rounding over a batch: ``tests/test_control_batch.py``)."""
    cpu0 = time.thread_time()
    out: list = [None] * len(items)
    steps: list[tuple[int, _Step]] = []
    for i, (agent, ap, t_s) in enumerate(items):
        try:
            steps.append((i, agent._begin(ap, t_s)))
        except Exception as e:  # noqa: BLE001 - this UAV's step only
            out[i] = e

    def fail(bad: list[tuple[int, BaseException]]) -> None:
        nonlocal steps
        gone = {i for i, _ in bad}
        for i, e in bad:
            out[i] = e
        steps = [(i, st) for i, st in steps if i not in gone]

    # the planner: one call over every UAV that plans this tick
    planning = [(i, st) for i, st in steps if st.route_q is not None]
    if planning:
        res = _rowwise(lambda rows: list(_route_targets([st.route_q for _, st in rows])),
                       planning, lambda row: _route_targets([row[1].route_q])[0])
        fail([(i, r) for (i, _), r in zip(planning, res) if isinstance(r, BaseException)])
        for (i, st), r in zip(planning, res):
            if not isinstance(r, BaseException):
                st.route_t = r
    # the observation, one call per observation layout (one for a host)
    bad = []
    for i, st in steps:
        try:
            st.obs_ne, st.obs_r = st.agent._observation_discs(st)
        except Exception as e:  # noqa: BLE001
            bad.append((i, e))
    fail(bad)
    by_cfg: dict = {}
    for row in steps:
        by_cfg.setdefault(id(row[1].agent.obs_cfg), []).append(row)
    bad = []
    for rows in by_cfg.values():
        res = _rowwise(_observations, rows, lambda row: _observations([row])[0])
        for (i, st), r in zip(rows, res):
            if isinstance(r, BaseException):
                bad.append((i, r))
            else:
                st.obs = r
    fail(bad)
    # the actor: one pass per policy flying this tick (the agents' own, their fallback)
    by_policy: dict = {}
    for row in steps:
        by_policy.setdefault(id(row[1].policy), []).append(row)
    bad = []
    for rows in by_policy.values():
        st0 = rows[0][1]
        policy = st0.policy
        res = st0.agent.models.act_rows(policy, [st.obs for _, st in rows])
        cfg = policy.cfg
        scale = cfg.max_accel_m_s2 if cfg.action == "accel" else cfg.observation.max_speed_m_s
        for (i, st), r in zip(rows, res):
            if isinstance(r, BaseException):
                bad.append((i, r))
            else:
                f, a, accel, v_des = r
                st.parts = (f[None] * scale, a[None] * scale, accel, v_des)
    fail(bad)
    # the shield, one call per shield config (one for a host)
    by_shield: dict = {}
    for row in steps:
        by_shield.setdefault(row[1].agent.shield, []).append(row)
    bad, shielded = [], {}
    for cfg, rows in by_shield.items():
        res = _rowwise(lambda rs, _c=cfg: _shield(rs, _c), rows, lambda row, _c=cfg: _shield([row], _c)[0])
        for (i, st), r in zip(rows, res):
            if isinstance(r, BaseException):
                bad.append((i, r))
            else:
                shielded[i] = r
    fail(bad)
    for i, st in steps:
        try:
            out[i] = st.agent._finish(st, *shielded[i])
        except Exception as e:  # noqa: BLE001
            out[i] = e
    share_ms = 1000.0 * (time.thread_time() - cpu0) / len(items)
    for agent, _, _ in items:
        agent.stats.step_cpu_ms.append(share_ms)
    return out


def lag_prediction(pos: np.ndarray, vel: np.ndarray, sent, lag_s: float,
                   period_s: float = POLICY_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity ``lag_s`` ahead of a vehicle that makes each acceleration setpoint
    ``lag_s`` after it was sent and holds it one ``period_s``. ``sent``: the setpoints sent, oldest
    first, the newest one period ago. The command k periods old acts over
    [max(0, lag - k P), lag - (k - 1) P) from now; time no command in ``sent`` covers (the start
    of a flight) is flown at the velocity of the moment."""
    p, v = np.array(pos, np.float64), np.array(vel, np.float64)
    cmds = list(sent)
    t = 0.0
    for k in range(len(cmds), 0, -1):  # oldest first
        lo, hi = max(0.0, lag_s - k * period_s), lag_s - (k - 1) * period_s
        if hi <= lo:
            continue
        if lo > t:  # no command of ours acts yet
            p = p + v * (lo - t)
        a, dt = cmds[-k], hi - lo
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        t = hi
    if t < lag_s:
        p = p + v * (lag_s - t)
    return p, v


def _shield(rows: list[tuple[int, _Step]], cfg) -> list[tuple[np.ndarray, int]]:
    """``shield_accelerations`` over the rows at once: (shielded acceleration, contacts that
    changed it) per row; each row's is what ``shield_acceleration`` gives it alone."""
    sts = [st for _, st in rows]
    discs = [st.agent._shield_discs(st) for st in sts]
    m = max(len(st.nb_pos) for st in sts)
    k = max(len(r) for _, r in discs)
    # --lag-scope shield: the shield alone judges from the state the commands in the pipe lead
    # to (with 'all' the step's state is that already)
    ahead = [st.agent._ahead(st.pos, st.vel, st.nb_pos, st.nb_vel) if st.agent.cfg.lag_scope == "shield"
             else (st.pos, st.vel, st.nb_pos) for st in sts]
    nb_pos, nb_valid = _pad([a[2] for a in ahead], m, (2,))
    nb_vel, _ = _pad([st.nb_vel for st in sts], m, (2,))
    ob_ne, ob_valid = _pad([d[0] for d in discs], k, (2,))
    ob_r, _ = _pad([d[1] for d in discs], k)
    accel, acted = shield_accelerations(np.array([st.parts[2] for st in sts]), np.array([a[0] for a in ahead]),
                                        np.array([a[1] for a in ahead]), neighbour_ne=nb_pos, neighbour_vel_ne=nb_vel,
                                        neighbour_valid=nb_valid, obstacle_ne=ob_ne, obstacle_radius_m=ob_r,
                                        obstacle_valid=ob_valid, fence_ne_m=[st.agent.cfg.geofence_ne_m for st in sts],
                                        cfg=cfg)
    return [(accel[j], int(acted[j])) for j in range(len(sts))]


def _observations(rows: list[tuple[int, _Step]]) -> list[np.ndarray]:
    """``build_observation`` over the rows at once: neighbours and obstacles padded to the
    longest row (padding rows invalid, which the function ignores)."""
    sts = [st for _, st in rows]
    a = sts[0].agent
    m = max(len(st.nb_pos) for st in sts)
    k = max(len(st.obs_r) for st in sts)
    nb_pos, nb_valid = _pad([st.nb_pos for st in sts], m, (2,))
    nb_vel, _ = _pad([st.nb_vel for st in sts], m, (2,))
    ob_ne, ob_valid = _pad([st.obs_ne for st in sts], k, (2,))
    ob_r, _ = _pad([st.obs_r for st in sts], k)
    obs = build_observation(np.array([st.pos for st in sts]), np.array([st.vel for st in sts]), nb_pos, nb_vel,
                            nb_valid, np.array([st.route_t for st in sts]), ob_ne, ob_r, ob_valid,
                            np.array([st.agent.formation_n for st in sts]), a.obs_cfg)
    return list(obs)
