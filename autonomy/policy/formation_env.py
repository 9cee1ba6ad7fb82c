"""The batched formation environment: B worlds x N UAVs on the ``sitl`` world and dynamics.

Owns :class:`FormationEnv`: resets, the obstacle lists the policy sees (``global``: ground
truth through the config's :class:`PerceptionErrorModel`; ``local``: true obstacles within a
sensing radius, the DecAF baseline; ``footprint``: the leader's broadcast map), the reward
(with :func:`proximity_penalty`), the episode end rules, and the critic's agent-specific
global state. Its parts: the config (``autonomy.policy.env_config``), the formation template
and error (``autonomy.policy.formation_geometry``), the world pool (``autonomy.policy.world_pool``).

Physics is ``sitl.dynamics.step`` in ``MODE_ACCEL`` at the scenario's flight altitude and
``sitl.dynamics.detect_collisions``; worlds come from ``sitl.world.generate_worlds`` and the
start cluster from ``sitl.world.start_positions``: the same code the MAVLink simulator runs.
The observation is :func:`autonomy.policy.observation.build_observation`, the same function the
flying agent calls. The policy acts at ``dt_s`` = 0.1 s (10 Hz).

Arrays are batch first: ``[B, N, ...]``. The action is a horizontal acceleration setpoint
``accel_ne_m_s2`` ``[B, N, 2]`` (the dynamics clip it to the airframe's limit).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sitl.dynamics import AIRFRAMES, MODE_ACCEL, Command, detect_collisions, initial_state, step
from sitl.world import World, generate_worlds, start_positions

from .env_config import EnvConfig, EnvConfigError, RewardConfig
from .formation_geometry import assigned_template_distance, formation_error, template_radius_m
from .geodesic import FieldBank
from .map_source import FootprintMaps, perception_rates
from .observation import build_observation
from .route import route_targets_batched
from .world_pool import WorldPool

__all__ = ["GLOBAL_EXTRA_DIM", "StepResult", "FormationEnv", "proximity_penalty"]

GLOBAL_EXTRA_DIM = 8


def proximity_penalty(distance_m: np.ndarray, rc: RewardConfig, warning_distance_m: float | None = None) -> np.ndarray:
    """Piecewise penalty (>= 0): steep below the safety distance, mild in the warning band."""
    d = np.asarray(distance_m)
    w = rc.warning_distance_m if warning_distance_m is None else warning_distance_m
    hit = rc.hit_slope * (rc.safety_distance_m - d) + rc.hit_offset
    warn = rc.warn_slope * (w - d) + rc.warn_offset
    return np.where(d < rc.safety_distance_m, hit, np.where(d < w, warn, 0.0))


@dataclass
class StepResult:
    """What one environment step returns. ``obs`` is the next observation (after any reset)."""

    obs: np.ndarray           # [B, N, obs_dim] float32
    reward: np.ndarray        # [B, N]
    done: np.ndarray          # [B] episode ended at this step (success | collision | timeout)
    success: np.ndarray       # [B]
    collision: np.ndarray     # [B] a collision happened at this step
    timeout: np.ndarray       # [B]
    episode_steps: np.ndarray  # [B] length of the episode that just ended (or runs)
    formation_error_m: np.ndarray  # [B] Hausdorff formation error at this step (before reset)
    target_distance_m: np.ndarray  # [B] centroid distance to target at this step (before reset)


class FormationEnv:
    """B worlds x N UAVs. ``reset()`` then ``step(accel_ne_m_s2)``; ``global_state()`` for the critic."""

    def __init__(self, cfg: EnvConfig, rng: np.random.Generator, *, pool: WorldPool | None = None):
        if not isinstance(cfg, EnvConfig):
            raise EnvConfigError(f"FormationEnv needs an EnvConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.rng = rng
        self.scenario = cfg.scenario_config
        self.airframe = AIRFRAMES[cfg.airframe]
        self.obs_cfg = cfg.observation
        if pool is None and cfg.world_pool_size > 0:
            pool = WorldPool(self.scenario, cfg.world_pool_size, rng)
        self.pool = pool
        b, n, k = cfg.batch_size, cfg.n_uavs, self.scenario.n_obstacles
        self.n, self.b, self.k = n, b, k
        self.arrive_r = template_radius_m(n, cfg.formation_spacing_m)
        self.altitude_ned_m = -self.scenario.altitude_m
        self._home = start_positions(self.scenario, n)
        self._not_self = ~np.eye(n, dtype=bool)
        self.target_ne_m = np.zeros((b, 2))
        self.obstacle_ne_m = np.zeros((b, k, 2))
        self.obstacle_radius_m = np.zeros((b, k))
        self.obstacle_valid = np.zeros((b, k), bool)
        self.state = initial_state(np.zeros((b, n, 3)))
        self.steps = np.zeros(b, np.int64)
        self.finished = np.zeros(b, bool)
        self._accel_cmd = np.zeros((b, n, 3))
        ref = cfg.size_time_ref_n
        self.size_time_scale = float(np.sqrt(n / ref)) if ref and n > ref else 1.0  # EnvConfig.size_time_ref_n
        self.max_steps_w = np.full(b, int(np.ceil(cfg.max_steps * self.size_time_scale)), np.int64)
        # the reward's true shortest-path field of each world: a row of _true_bank (-1: none)
        self._true_bank = FieldBank(0 if pool is not None else b, cfg.route.resolution_m)
        self._true_row = np.full(b, -1, np.int64)
        self._pool_idx = np.full(b, -1, np.int64)
        self._route_banks: dict = {}
        self._truth_route_memo = None  # (inputs, route targets) of the last truth-planned call
        self._formation_now = None  # (positions [B, N, 2], formation error [B], own [B, N]) the last step left
        self._episode = np.zeros(b, np.int64)
        self.route_stats: dict = {}
        if pool is not None:  # the truth fields of every pool world, built once now (not during steps)
            everyone = np.arange(len(pool.target_ne_m))
            if cfg.geodesic_reward or cfg.route_time_scale:
                pool.true_fields(everyone, self.scenario, replace(cfg.route, clearance_weight=0.0), self.route_stats)
            if cfg.planner:
                pool.true_fields(everyone, self.scenario, cfg.route, self.route_stats)
        self.maps = None
        if cfg.obstacle_source == "footprint":
            from sitl.camera import CameraModel
            half = self.scenario.altitude_m * float(np.tan(0.5 * CameraModel().hfov_rad))
            self.maps = FootprintMaps(b, k, perception_rates(cfg.perception_scheme, cfg.channel, cfg.snr_db), rng,
                                      half_width_m=half, dt_s=cfg.dt_s,
                                      radius_range_m=self.scenario.obstacle_radius_m)

    # -- worlds and resets -----------------------------------------------------------------
    def _draw_worlds(self, count: int):
        """The worlds' arrays and, from a pool, their pool indices (None for fresh draws)."""
        if self.pool is not None:
            i = self.pool.draw_index(count, self.rng)
            p = self.pool
            return (p.target_ne_m[i], p.obstacle_ne_m[i], p.obstacle_radius_m[i], p.obstacle_valid[i]), i
        w = generate_worlds(self.scenario, count, self.rng, n_uavs=self.n)
        return (w.target_ne_m, w.obstacle_ne_m, w.obstacle_radius_m, w.obstacle_valid), None

    def _reset_idx(self, idx: np.ndarray) -> None:
        if idx.size == 0:
            return
        (t, o, r, v), pool_idx = self._draw_worlds(idx.size)
        if pool_idx is not None:
            self._pool_idx[idx] = pool_idx
        self.target_ne_m[idx], self.obstacle_ne_m[idx], self.obstacle_radius_m[idx], self.obstacle_valid[idx] = t, o, r, v
        j = self.cfg.start_jitter_m
        ne = self._home[None] + (self.rng.uniform(-j, j, (idx.size, self.n, 2)) if j > 0 else 0.0)
        for name in ("pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2"):
            getattr(self.state, name)[idx] = 0.0
        self.state.pos_ned_m[idx, :, :2] = ne
        self.state.pos_ned_m[idx, :, 2] = self.altitude_ned_m
        self.state.yaw_rad[idx] = 0.0
        self.state.wind_ned_m_s[idx] = 0.0
        self.steps[idx] = 0
        self.finished[idx] = False
        self._episode[idx] += 1
        if self.maps is not None:
            self.maps.reset(idx)
        cfg = self.cfg
        if cfg.geodesic_reward or cfg.route_time_scale:
            sc = self.scenario
            # path length, no clearance cost: the reward pays metres of progress. The field
            # (whole arena) depends on the world alone: a pool world's is built once
            route = replace(cfg.route, clearance_weight=0.0)
            if self.pool is not None:
                self._true_bank, self._true_row[idx] = self.pool.true_fields(pool_idx, sc, route, self.route_stats)
            else:
                has = idx[self.obstacle_valid[idx].any(-1)]
                none = np.zeros((len(has), 2))
                self._true_bank.build(has, self.obstacle_ne_m[has], self.obstacle_radius_m[has], self.obstacle_valid[has],
                                      self.target_ne_m[has], none, none, sc.arena_north_m, sc.arena_east_m, route,
                                      window=False)
                self.route_stats["truth_fields"] = self.route_stats.get("truth_fields", 0) + len(has)
                self._true_row[idx] = -1
                self._true_row[has] = has
            if cfg.route_time_scale:
                start = self.state.pos_ned_m[idx, :, :2].mean(1)
                straight = np.linalg.norm(self.target_ne_m[idx] - start, axis=-1)
                geo = straight.copy()
                rows = self._true_row[idx]
                has = rows >= 0
                if has.any():
                    geo[has] = self._true_bank.distance_at(rows[has], start[has])[0]
                scale = np.where(np.isfinite(geo), np.maximum(1.0, geo / np.maximum(straight, 1e-6)), 1.0)
                self.max_steps_w[idx] = np.ceil(cfg.max_steps * self.size_time_scale * scale).astype(np.int64)
        pos = self.state.pos_ned_m[idx, :, :2]
        self._phi[idx] = self._disc_distance(pos, self.target_ne_m[idx], idx)

    def _disc_distance(self, pos_ne, target_ne, idx=None):
        """Each UAV's distance to the template disc laid on the target: the navigation
        potential (zero once inside: there the formation term arranges the swarm). Measured
        along the shortest path round the true obstacles with ``geodesic_reward``."""
        d = np.linalg.norm(target_ne[:, None, :] - pos_ne, axis=-1)
        if self.cfg.geodesic_reward:
            rows = self._true_row if idx is None else self._true_row[np.asarray(idx)]
            has = rows >= 0
            if has.any():
                g, _ = self._true_bank.distance_at(np.repeat(rows[has], self.n), pos_ne[has].reshape(-1, 2))
                g = g.reshape(-1, self.n)
                # inside an inflated disc or cut off: fall back to the straight distance
                d[has] = np.where(np.isfinite(g), np.maximum(g, d[has]), d[has])
        return np.maximum(d - self.arrive_r, 0.0)

    def _assigned_distance(self, p: np.ndarray) -> np.ndarray:
        # only worlds with a UAV near enough for the cap not to bind need the assignment
        near = (np.linalg.norm(p - self.target_ne_m[:, None], axis=-1).min(-1)
                < self.cfg.reward.anchor_distance_cap_m + 2 * self.arrive_r)
        return assigned_template_distance(p, self.target_ne_m, self.cfg.formation_spacing_m, near)

    def reset(self) -> np.ndarray:
        """Reset every world; returns the observation ``[B, N, obs_dim]``."""
        self._phi = np.zeros((self.b, self.n))
        self._formation_now = None
        self._reset_idx(np.arange(self.b))
        return self.observe()

    @property
    def world(self) -> World:
        return World(self.scenario, self.target_ne_m, self.obstacle_ne_m, self.obstacle_radius_m, self.obstacle_valid)

    # -- observation -------------------------------------------------------------------------
    def visible_obstacles(self, source: str | None = None):
        """Obstacle list each UAV sees: centres [B, N, K, 2], radii [B, N, K], valid [B, N, K]."""
        source = self.cfg.obstacle_source if source is None else source
        b, n, k = self.b, self.n, self.k
        ctr, rad, val = self.obstacle_ne_m, self.obstacle_radius_m, self.obstacle_valid
        if source in ("footprint", "footprint_map"):
            # the broadcast map (shared by the world's followers) and, for the observation rows,
            # the UAV's own local sensing (the proximity sensor every airframe flies with): a
            # follower the swarm has carried outside the leader's footprint is not blind. A local
            # disc already in the map (a track within 0.5 m) is left to the map's row.
            c, r, v = self.maps.arrays()
            # a map lists its tracks first: the columns past the longest list hold nothing
            used = np.flatnonzero(v.any(0))
            km = int(used[-1]) + 1 if len(used) else 1  # (one empty column: the planner still counts its queries)
            c, r, v = c[:, :km], r[:, :km], v[:, :km]
            mc, mr, mv = (np.broadcast_to(c[:, None], (b, n, km, 2)), np.broadcast_to(r[:, None], (b, n, km)),
                          np.broadcast_to(v[:, None], (b, n, km)))
            if source == "footprint_map" or k == 0:
                return mc, mr, mv
            lc, lr, lv = self.visible_obstacles("local")
            dup = ((np.linalg.norm(ctr[:, :, None] - c[:, None], axis=-1) < 0.5) & v[:, None]).any(-1)  # [B, K]
            lv = lv & ~dup[:, None]
            return (np.concatenate((mc, lc), axis=2), np.concatenate((mr, lr), axis=2), np.concatenate((mv, lv), axis=2))
        if source == "global":
            pe = self.cfg.perception
            if pe.position_std_m > 0:
                ctr = ctr + pe.position_std_m * self.rng.standard_normal(ctr.shape)
            if pe.radius_std_m > 0:
                rad = np.maximum(rad + pe.radius_std_m * self.rng.standard_normal(rad.shape), 0.05)
            if pe.miss_probability > 0:
                val = val & (self.rng.random(val.shape) >= pe.miss_probability)
            shape = (b, n, k)
            return (np.broadcast_to(ctr[:, None], shape + (2,)), np.broadcast_to(rad[:, None], shape),
                    np.broadcast_to(val[:, None], shape))
        if source == "truth":
            shape = (b, n, k)
            return (np.broadcast_to(ctr[:, None], shape + (2,)), np.broadcast_to(rad[:, None], shape),
                    np.broadcast_to(val[:, None], shape))
        if source == "local":
            p = self.state.pos_ned_m[..., :2]
            d = np.linalg.norm(ctr[:, None] - p[:, :, None], axis=-1) - rad[:, None]
            return (np.broadcast_to(ctr[:, None], (b, n, k, 2)), np.broadcast_to(rad[:, None], (b, n, k)),
                    val[:, None] & (d <= self.cfg.sensing_radius_m))
        # 'none'
        return np.zeros((b, n, 0, 2)), np.zeros((b, n, 0)), np.zeros((b, n, 0), bool)

    def route_targets(self, source: str, ctr: np.ndarray, rad: np.ndarray, val: np.ndarray,
                      planner: bool | None = None) -> np.ndarray:
        """The target block's point for every UAV ``[B, N, 2]``: the mission target, or with
        the planner (``planner``, default the config's) the route target round what the UAV
        knows (autonomy.policy.route)."""
        b, n = self.b, self.n
        tgt = np.broadcast_to(self.target_ne_m[:, None], (b, n, 2))
        if not (self.cfg.planner if planner is None else planner) or ctr.shape[-2] == 0:
            return tgt
        p = self.state.pos_ned_m[..., :2]
        sc = self.scenario
        shared = source in ("footprint", "global", "truth")
        if source == "global":  # the ablation plans on what it knows: the truth
            ctr, rad, val = self.visible_obstacles("truth")
        if source == "footprint":  # the route is planned on the broadcast map (one field per world)
            ctr, rad, val = self.visible_obstacles("footprint_map")
        if shared:  # one field per world
            groups = np.repeat(np.arange(b), n)
        if source == "footprint":  # kept while the map holds every route (FootprintMaps.route_version)
            versions = self.maps.route_version * 1000003 + self._episode
        elif shared:  # the truth: the whole arena's field of each world, built once per world
            versions = self._episode.copy()
        else:  # each UAV its own map: a field per query, never kept
            groups, versions = None, None
        # 'global' plans on the truth, as the critic's 'truth' observation does: one bank serves both
        key = "truth" if source == "global" else source
        if key == "truth":
            bank = self._truth_route_bank()
        else:
            bank = self._route_banks.get(key)
            if bank is None:
                bank = self._route_banks[key] = FieldBank(b if shared else b * n, self.cfg.route.resolution_m)
        if key == "truth":  # the critic asks right after the actor: the answer of the same inputs
            inputs = (p, versions, self.target_ne_m, self.obstacle_ne_m, self.obstacle_radius_m, self.obstacle_valid)
            memo = self._truth_route_memo
            if memo is not None and all(np.array_equal(a, c) for a, c in zip(inputs, memo[0])):
                return memo[1].copy()
        ref = None
        if self.cfg.route_reference == "centroid":  # every UAV sees the whole swarm (its states are broadcast)
            ref = np.broadcast_to(p.mean(axis=1, keepdims=True), (b, n, 2)).reshape(-1, 2)
        out = route_targets_batched(p.reshape(-1, 2), tgt.reshape(-1, 2), ctr.reshape(b * n, -1, 2), rad.reshape(b * n, -1),
                                    val.reshape(b * n, -1), arena_north=sc.arena_north_m, arena_east=sc.arena_east_m,
                                    cfg=self.cfg.route, bank=bank, groups=groups, stats=self.route_stats,
                                    versions=versions, reference_ne=ref, build=key != "truth")
        out = out.reshape(b, n, 2)
        if key == "truth":
            self._truth_route_memo = (tuple(np.array(a, copy=True) for a in inputs), out.copy())
        return out

    def _truth_route_bank(self) -> FieldBank:
        """The planner's fields on the truth (the critic's state, the 'global' actor): one per
        world over the whole arena, built when the world is new (a pool world's once, in the
        pool), never per step; every world due in one kernel call."""
        b = self.b
        bank = self._route_banks.get("truth")
        if bank is None:
            bank = self._route_banks["truth"] = FieldBank(b, self.cfg.route.resolution_m)
        due = np.flatnonzero(bank.version != self._episode)
        if len(due):
            sc = self.scenario
            if self.pool is not None:
                src, rows = self.pool.true_fields(self._pool_idx[due], sc, self.cfg.route, self.route_stats)
                bank.copy_rows(due, src, rows)
            else:
                has = due[self.obstacle_valid[due].any(-1)]
                none = np.zeros((len(has), 2))
                bank.build(has, self.obstacle_ne_m[has], self.obstacle_radius_m[has], self.obstacle_valid[has],
                           self.target_ne_m[has], none, none, sc.arena_north_m, sc.arena_east_m, self.cfg.route,
                           window=False)
                self.route_stats["truth_fields"] = self.route_stats.get("truth_fields", 0) + len(has)
            bank.version[due] = self._episode[due]
        return bank

    def observe(self, source: str | None = None, planner: bool | None = None) -> np.ndarray:
        p = self.state.pos_ned_m[..., :2]
        v = self.state.vel_ned_m_s[..., :2]
        b, n = self.b, self.n
        source = self.cfg.obstacle_source if source is None else source
        ctr, rad, val = self.visible_obstacles(source)
        return build_observation(
            p, v,
            np.broadcast_to(p[:, None], (b, n, n, 2)), np.broadcast_to(v[:, None], (b, n, n, 2)),
            np.broadcast_to(self._not_self, (b, n, n)),
            self.route_targets(source, ctr, rad, val, planner),
            ctr, rad, val, n, self.obs_cfg)

    def global_state(self) -> np.ndarray:
        """The critic's agent-specific global state ``[B, N, obs_dim + GLOBAL_EXTRA_DIM]``:
        the observation with true obstacles, plus swarm-level features no single UAV sees."""
        obs = self.observe("truth")
        p = self.state.pos_ned_m[..., :2]
        cen = p.mean(axis=1, keepdims=True)
        to_cen = np.clip((cen - p) / self.obs_cfg.observation_distance_m, -1, 1)
        rel_t = self.target_ne_m[:, None] - cen
        dist_t = np.linalg.norm(rel_t, axis=-1)
        memo = self._formation_now  # the step's, while the positions are the ones it left
        if memo is not None and np.array_equal(memo[0], p):
            h, own = memo[1], memo[2]
        else:
            h, own = formation_error(p, self.cfg.formation_spacing_m)
        clip = self.obs_cfg.target_distance_clip_m
        extra = np.concatenate((
            to_cen,
            np.broadcast_to(rel_t / np.maximum(dist_t, 1e-6)[..., None], (self.b, self.n, 2)),
            np.broadcast_to(np.minimum(dist_t, clip)[..., None] / clip, (self.b, self.n, 1)),
            np.broadcast_to(np.minimum(h, 2.0)[:, None, None] / 2.0, (self.b, self.n, 1)),
            np.minimum(own, 2.0)[..., None] / 2.0,
            np.broadcast_to((self.steps / self.max_steps_w)[:, None, None], (self.b, self.n, 1)),
        ), axis=-1).astype(np.float32)
        return np.concatenate((obs, extra), axis=-1)

    def _uav_closing(self, p: np.ndarray, v: np.ndarray, d2_pair: np.ndarray, d_uav: np.ndarray) -> np.ndarray:
        """Closing speed on the nearest neighbour, m/s (>= 0), times how deep in the UAV warning
        band it is ((w - d) / w; 0 outside it): RewardConfig.uav_closing_weight's signal."""
        w = self.cfg.reward.warning_distance_m
        j = d2_pair.argmin(-1)[..., None]  # [B, N, 1]
        rel = np.take_along_axis(p, j, 1) - p
        rel /= np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-6)
        closing = np.maximum(((v - np.take_along_axis(v, j, 1)) * rel).sum(-1), 0.0)
        return closing * np.clip((w - d_uav) / w, 0.0, 1.0)

    # -- step ---------------------------------------------------------------------------------
    def step(self, accel_ne_m_s2: np.ndarray) -> StepResult:
        a = np.asarray(accel_ne_m_s2, dtype=np.float64)
        if a.shape != (self.b, self.n, 2):
            raise EnvConfigError(f"action must be accel_ne_m_s2 of shape {(self.b, self.n, 2)}, got {a.shape}")
        if not np.isfinite(a).all():
            raise EnvConfigError("action holds NaN/inf; check the policy output")
        cfg, rc = self.cfg, self.cfg.reward
        frozen = self.finished.copy()
        prev = self.state
        self._accel_cmd[..., :2] = a
        pos_sp = prev.pos_ned_m.copy()
        pos_sp[..., 2] = self.altitude_ned_m  # altitude hold in ACCEL mode
        cmd = Command(MODE_ACCEL, pos_sp, np.zeros_like(pos_sp), self._accel_cmd, prev.yaw_rad)
        dt = cfg.dt_s / cfg.substeps
        st = prev
        for _ in range(cfg.substeps):
            st = step(st, cmd, self.airframe, dt, update_yaw_=False)
        if frozen.any():  # finished worlds (no autoreset) stay where they ended
            for name in ("pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2"):
                getattr(st, name)[frozen] = getattr(prev, name)[frozen]
        self.state = st
        self.steps += ~frozen
        if self.maps is not None:  # the leader (UAV 0) captures; the followers' maps get it later
            self.maps.capture(self.steps, st.pos_ned_m[:, 0, :2], self.obstacle_ne_m, self.obstacle_radius_m,
                              self.obstacle_valid, active=~frozen)

        p = st.pos_ned_m[..., :2]
        col = detect_collisions(p, self.world, safety_distance_m=rc.safety_distance_m,
                                body_radius_m=self.airframe.body_radius_m)
        hit = col.any  # [B, N]
        # nearest neighbour and obstacle surface distances for the proximity penalty
        dn = p[:, :, None, 0] - p[:, None, :, 0]
        de = p[:, :, None, 1] - p[:, None, :, 1]
        d2_pair = np.where(self._not_self, dn * dn + de * de, np.inf)
        d_uav = np.sqrt(d2_pair.min(-1))
        if self.k:
            dc = np.linalg.norm(p[:, :, None] - self.obstacle_ne_m[:, None], axis=-1) - self.obstacle_radius_m[:, None]
            dc = np.where(self.obstacle_valid[:, None], dc, np.inf)
            nearest = dc.argmin(-1)  # [B, N]
            d_obs = np.take_along_axis(dc, nearest[..., None], -1)[..., 0]
            prox = proximity_penalty(d_obs, rc, rc.obstacle_warning_distance_m) + proximity_penalty(d_uav, rc)
            if rc.closing_weight > 0:
                w = rc.obstacle_warning_distance_m
                to_c = np.take_along_axis(self.obstacle_ne_m, nearest.reshape(self.b, -1, 1), 1) - p  # [B, N, 2]
                to_c /= np.maximum(np.linalg.norm(to_c, axis=-1, keepdims=True), 1e-6)
                closing = np.maximum((st.vel_ned_m_s[..., :2] * to_c).sum(-1), 0.0)
                prox = prox + rc.closing_weight / max(rc.proximity_weight, 1e-9) * closing * np.clip((w - d_obs) / w, 0.0, 1.0)
        else:
            prox = proximity_penalty(d_uav, rc)
        if rc.uav_closing_weight > 0 and self.n > 1:
            prox = prox + rc.uav_closing_weight / max(rc.proximity_weight, 1e-9) * self._uav_closing(p, st.vel_ned_m_s[..., :2], d2_pair, d_uav)
        h, own = formation_error(p, cfg.formation_spacing_m)
        phi = self._disc_distance(p, self.target_ne_m)
        centroid_dist = np.linalg.norm(p.mean(axis=1) - self.target_ne_m, axis=-1)

        reward = (rc.navigation_weight * (self._phi - phi)
                  - rc.anchor_weight * np.minimum(self._assigned_distance(p), rc.anchor_distance_cap_m)
                  - rc.formation_weight * 0.5 * (h[:, None] + own)
                  - rc.proximity_weight * prox
                  - rc.collision_penalty * hit)
        self._phi = phi
        collision = hit.any(-1) & ~frozen
        success = (centroid_dist <= cfg.success_radius_m) & (h <= cfg.formation_tolerance_m) & ~frozen
        if cfg.end_on_collision:
            success &= ~collision
        reward = reward + rc.success_bonus * success[:, None]
        timeout = (self.steps >= self.max_steps_w) & ~frozen
        done = success | timeout | (collision if cfg.end_on_collision else False)
        reward = np.where(frozen[:, None], 0.0, reward)
        result = StepResult(None, reward, done, success, collision, timeout & ~success & ~(collision & cfg.end_on_collision),
                            self.steps.copy(), h, centroid_dist)
        if cfg.autoreset:
            ended = np.flatnonzero(done)
            self._reset_idx(ended)
            if len(ended):  # the critic's formation features of the new episodes' starts
                h, own = h.copy(), own.copy()
                h[ended], own[ended] = formation_error(self.state.pos_ned_m[ended, :, :2], cfg.formation_spacing_m)
        else:
            self.finished |= done
        self._formation_now = (self.state.pos_ned_m[..., :2].copy(), h, own)
        result.obs = self.observe()
        return result
