"""Motor-level quad-X rigid body over N vehicles: the physics real firmware flies (issue 28).

Where ``sitl.dynamics`` models a multirotor as its autopilot's position loops look from
above, this module models what the autopilot's motor outputs do: four rotors on an X frame,
thrust from each motor's PWM, the rotors' reaction torque, drag, gravity and the ground. It
is what the ArduPilot JSON backend (``sitl.ardupilot_json``) steps for every vehicle in one
call per physics step (numpy over the vehicle axis, no Python loop over vehicles).

Conventions: world NED (m, m/s), body FRD; attitude a unit quaternion ``[w, x, y, z]`` that
rotates body vectors into NED; body rates rad/s.

Motor model (the facts ArduPilot's own SITL multicopter frame uses, so that the firmware's
thrust linearisation inverts it exactly):

- PWM to command: ``c = (pwm - pwm_lo) / (pwm_hi - pwm_lo)`` clipped to [0, 1], where
  ``pwm_lo = MOT_PWM_MIN + MOT_SPIN_MIN (MOT_PWM_MAX - MOT_PWM_MIN)`` and ``pwm_hi`` the
  same with MOT_SPIN_MAX; the command may change by at most ``slew_per_s`` per second.
- Thrust fraction ``f = (1 - e) c + e c^2`` with ``e = MOT_THST_EXPO``; per-motor thrust
  ``T = f m g / (4 MOT_THST_HOVER)``, so all four at ``f = MOT_THST_HOVER`` hold the weight.
- Quad-X order of ArduPilot's AP_Motors: MOT_1 front-right (45 deg) CCW, MOT_2 rear-left
  (-135 deg) CCW, MOT_3 front-left (-45 deg) CW, MOT_4 rear-right (135 deg) CW; a motor at
  bearing ``a`` from the nose (positive to the right) sits at ``arm (cos a, sin a, 0)``.
- Reaction torque about body z: ``+yaw_factor c k d T`` (CCW rotors, yaw factor +1, push the
  nose right, as AP_Motors' mixer assumes).
- Drag: linear ``-k1 v`` (rotor momentum drag) and quadratic ``-k2 |v| v`` (bluff body),
  rotational damping ``-kr omega``.
- Ground (NED z >= ground): the vehicle rests level at its yaw, not moving, until thrust
  exceeds its weight; the accelerometer reads the reaction, ``(0, 0, -g)`` in body axes.

The IMU output is noise-free: the firmware's SITL layer adds its own sensor noise.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .dynamics import GRAVITY_M_S2

__all__ = [
    "QUADX_PARM",
    "QuadXParams",
    "RigidBodyState",
    "MOTOR_BEARING_DEG",
    "MOTOR_YAW_FACTOR",
    "read_parm",
    "pwm_to_command",
    "thrust_fraction",
    "quat_to_dcm",
    "euler_to_quat",
    "initial_rigid_state",
    "motor_forces",
    "rigid_step",
    "rigid_step_fast",
]

QUADX_PARM = Path(__file__).resolve().parent / "params" / "quadx_json.parm"
"""Our quad-X parameter file for ArduCopter (``--defaults copter.parm,<this>``); the model
reads its MOT_* values from the same file."""

# ArduPilot quad-X, motors 1..4 (AP_Motors' matrix order; servo outputs 1..4)
MOTOR_BEARING_DEG = np.array([45.0, -135.0, -45.0, 135.0])
MOTOR_YAW_FACTOR = np.array([1.0, 1.0, -1.0, -1.0])  # +1 CCW, -1 CW (seen from above)


def read_parm(path: str | Path) -> dict[str, float]:
    """NAME VALUE lines of an ArduPilot .parm file (``#`` starts a comment; comma or blanks)."""
    out: dict[str, float] = {}
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].replace(",", " ").split()
        if len(line) >= 2:
            out[line[0]] = float(line[1])
    return out


