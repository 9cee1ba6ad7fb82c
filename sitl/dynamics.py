"""Batched multirotor point-mass dynamics: named pure stages over arrays, UAV axis after batch.

Every array is ``[B, N, ...]`` (B environments, N UAVs); frame NED, metres, seconds,
radians. One step is::

    update_wind -> desired_velocity -> command_acceleration -> apply_drag
                -> update_velocity -> update_position -> ground_contact -> update_yaw

The model is what a multirotor looks like from above its autopilot's position/velocity
loops (as ArduPilot's and PX4's SITL see it from a companion computer):

- **Velocity setpoint**: the autopilot's velocity loop gives a first-order response with
  time constant ``tau_s``: ``v(t) = v_sp + (v0 - v_sp) exp(-t / tau_s)`` while the
  acceleration limit is not reached. The discrete gain ``(1 - exp(-dt/tau)) / dt`` makes the
  sampled response exact for any ``dt``. The loop feeds forward the drag it expects (still
  air), so only wind disturbs it.
- **Position setpoint**: a P loop (``pos_gain_per_s``) to a velocity, clipped to the
  limits, then as above.
- **Acceleration setpoint** (what the formation policy outputs): the horizontal thrust
  acceleration follows the setpoint directly, and linear drag ``-drag_per_s * (v - wind)``
  acts on it, so a constant ``a`` gives ``v(t) = a / c (1 - exp(-c t))``, up to the speed
  limit. Altitude is held by the position loop on ``pos_ned_m[..., 2]``.
- **Idle** (disarmed): no thrust. On the ground the vehicle rests; in the air it falls.
- Limits: horizontal speed ``max_speed_m_s`` (the paper's [-1, 1] m/s), horizontal
  acceleration ``max_accel_m_s2``, climb and descent rates.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from .world import World

__all__ = [
    "DEFAULT_AIRFRAME",
    "Airframe",
    "AIRFRAMES",
    "VehicleState",
    "Command",
    "WindConfig",
    "Collisions",
    "MODE_IDLE",
    "MODE_POSITION",
    "MODE_VELOCITY",
    "MODE_ACCEL",
    "GRAVITY_M_S2",
    "initial_state",
    "hold_command",
    "update_wind",
    "desired_velocity",
    "command_acceleration",
    "apply_drag",
    "velocity_loop_gain",
    "update_velocity",
    "update_position",
    "ground_contact",
    "update_yaw",
    "step",
    "detect_collisions",
    "detect_collisions_reference",
]

MODE_IDLE, MODE_POSITION, MODE_VELOCITY, MODE_ACCEL = 0, 1, 2, 3
GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class Airframe:
    """A multirotor as measurable numbers (not an ``if vehicle == ...`` chain)."""

    name: str = "quad_1kg"
    mass_kg: float = 1.0
    max_speed_m_s: float = 1.0
    """Horizontal speed limit; the paper's velocity range is [-1, 1] m/s."""
    max_accel_m_s2: float = 2.0
    """Horizontal acceleration limit (tilt limit of about 11 degrees)."""
    max_climb_m_s: float = 1.5
    max_descent_m_s: float = 1.0
    tau_s: float = 0.25
    """Time constant of the autopilot's velocity loop (first-order response)."""
    drag_per_s: float = 0.25
    """Linear drag coefficient c in a = -c v (MPE's damping 0.25 per second at dt 0.1 s)."""
    pos_gain_per_s: float = 1.0
    """P gain of the position loop: velocity command = gain x position error."""
    yaw_rate_max_rad_s: float = 1.5
    body_radius_m: float = 0.1
    """Half the rotor-tip span, for obstacle contact."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "name" and not (np.isfinite(getattr(self, f.name)) and getattr(self, f.name) > 0):
                raise ValueError(f"airframe {self.name!r}: {f.name} must be a finite positive number, got {getattr(self, f.name)!r}")


AIRFRAMES: dict[str, Airframe] = {
    "quad_1kg": Airframe(),
    "quad_racer": Airframe(name="quad_racer", mass_kg=0.6, max_speed_m_s=3.0, max_accel_m_s2=6.0, tau_s=0.12,
                           drag_per_s=0.35, body_radius_m=0.08),
}

DEFAULT_AIRFRAME: Airframe = AIRFRAMES["quad_1kg"]
"""The airframe the simulator, the training env and the flying agent share by default; the
policy's action layer, the shield and the observation read its constants from here."""