@dataclass(frozen=True)
class QuadXParams:
    """The airframe: ArduPilot's default SITL quad (3 kg, 0.35 m) with our MOT_* settings."""

    mass_kg: float = 3.0
    arm_m: float = 0.35
    """Distance of each rotor from the centre (ArduPilot's frame puts rotors at its 'diagonal
    size' from the centre; the stock copter gains are tuned on it)."""
    pwm_min: float = 1000.0
    pwm_max: float = 2000.0
    spin_min: float = 0.15
    spin_max: float = 0.95
    thrust_expo: float = 0.65
    hover_thrust: float = 0.39
    slew_per_s: float = 150.0
    """Largest change of command per second (ArduPilot's frame: 150)."""
    yaw_torque_per_thrust_m: float = 0.0175
    """k d: reaction torque per newton of thrust at full command (0.05 x 0.35 m)."""
    inertia_kg_m2: tuple[float, float, float] = (0.0230, 0.0230, 0.0459)
    """Roll, pitch, yaw: half the mass on a ring of the frame's radius (0.25 / 0.5 m (d/2)^2)."""
    drag_linear_per_s: float = 0.25
    """Rotor momentum drag as a linear term (a = -k v), per s."""
    drag_quadratic_per_m: float = 0.043
    """Bluff-body drag (a = -k |v| v): 45 degrees of tilt hold 15 m/s, per m."""
    rot_damping_per_s: float = 0.06
    """Rotational air resistance (alpha = -k omega), per s."""
    ground_down_m: float = 0.0
    """NED z of the ground below each vehicle's start (its home altitude)."""
    rotor_xy_m: tuple[float, ...] = ()
    """Body (forward, right) positions of rotors 1..4, m, as 8 numbers (x1, y1, .. x4, y4);
    empty: the symmetric X at ``arm_m`` and MOTOR_BEARING_DEG. A firmware whose mixer assumes
    another geometry (PX4's CA_ROTORn_PX/PY) gets the rotors where it thinks they are. The
    motor order and spin directions stay ArduPilot's quad-X (MOTOR_YAW_FACTOR)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if f.name not in ("ground_down_m", "rotor_xy_m") and not all(math.isfinite(x) and x >= 0 for x in vals):
                raise ValueError(f"QuadXParams.{f.name} must be finite and >= 0, got {v!r}")
        if not (0 < self.hover_thrust < 1 and 0 <= self.thrust_expo < 1 and self.mass_kg > 0):
            raise ValueError("hover_thrust in (0, 1), thrust_expo in [0, 1), mass_kg > 0")
        if not (self.pwm_min < self.pwm_max and 0 <= self.spin_min < self.spin_max <= 1):
            raise ValueError("need pwm_min < pwm_max and 0 <= spin_min < spin_max <= 1")
        if self.rotor_xy_m and (len(self.rotor_xy_m) != 8 or not all(math.isfinite(x) for x in self.rotor_xy_m)):
            raise ValueError(f"rotor_xy_m: 8 finite numbers (x, y of rotors 1..4), got {self.rotor_xy_m!r}")

    @classmethod
    def from_parm(cls, path: str | Path = QUADX_PARM, **overrides) -> "QuadXParams":
        """The model of a parameter file: MOT_PWM_MIN/MAX, MOT_SPIN_MIN/MAX, MOT_THST_EXPO and
        MOT_THST_HOVER from it, the rest from the defaults or ``overrides``."""
        p = read_parm(path)
        names = {"pwm_min": "MOT_PWM_MIN", "pwm_max": "MOT_PWM_MAX", "spin_min": "MOT_SPIN_MIN",
                 "spin_max": "MOT_SPIN_MAX", "thrust_expo": "MOT_THST_EXPO", "hover_thrust": "MOT_THST_HOVER"}
        kw = {k: p[v] for k, v in names.items() if v in p}
        return cls(**{**kw, **overrides})

    @property
    def max_thrust_n(self) -> float:
        """One motor's thrust at command 1."""
        return self.mass_kg * GRAVITY_M_S2 / (4.0 * self.hover_thrust)

    def hover_command(self) -> float:
        """The command at which f(c) = hover_thrust."""
        e, h = self.thrust_expo, self.hover_thrust
        if e == 0:
            return h
        return (-(1 - e) + math.sqrt((1 - e) ** 2 + 4 * e * h)) / (2 * e)

    def command_to_pwm(self, c: float) -> float:
        lo = self.pwm_min + self.spin_min * (self.pwm_max - self.pwm_min)
        hi = self.pwm_min + self.spin_max * (self.pwm_max - self.pwm_min)
        return lo + c * (hi - lo)

    def motor_positions(self) -> np.ndarray:
        if self.rotor_xy_m:
            xy = np.asarray(self.rotor_xy_m, np.float64).reshape(4, 2)
            return np.concatenate([xy, np.zeros((4, 1))], -1)  # [4, 3] body
        a = np.radians(MOTOR_BEARING_DEG)
        return np.stack([np.cos(a), np.sin(a), np.zeros(4)], -1) * self.arm_m  # [4, 3] body


@dataclass
class RigidBodyState:
    """N vehicles (arrays, vehicle axis first); positions NED in one world frame."""

    pos_ned_m: np.ndarray      # [N, 3]
    vel_ned_m_s: np.ndarray    # [N, 3]
    quat: np.ndarray           # [N, 4] w, x, y, z (body -> NED)
    rates_rad_s: np.ndarray    # [N, 3] body p, q, r
    command: np.ndarray        # [N, 4] motor commands after the slew limit
    accel_body_m_s2: np.ndarray  # [N, 3] specific force of the last step (what the IMU reads)
    on_ground: np.ndarray      # [N] bool
    ground_down_m: np.ndarray  # [N] NED z of the ground under each vehicle

    def copy(self) -> "RigidBodyState":
        return RigidBodyState(*(getattr(self, f.name).copy() for f in fields(self)))


def euler_to_quat(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """[..., 4] quaternions of ZYX Euler angles (rad)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotation matrices (body -> NED) of [N, 4] unit quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def yaw_of(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def initial_rigid_state(pos_ned_m: np.ndarray, yaw_rad: np.ndarray | float = 0.0) -> RigidBodyState:
    """N vehicles resting level on the ground at ``pos_ned_m`` [N, 3] (the ground is their z)."""
    pos = np.asarray(pos_ned_m, np.float64).reshape(-1, 3).copy()
    n = pos.shape[0]
    yaw = np.broadcast_to(np.asarray(yaw_rad, np.float64), (n,))
    q = euler_to_quat(np.zeros(n), np.zeros(n), yaw)
    acc = np.zeros((n, 3))
    acc[:, 2] = -GRAVITY_M_S2
    return RigidBodyState(pos, np.zeros((n, 3)), q, np.zeros((n, 3)), np.zeros((n, 4)), acc,
                          np.ones(n, bool), pos[:, 2].copy())


def pwm_to_command(pwm: np.ndarray, p: QuadXParams) -> np.ndarray:
    lo = p.pwm_min + p.spin_min * (p.pwm_max - p.pwm_min)
    hi = p.pwm_min + p.spin_max * (p.pwm_max - p.pwm_min)
    return np.clip((np.asarray(pwm, np.float64) - lo) / (hi - lo), 0.0, 1.0)


def thrust_fraction(c: np.ndarray, p: QuadXParams) -> np.ndarray:
    return (1.0 - p.thrust_expo) * c + p.thrust_expo * c * c


def motor_forces(command: np.ndarray, p: QuadXParams) -> tuple[np.ndarray, np.ndarray]:
    """Body force [N, 3] (N) and torque [N, 3] (N m) of motor commands [N, 4]."""
    t = thrust_fraction(command, p) * p.max_thrust_n            # [N, 4]
    r = p.motor_positions()                                      # [4, 3]
    force = np.zeros((command.shape[0], 3))
    force[:, 2] = -t.sum(-1)
    # r x (0, 0, -T) = (-r_y T, r_x T, 0); reaction torque about z
    torque = np.stack([-(t * r[:, 1]).sum(-1), (t * r[:, 0]).sum(-1),
                       (MOTOR_YAW_FACTOR * command * t).sum(-1) * p.yaw_torque_per_thrust_m], -1)
    return force, torque


def rigid_step(s: RigidBodyState, pwm: np.ndarray, p: QuadXParams, dt: float,
               active: np.ndarray | None = None) -> RigidBodyState:
    """One step of ``dt`` s for motor PWM [N, >= 4] (us; channels 1..4 are MOT_1..4).

    ``active`` [N] bool: vehicles whose motors run; the others get no thrust (a firmware
    that is gone). Semi-implicit Euler; the attitude advances by the exact rotation of the
    new body rate over ``dt``."""
    n = s.pos_ned_m.shape[0]
    pwm4 = np.asarray(pwm, np.float64)[:, :4]
    target = pwm_to_command(pwm4, p)
    if active is not None:
        target = np.where(np.asarray(active, bool)[:, None], target, 0.0)
    step_max = p.slew_per_s * dt
    cmd = np.clip(target, s.command - step_max, s.command + step_max) if p.slew_per_s > 0 else target
    force_b, torque_b = motor_forces(cmd, p)
    inertia = np.asarray(p.inertia_kg_m2)
    w = s.rates_rad_s
    # Euler's equations: I w' = tau - w x (I w) - damping
    alpha = (torque_b - np.cross(w, w * inertia)) / inertia - p.rot_damping_per_s * w
    w_new = w + alpha * dt
    # attitude: q <- q (x) exp(w dt / 2)
    ang = np.linalg.norm(w_new, axis=-1) * dt
    half = 0.5 * ang
    axis = w_new * dt / np.maximum(ang, 1e-12)[:, None]
    dq = np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], -1)
    q = _qmul(s.quat, dq)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    dcm = quat_to_dcm(s.quat)
    v = s.vel_ned_m_s
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    drag = -(p.drag_linear_per_s + p.drag_quadratic_per_m * speed) * v          # m/s^2, NED
    thrust_ned = np.einsum("nij,nj->ni", dcm, force_b) / p.mass_kg
    specific_ned = thrust_ned + drag                                             # what an accelerometer feels
    acc = specific_ned.copy()
    acc[:, 2] += GRAVITY_M_S2
    v_new = v + acc * dt
    pos = s.pos_ned_m + v_new * dt
    out = RigidBodyState(pos, v_new, q, w_new, cmd, np.einsum("nji,nj->ni", dcm, specific_ned),
                         np.zeros(n, bool), s.ground_down_m)
    _ground(out, thrust_ned)
    return out


def _ground(s: RigidBodyState, thrust_ned: np.ndarray) -> None:
    """Vehicles at or below the ground and not climbing away rest there: level, still, and the
    accelerometer reads the ground's reaction (no bounce, no drift)."""
    below = s.pos_ned_m[:, 2] >= s.ground_down_m
    lifting = thrust_ned[:, 2] < -GRAVITY_M_S2  # thrust exceeds the weight (upwards = -z)
    rest = below & ~lifting
    # lifting off from (or bumping into) the ground: on it, never through it
    s.pos_ned_m[below, 2] = s.ground_down_m[below]
    s.vel_ned_m_s[below, 2] = np.minimum(s.vel_ned_m_s[below, 2], 0.0)
    if not rest.any():
        return
    s.on_ground = rest
    s.pos_ned_m[rest, 2] = s.ground_down_m[rest]
    s.vel_ned_m_s[rest] = 0.0
    s.rates_rad_s[rest] = 0.0
    yaw = yaw_of(s.quat[rest])
    z = np.zeros_like(yaw)
    s.quat[rest] = euler_to_quat(z, z, yaw)
    s.accel_body_m_s2[rest] = (0.0, 0.0, -GRAVITY_M_S2)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


# ---- compiled step ------------------------------------------------------------------------------

def rigid_step_fast(s: RigidBodyState, pwm: np.ndarray, p: QuadXParams, dt: float,
                    active: np.ndarray | None = None) -> RigidBodyState:
    """:func:`rigid_step` as one compiled loop over the vehicles (numba, ``cache=True``, loaded on
    first use), updating ``s`` in place and returning it: ~2 us a step for a few vehicles where
    the array version takes ~300 us (the backend steps 400 times a simulated second). Without
    numba it falls back to :func:`rigid_step`."""
    kernel = _compiled_rigid()
    if kernel is None:
        return rigid_step(s, pwm, p, dt, active)
    n = s.pos_ned_m.shape[0]
    act = np.ones(n, np.bool_) if active is None else np.ascontiguousarray(active, np.bool_)
    rx, ry, yawf, consts = _kernel_constants(p)
    kernel(s.pos_ned_m, s.vel_ned_m_s, s.quat, s.rates_rad_s, s.command, s.accel_body_m_s2, s.on_ground,
           s.ground_down_m, np.ascontiguousarray(pwm[:, :4], np.float64), act, rx, ry, yawf,
           consts[0], consts[1], consts[2], consts[3], p.slew_per_s * float(dt), consts[4], consts[5], consts[6],
           consts[7], consts[8], consts[9], consts[10], consts[11], float(dt), GRAVITY_M_S2, p.slew_per_s > 0)
    return s


@functools.lru_cache(maxsize=8)
def _kernel_constants(p: QuadXParams) -> tuple:
    r = p.motor_positions()
    lo = p.pwm_min + p.spin_min * (p.pwm_max - p.pwm_min)
    hi = p.pwm_min + p.spin_max * (p.pwm_max - p.pwm_min)
    ix, iy, iz = p.inertia_kg_m2
    return (np.ascontiguousarray(r[:, 0]), np.ascontiguousarray(r[:, 1]), MOTOR_YAW_FACTOR.copy(),
            tuple(float(x) for x in (lo, hi, p.thrust_expo, p.max_thrust_n, ix, iy, iz, p.yaw_torque_per_thrust_m,
                                     p.drag_linear_per_s, p.drag_quadratic_per_m, p.rot_damping_per_s, p.mass_kg)))


_rigid_jit = None


def _compiled_rigid():
    global _rigid_jit
    if _rigid_jit is None:
        import importlib.util
        if importlib.util.find_spec("numba") is None:
            return None
        from numba import njit
        _rigid_jit = njit(cache=True)(_rigid_loop)
    return _rigid_jit


def _rigid_loop(pos, vel, quat, rates, command, accel_body, on_ground, ground, pwm, active, rx, ry, yawf,
                lo, hi, expo, tmax, slew_step, ix, iy, iz, kyaw, k1, k2, kr, mass, dt, g, slew):
    n = pos.shape[0]
    for i in range(n):
        fz = 0.0
        tx = 0.0
        ty = 0.0
        tz = 0.0
        for m in range(4):
            c = (pwm[i, m] - lo) / (hi - lo)
            c = min(max(c, 0.0), 1.0)
            if not active[i]:
                c = 0.0
            if slew:
                c = min(max(c, command[i, m] - slew_step), command[i, m] + slew_step)
            command[i, m] = c
            t = ((1.0 - expo) * c + expo * c * c) * tmax
            fz -= t
            tx -= ry[m] * t
            ty += rx[m] * t
            tz += yawf[m] * c * t
        tz *= kyaw
        wx, wy, wz = rates[i, 0], rates[i, 1], rates[i, 2]
        # w x (I w)
        cx = wy * (iz * wz) - wz * (iy * wy)
        cy = wz * (ix * wx) - wx * (iz * wz)
        cz = wx * (iy * wy) - wy * (ix * wx)
        nwx = wx + ((tx - cx) / ix - kr * wx) * dt
        nwy = wy + ((ty - cy) / iy - kr * wy) * dt
        nwz = wz + ((tz - cz) / iz - kr * wz) * dt
        # rotation of the old attitude (forces act through it this step)
        qw, qx, qy, qz = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        r02 = 2 * (qx * qz + qw * qy)
        r12 = 2 * (qy * qz - qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qw * qz)
        r10 = 2 * (qx * qy + qw * qz)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r20 = 2 * (qx * qz - qw * qy)
        r21 = 2 * (qy * qz + qw * qx)
        # new attitude: q (x) exp(w dt / 2)
        ang = math.sqrt(nwx * nwx + nwy * nwy + nwz * nwz) * dt
        half = 0.5 * ang
        sc = math.sin(half) * dt / max(ang, 1e-12)
        dw, dx, dy, dz = math.cos(half), nwx * sc, nwy * sc, nwz * sc
        nqw = qw * dw - qx * dx - qy * dy - qz * dz
        nqx = qw * dx + qx * dw + qy * dz - qz * dy
        nqy = qw * dy - qx * dz + qy * dw + qz * dx
        nqz = qw * dz + qx * dy - qy * dx + qz * dw
        qn = math.sqrt(nqw * nqw + nqx * nqx + nqy * nqy + nqz * nqz)
        nqw, nqx, nqy, nqz = nqw / qn, nqx / qn, nqy / qn, nqz / qn
        vx, vy, vz = vel[i, 0], vel[i, 1], vel[i, 2]
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        kd = k1 + k2 * speed
        thx, thy, thz = r02 * fz / mass, r12 * fz / mass, r22 * fz / mass
        sx, sy, sz = thx - kd * vx, thy - kd * vy, thz - kd * vz   # specific force, NED
        nvx, nvy, nvz = vx + sx * dt, vy + sy * dt, vz + (sz + g) * dt
        px, py, pz = pos[i, 0] + nvx * dt, pos[i, 1] + nvy * dt, pos[i, 2] + nvz * dt
        abx = r00 * sx + r10 * sy + r20 * sz
        aby = r01 * sx + r11 * sy + r21 * sz
        abz = r02 * sx + r12 * sy + r22 * sz
        on_ground[i] = False
        if pz >= ground[i]:
            pz = ground[i]
            nvz = min(nvz, 0.0)
            if not thz < -g:  # not lifting: rest level at its yaw
                on_ground[i] = True
                nvx, nvy, nvz = 0.0, 0.0, 0.0
                nwx, nwy, nwz = 0.0, 0.0, 0.0
                yaw = math.atan2(2 * (nqw * nqz + nqx * nqy), 1 - 2 * (nqy * nqy + nqz * nqz))
                nqw, nqx, nqy, nqz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
                abx, aby, abz = 0.0, 0.0, -g
        pos[i, 0], pos[i, 1], pos[i, 2] = px, py, pz
        vel[i, 0], vel[i, 1], vel[i, 2] = nvx, nvy, nvz
        rates[i, 0], rates[i, 1], rates[i, 2] = nwx, nwy, nwz
        quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = nqw, nqx, nqy, nqz
        accel_body[i, 0], accel_body[i, 1], accel_body[i, 2] = abx, aby, abz