@dataclass
class VehicleState:
    """State of B x N vehicles (mutable container of arrays; stages return new arrays)."""

    pos_ned_m: np.ndarray       # [B, N, 3]
    vel_ned_m_s: np.ndarray     # [B, N, 3]
    accel_ned_m_s2: np.ndarray  # [B, N, 3] net acceleration of the last step (the IMU's view)
    yaw_rad: np.ndarray         # [B, N]
    wind_ned_m_s: np.ndarray    # [B, 1, 3] one wind per environment

    def copy(self) -> "VehicleState":
        return VehicleState(*(getattr(self, f.name).copy() for f in fields(self)))


@dataclass
class Command:
    """Setpoints of B x N vehicles. ``mode`` is an int (all alike, fast path) or [B, N]."""

    mode: int | np.ndarray
    pos_ned_m: np.ndarray       # [B, N, 3]  (z is the altitude hold in ACCEL mode)
    vel_ned_m_s: np.ndarray     # [B, N, 3]
    accel_ned_m_s2: np.ndarray  # [B, N, 3]  (only north/east are used)
    yaw_rad: np.ndarray         # [B, N]


@dataclass(frozen=True)
class WindConfig:
    """Gusts as an Ornstein-Uhlenbeck process around a mean wind (per environment)."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_time_s: float = 2.0

    @property
    def active(self) -> bool:
        return self.gust_std_m_s > 0 or any(self.mean_ned_m_s)


@dataclass(frozen=True)
class Collisions:
    obstacle: np.ndarray        # [B, N] bool: body within an obstacle disc
    uav: np.ndarray             # [B, N] bool: closer than the safety distance to another UAV
    bounds: np.ndarray          # [B, N] bool: outside the arena
    min_separation_m: np.ndarray  # [B] closest pair distance (inf for N = 1)

    @property
    def any(self) -> np.ndarray:
        return self.obstacle | self.uav | self.bounds


def initial_state(pos_ned_m: np.ndarray, yaw_rad: np.ndarray | float = 0.0) -> VehicleState:
    pos = np.asarray(pos_ned_m, dtype=np.float64)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"pos_ned_m must be [B, N, 3], got shape {pos.shape}")
    b, n, _ = pos.shape
    return VehicleState(pos.copy(), np.zeros_like(pos), np.zeros_like(pos),
                        np.broadcast_to(np.asarray(yaw_rad, np.float64), (b, n)).copy(), np.zeros((b, 1, 3)))


def hold_command(state: VehicleState, mode: int = MODE_IDLE) -> Command:
    """Setpoints that hold the current position (and yaw)."""
    z = np.zeros_like(state.pos_ned_m)
    return Command(mode, state.pos_ned_m.copy(), z, z.copy(), state.yaw_rad.copy())


# ---- stages -------------------------------------------------------------------------------

def update_wind(wind: np.ndarray, cfg: WindConfig, dt: float, rng: np.random.Generator | None) -> np.ndarray:
    """One exact OU step: mean reversion over ``gust_time_s`` with stationary std ``gust_std_m_s``."""
    if not cfg.active:
        return wind
    mean = np.asarray(cfg.mean_ned_m_s)
    a = np.exp(-dt / cfg.gust_time_s)
    noise = rng.standard_normal(wind.shape) if rng is not None and cfg.gust_std_m_s > 0 else 0.0
    return mean + (wind - mean) * a + cfg.gust_std_m_s * np.sqrt(1 - a * a) * noise


def _clip_horizontal(v: np.ndarray, limit: float) -> np.ndarray:
    h2 = v[..., 0] ** 2 + v[..., 1] ** 2
    scale = np.minimum(1.0, limit / np.sqrt(np.maximum(h2, 1e-18)))
    out = v.copy()
    out[..., 0] *= scale
    out[..., 1] *= scale
    return out


def _clip_vertical(vz: np.ndarray, af: Airframe) -> np.ndarray:
    return np.clip(vz, -af.max_climb_m_s, af.max_descent_m_s)  # NED: negative z-rate climbs


def desired_velocity(state: VehicleState, cmd: Command, af: Airframe) -> np.ndarray:
    """Velocity the autopilot aims for, [B, N, 3] (z always from the altitude/vz loop)."""
    if isinstance(cmd.mode, (int, np.integer)) and cmd.mode == MODE_ACCEL:
        # fast path (the batched training env): only the altitude loop's vertical speed matters
        v = np.zeros_like(state.vel_ned_m_s)
        v[..., 2] = _clip_vertical((cmd.pos_ned_m[..., 2] - state.pos_ned_m[..., 2]) * af.pos_gain_per_s, af)
        return v
    from_pos = (cmd.pos_ned_m - state.pos_ned_m) * af.pos_gain_per_s
    if isinstance(cmd.mode, (int, np.integer)):
        v = cmd.vel_ned_m_s if cmd.mode == MODE_VELOCITY else from_pos
    else:
        v = np.where((cmd.mode == MODE_VELOCITY)[..., None], cmd.vel_ned_m_s, from_pos)
    v = _clip_horizontal(v, af.max_speed_m_s)
    v[..., 2] = _clip_vertical(v[..., 2], af)
    return v


def velocity_loop_gain(tau_s: float, dt: float) -> float:
    """Gain (1/s) of the exact-discrete first-order velocity loop: a step held for ``dt``
    moves the velocity ``1 - exp(-dt / tau_s)`` of the way to the setpoint."""
    return float((1.0 - np.exp(-dt / tau_s)) / dt)


def command_acceleration(state: VehicleState, cmd: Command, v_des: np.ndarray, af: Airframe, dt: float) -> np.ndarray:
    """Thrust acceleration (gravity compensated) the vehicle produces, [B, N, 3], limited.

    Velocity/position modes: exact-discrete first-order loop plus expected-drag feedforward.
    Acceleration mode: the horizontal setpoint itself; z still from the altitude loop.
    """
    gain = velocity_loop_gain(af.tau_s, dt)
    a = (v_des - state.vel_ned_m_s) * gain + af.drag_per_s * state.vel_ned_m_s
    if isinstance(cmd.mode, (int, np.integer)):
        if cmd.mode == MODE_ACCEL:
            a[..., :2] = cmd.accel_ned_m_s2[..., :2]
        elif cmd.mode == MODE_IDLE:
            a[:] = 0.0
    else:
        acc = (cmd.mode == MODE_ACCEL)[..., None]
        a[..., :2] = np.where(acc, cmd.accel_ned_m_s2[..., :2], a[..., :2])
        a = np.where((cmd.mode == MODE_IDLE)[..., None], 0.0, a)
    a = _clip_horizontal(a, af.max_accel_m_s2)
    return a


def apply_drag(state: VehicleState, a_thrust: np.ndarray, af: Airframe, idle: np.ndarray | bool) -> np.ndarray:
    """Net acceleration: thrust - drag (relative to the air) + gravity where idle."""
    a = a_thrust - af.drag_per_s * (state.vel_ned_m_s - state.wind_ned_m_s)
    if np.any(idle):
        a[..., 2] += np.where(idle, GRAVITY_M_S2, 0.0) if not isinstance(idle, bool) else GRAVITY_M_S2
    return a


def update_velocity(vel: np.ndarray, a_net: np.ndarray, af: Airframe, dt: float) -> np.ndarray:
    v = _clip_horizontal(vel + a_net * dt, af.max_speed_m_s)
    return v


def update_position(pos: np.ndarray, vel: np.ndarray, dt: float) -> np.ndarray:
    """Semi-implicit Euler: the new velocity moves the vehicle."""
    return pos + vel * dt


def ground_contact(pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ground is ``down = 0``; a vehicle on it stops (friction). Returns pos, vel, on_ground."""
    on_ground = pos[..., 2] >= 0.0
    if not on_ground.any():
        return pos, vel, on_ground
    pos = pos.copy()
    pos[..., 2] = np.minimum(pos[..., 2], 0.0)
    vel = np.where(on_ground[..., None] & (vel[..., 2:3] >= 0.0), 0.0, vel)
    return pos, vel, on_ground


def _wrap(angle: np.ndarray) -> np.ndarray:
    # to [-pi, pi]; rounding is several times cheaper than the float modulo on big arrays
    return angle - (2 * np.pi) * np.round(angle / (2 * np.pi))


def update_yaw(yaw: np.ndarray, yaw_sp: np.ndarray, af: Airframe, dt: float) -> np.ndarray:
    lim = af.yaw_rate_max_rad_s * dt
    return _wrap(yaw + np.clip(_wrap(yaw_sp - yaw), -lim, lim))


def step(state: VehicleState, cmd: Command, af: Airframe, dt: float, *, wind: WindConfig = WindConfig(),
         rng: np.random.Generator | None = None, update_yaw_: bool = True) -> VehicleState:
    """Advance all vehicles by ``dt`` seconds; returns a new state (inputs untouched)."""
    wind_v = update_wind(state.wind_ned_m_s, wind, dt, rng)
    state = replace(state, wind_ned_m_s=wind_v)
    v_des = desired_velocity(state, cmd, af)
    a_thrust = command_acceleration(state, cmd, v_des, af, dt)
    if isinstance(cmd.mode, (int, np.integer)):
        idle = cmd.mode == MODE_IDLE
    else:
        idle = cmd.mode == MODE_IDLE
    a_net = apply_drag(state, a_thrust, af, idle)
    vel = update_velocity(state.vel_ned_m_s, a_net, af, dt)
    vel[..., 2] = np.where(idle, vel[..., 2], _clip_vertical(vel[..., 2], af))
    pos = update_position(state.pos_ned_m, vel, dt)
    pos, vel, _ = ground_contact(pos, vel)
    yaw = update_yaw(state.yaw_rad, cmd.yaw_rad, af, dt) if update_yaw_ else state.yaw_rad
    return VehicleState(pos, vel, (vel - state.vel_ned_m_s) / dt, yaw, wind_v)


def detect_collisions(pos_ne_m: np.ndarray, world: World, *, safety_distance_m: float = 0.2,
                      body_radius_m: float = 0.1, active: np.ndarray | None = None) -> Collisions:
    """Contacts of B x N vehicles at ``pos_ne_m`` [B, N, 2] (or [B, N, 3]: UAV pairs then use
    the 3-D distance) against ``world`` (batch B); obstacles are vertical cylinders.

    ``active`` [B, N] masks vehicles that exist (e.g. on the ground, or padding in a
    mixed-size batch); inactive vehicles collide with nothing.

    Big batches (``_COMPILED_MIN_PAIRS`` vehicle pairs and more) go through a compiled loop
    (numba, loaded on first use) that computes what :func:`detect_collisions_reference` does,
    bit for bit; small ones (a SITL tick) stay in numpy and never load numba.
    """
    full = np.asarray(pos_ne_m)
    b, n = full.shape[0], full.shape[1]
    if b * n * n < _COMPILED_MIN_PAIRS or full.dtype != np.float64 or not _numba_available():
        return detect_collisions_reference(full, world, safety_distance_m=safety_distance_m,
                                           body_radius_m=body_radius_m, active=active)
    act = np.ones((b, n), bool) if active is None else np.ascontiguousarray(active, bool)
    cfg = world.config
    hit_obs, hit_uav, out = np.empty((b, n), bool), np.empty((b, n), bool), np.empty((b, n), bool)
    sep = np.empty(b)
    _compiled_collisions()(np.ascontiguousarray(full), np.ascontiguousarray(world.obstacle_ne_m, np.float64),
                           np.ascontiguousarray(world.obstacle_radius_m, np.float64),
                           np.ascontiguousarray(world.obstacle_valid, bool), act, float(body_radius_m),
                           float(safety_distance_m ** 2), float(cfg.arena_north_m[0]), float(cfg.arena_north_m[1]),
                           float(cfg.arena_east_m[0]), float(cfg.arena_east_m[1]), hit_obs, hit_uav, out, sep)
    return Collisions(hit_obs, hit_uav, out, sep)


_COMPILED_MIN_PAIRS = 1 << 14


def _collisions_loop(pos, obs_ne, obs_r, obs_valid, active, body_r, safety2, n_lo, n_hi, e_lo, e_hi,
                     hit_obs, hit_uav, out, sep):
    """The reference's sums in the same order, per vehicle: obstacles, then the nearest other vehicle."""
    b, n, dim = pos.shape
    k = obs_ne.shape[1]
    for w in range(b):
        best = np.inf
        for i in range(n):
            pn, pe = pos[w, i, 0], pos[w, i, 1]
            hit = False
            for j in range(k):
                if obs_valid[w, j]:
                    dn, de = pn - obs_ne[w, j, 0], pe - obs_ne[w, j, 1]
                    reach = obs_r[w, j] + body_r
                    if dn * dn + de * de < reach * reach:
                        hit = True
                        break
            d2_min = np.inf
            if active[w, i]:
                for j in range(n):
                    if j != i and active[w, j]:
                        dn, de = pn - pos[w, j, 0], pe - pos[w, j, 1]
                        d2 = dn * dn + de * de
                        if dim == 3:
                            dd = pos[w, i, 2] - pos[w, j, 2]
                            d2 = d2 + dd * dd
                        if d2 < d2_min or d2 != d2:  # NaN wins, as in numpy's min
                            d2_min = d2
            a = active[w, i]
            hit_obs[w, i] = hit and a
            hit_uav[w, i] = d2_min < safety2 and a
            out[w, i] = (pn < n_lo or pn > n_hi or pe < e_lo or pe > e_hi) and a
            if d2_min < best or d2_min != d2_min:
                best = d2_min
        sep[w] = np.sqrt(best)


_collisions_jit = None


def _numba_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def _compiled_collisions():
    """:func:`_collisions_loop` compiled (``cache=True``) on first use: numba (~0.7 s, ~65 MB) loads
    only in a process that checks big batches."""
    global _collisions_jit
    if _collisions_jit is None:
        from numba import njit

        _collisions_jit = njit(cache=True)(_collisions_loop)
    return _collisions_jit


def detect_collisions_reference(pos_ne_m: np.ndarray, world: World, *, safety_distance_m: float = 0.2,
                      body_radius_m: float = 0.1, active: np.ndarray | None = None) -> Collisions:
    """:func:`detect_collisions` in array operations over [B, N, K] and [B, N, N]: the reference
    its compiled loop is tested against."""
    full = np.asarray(pos_ne_m)
    p = full[..., :2]
    b, n, _ = p.shape
    if active is None:
        active = np.ones((b, n), bool)
    # squared distances throughout: the sqrt is taken once, for the minimum separation
    # obstacles: [B, N, K]
    dn = p[:, :, None, 0] - world.obstacle_ne_m[:, None, :, 0]
    de = p[:, :, None, 1] - world.obstacle_ne_m[:, None, :, 1]
    reach = world.obstacle_radius_m[:, None, :] + body_radius_m
    hit_obs = ((dn * dn + de * de < reach * reach) & world.obstacle_valid[:, None, :]).any(-1)
    # pairs: [B, N, N]
    dn = p[:, :, None, 0] - p[:, None, :, 0]
    de = p[:, :, None, 1] - p[:, None, :, 1]
    d2 = dn * dn + de * de
    if full.shape[-1] == 3:  # given altitudes, UAV pairs are separated in 3-D (one climbing under another is not a contact)
        dd = full[:, :, None, 2] - full[:, None, :, 2]
        d2 = d2 + dd * dd
    pair_ok = active[:, :, None] & active[:, None, :] & ~np.eye(n, dtype=bool)[None]
    d2 = np.where(pair_ok, d2, np.inf)
    d2_min_each = d2.min(-1)
    hit_uav = d2_min_each < safety_distance_m ** 2
    cfg = world.config
    out = ((p[..., 0] < cfg.arena_north_m[0]) | (p[..., 0] > cfg.arena_north_m[1])
           | (p[..., 1] < cfg.arena_east_m[0]) | (p[..., 1] > cfg.arena_east_m[1]))
    return Collisions(hit_obs & active, hit_uav & active, out & active, np.sqrt(d2_min_each.min(-1)))
