"""sitl as the physics of real PX4 SITL: PX4's ``simulator_mavlink`` interface (issue 28, part 2).

``PX4_SIM_MODEL=none_iris px4 -i k`` (airframe 10016) starts ``simulator_mavlink start -c
4560+k``: PX4 is the TCP client, it connects to ``127.0.0.1:4560 + k`` and keeps retrying until
a simulator listens there. Vehicle ``i`` of this backend is PX4 instance ``k = instance0 + i``.
One process, N vehicles, one world, one clock. Framing is MAVLink 2, common dialect (pymavlink):

- **Out, every physics step (the IMU rate, 250 Hz: PX4's ``IMU_INTEG_RATE`` for simulators)**:
  ``HIL_SENSOR`` with ``id 0`` (the sensor whose ``time_usec`` sets PX4's lockstep clock):
  accelerometer = specific force in body FRD (m/s^2, gravity included: ``(0, 0, -9.81)`` at rest),
  gyro (rad/s body), and at 50 Hz the magnetometer (gauss: the World Magnetic Model field at the
  origin, pymavlink's table, rotated into the body) and the barometer (``abs_pressure`` hPa of the
  ISA atmosphere at the altitude AMSL, ``pressure_alt`` m, ``temperature`` degC);
  ``fields_updated`` says which (accel 0x7, gyro 0x38, mag 0x1C0, baro 0x1A00).
  At 10 Hz, before that step's HIL_SENSOR, ``HIL_GPS``: fix 3, lat/lon 1e7 deg and alt mm AMSL of
  the vehicle's world position (origin + NED offset), eph/epv cm, vel/vn/ve/vd cm/s, cog cdeg,
  10 satellites. Small seeded white noise on every sensor (PX4's data validators flag a sensor
  whose value repeats exactly for 100 samples as stale).
- **In**: ``HIL_ACTUATOR_CONTROLS``: ``controls[0..3]`` the four motors in [0, 1] (PX4's
  ``pwm_out_sim`` scales PWM_MAIN_MIN..MAX to it; 0 when disarmed), ``mode`` bit 128 armed.
  Its ``time_usec`` is PX4's clock when it mixed them: the reply to our last HIL_SENSOR is the
  first one stamped at or after that sensor's time. HEARTBEAT and COMMAND_LONG (PX4 asks for
  HIL_STATE_QUATERNION, optional ground truth we do not send) are read and ignored.
- **Lockstep**: until a firmware's first HIL_ACTUATOR_CONTROLS arrives (while it boots) the
  world runs at ``speed`` x real time and sends it sensors at each step. After that, the world
  steps once every such firmware has answered its last HIL_SENSOR, never faster than ``speed`` x
  real time (PX4 in lockstep would otherwise run as fast as the CPU allows). A firmware silent
  for ``stall_timeout_s`` (wall) is not waited for (``stalls``); one silent for
  ``lost_timeout_s``, or whose connection closed, is reported lost and its motors stop. A new
  connection on a vehicle's port is its firmware restarted: the vehicle goes back to its start,
  its clock to zero.
- **Physics**: ``sitl.rigid_body`` (motor-level quad-X, one compiled call for every vehicle,
  ``substeps`` per IMU step) with the geometry PX4's mixer assumes for 10016 (its CA_ROTORn
  positions; the same motor order and spin directions as ArduPilot's quad-X), linear thrust
  (PX4's default ``THR_MDL_FAC 0``) and hover at 0.5 (its default ``MPC_THR_HOVER``).

The truth log has the ArduPilot backend's keys (t_s, wall_s, pos_ned_m, vel_ned_m_s, quat, armed,
on_ground, connected, contacts) with world-frame positions.
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from tyro.conf import arg

from pymavlink.dialects.v20 import common as mavlink2

from .ardupilot_json import CMAC, EARTH_RADIUS_M, vehicle_homes
from .dynamics import DEFAULT_AIRFRAME, detect_collisions
from .rigid_body import QuadXParams, RigidBodyState, initial_rigid_state, quat_to_dcm, rigid_step_fast, yaw_of
from .world import ScenarioConfig, generate_worlds, scenario_by_name, start_positions
from .world_sensors import WorldSensors, WorldSensorsConfig

__all__ = ["Px4BackendConfig", "Px4Backend", "PX4_IRIS", "px4_sim_port", "earth_field_ned", "isa_pressure_hpa",
           "hil_sensor_msg", "hil_gps_msg", "ACCEL_BITS", "GYRO_BITS", "MAG_BITS", "BARO_BITS", "main"]

ACCEL_BITS, GYRO_BITS, MAG_BITS, BARO_BITS = 0x7, 0x38, 0x1C0, 0x1A00
"""HIL_SENSOR fields_updated: x/y/z acc; x/y/z gyro; x/y/z mag; abs_pressure | pressure_alt | temperature."""
ARMED_FLAG = 128
GPS_EPOCH_US = 1_767_225_600_000_000
"""UTC of simulated time 0 (2026-01-01) in HIL_GPS time_usec (PX4 takes it as the GPS's UTC)."""

# airframe 10016_none_iris: CA_ROTOR0..3 (PX, PY), KM +0.05 for rotors 0 and 1 (CCW), -0.05 for 2, 3 (CW)
PX4_IRIS = QuadXParams(
    mass_kg=1.5, arm_m=0.29, pwm_min=0.0, pwm_max=1.0, spin_min=0.0, spin_max=1.0, thrust_expo=0.0,
    hover_thrust=0.5, slew_per_s=40.0, yaw_torque_per_thrust_m=0.1, inertia_kg_m2=(0.029125, 0.029125, 0.055225),
    rotor_xy_m=(0.1515, 0.245, -0.1515, -0.1875, 0.1515, -0.245, -0.1515, 0.1875))
"""The Iris as PX4's 10016 airframe describes it: rotors where its CA_ROTORn_PX/PY put them, the
Iris's mass and inertia (the gazebo-classic model PX4's iris gains were tuned on), thrust linear in
the control (THR_MDL_FAC 0) with 0.5 at hover (MPC_THR_HOVER); the reaction torque ``0.1 c T`` is
the mixer's CA_ROTORn_KM 0.05 x T at the hover command; a 25 ms motor (slew 40 /s)."""


def px4_sim_port(instance: int) -> int:
    """The TCP port ``px4 -i instance`` (simulator_mavlink) connects to."""
    return 4560 + int(instance)


def earth_field_ned(lat_deg: float, lon_deg: float) -> np.ndarray:
    """The earth's magnetic field (gauss, NED) at a place: pymavlink's World Magnetic Model table
    (declination, inclination, intensity), which PX4's own table agrees with to its checks'
    tolerance. Outside the table: a 0.5 gauss field, 60 deg down, no declination."""
    from pymavlink import mavextra
    got = mavextra.get_mag_field_ef(lat_deg, lon_deg)
    dec, inc, f = (0.0, 60.0, 0.5) if got is None else got
    h = f * math.cos(math.radians(inc))
    return np.array([h * math.cos(math.radians(dec)), h * math.sin(math.radians(dec)), f * math.sin(math.radians(inc))])


def isa_pressure_hpa(alt_m: np.ndarray | float) -> np.ndarray:
    """Static pressure (hPa) of the ISA troposphere at altitude AMSL (m)."""
    return 1013.25 * (1.0 - 2.25577e-5 * np.asarray(alt_m, np.float64)) ** 5.25588


def isa_temperature_c(alt_m: np.ndarray | float) -> np.ndarray:
    return 15.0 - 0.0065 * np.asarray(alt_m, np.float64)


def hil_sensor_msg(time_usec: int, accel: np.ndarray, gyro: np.ndarray, mag: np.ndarray | None = None,
                   alt_m: float | None = None) -> mavlink2.MAVLink_hil_sensor_message:
    """HIL_SENSOR id 0: accel (m/s^2, body FRD, specific force), gyro (rad/s); mag (gauss, body) and
    baro (from the altitude AMSL) when given; fields_updated says which."""
    bits = ACCEL_BITS | GYRO_BITS
    m = (0.0, 0.0, 0.0)
    p = pa = temp = 0.0
    if mag is not None:
        bits |= MAG_BITS
        m = tuple(float(x) for x in mag)
    if alt_m is not None:
        bits |= BARO_BITS
        p, pa, temp = float(isa_pressure_hpa(alt_m)), float(alt_m), float(isa_temperature_c(alt_m))
    return mavlink2.MAVLink_hil_sensor_message(int(time_usec), *(float(x) for x in accel), *(float(x) for x in gyro),
                                               *m, p, 0.0, pa, temp, bits, 0)


def hil_gps_msg(time_usec: int, lat_deg: float, lon_deg: float, alt_m: float, vel_ned: np.ndarray, *,
                eph_m: float = 0.3, epv_m: float = 0.4, satellites: int = 10) -> mavlink2.MAVLink_hil_gps_message:
    """HIL_GPS, 3D fix: lat/lon 1e7 deg, alt mm AMSL, eph/epv cm, velocities cm/s, course over ground cdeg
    (65535 when standing still: unknown)."""
    vn, ve, vd = (float(x) for x in vel_ned)
    ground = math.hypot(vn, ve)
    cog = 65535 if ground < 0.05 else int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
    return mavlink2.MAVLink_hil_gps_message(
        int(time_usec), 3, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), int(round(alt_m * 1000)),
        int(round(eph_m * 100)), int(round(epv_m * 100)), int(round(ground * 100)), int(round(vn * 100)),
        int(round(ve * 100)), int(round(vd * 100)), cog, int(satellites), 0, 0)


@dataclass(frozen=True)
class Px4BackendConfig(WorldSensorsConfig):
    """The physics backend of N real PX4 SITL firmwares; every field is a flag."""

    n_vehicles: Annotated[int, arg(name="n", aliases=("-n",))] = 1
    """Number of vehicles (PX4 instances instance0 .. instance0 + n - 1)."""
    scenario: str = "empty"
    """A built-in scenario (sitl.world.SCENARIOS) or a .toml/.json scenario file."""
    seed: int = 0
    """World seed (and the sensors' noise)."""
    host: str = "127.0.0.1"
    """Address to listen on (PX4 connects to localhost)."""
    instance0: int = 0
    """PX4 instance of vehicle 0: vehicle i listens on TCP 4560 + instance0 + i."""
    origin: tuple[float, float, float] = CMAC
    """Latitude, longitude (deg) and altitude AMSL (m) of the world's NED origin."""
    yaw_deg: float = 0.0
    """Heading of every vehicle at its start."""
    imu_rate_hz: float = 250.0
    """Physics steps (HIL_SENSOR) per simulated s."""
    substeps: int = 4
    """Rigid-body steps per IMU step."""
    gps_rate_hz: float = 10.0
    mag_baro_rate_hz: float = 50.0
    speed: float = 1.0
    """At most this many simulated s per wall s."""
    noise: float = 1.0
    """Scale of the sensors' white noise (0: none; PX4 then flags repeating sensors as stale)."""
    stall_timeout_s: Annotated[float, arg(name="stall-timeout")] = 0.25
    """Wall s to wait for a firmware's actuators before stepping without it."""
    lost_timeout_s: Annotated[float, arg(name="lost-timeout")] = 3.0
    """Wall s of silence after which a firmware is reported lost and its motors stop."""
    truth_log: str = ""
    """If set, a JSON-lines file of ground truth (world-frame positions)."""
    truth_hz: float = 50.0
    body_radius_m: float = DEFAULT_AIRFRAME.body_radius_m
    """Contact radius: sitl's airframe's, so a contact means the same in the env, sitl and here."""
    collision_period_s: Annotated[float, arg(name="collision-period")] = 0.01
    status_s: float = 1.0
    """Wall s between status lines (JSON on stdout); 0: none."""

    def __post_init__(self) -> None:
        if not 1 <= self.n_vehicles <= 10:
            raise ValueError(f"n_vehicles must be in 1..10 (PX4 shares its offboard port above instance 9), "
                             f"got {self.n_vehicles}")
        if self.instance0 < 0 or px4_sim_port(self.instance0 + self.n_vehicles) > 65535:
            raise ValueError(f"instance0 {self.instance0} leaves no port for {self.n_vehicles} vehicles")
        for n in ("imu_rate_hz", "gps_rate_hz", "mag_baro_rate_hz", "speed", "stall_timeout_s", "lost_timeout_s",
                  "truth_hz"):
            if not getattr(self, n) > 0:
                raise ValueError(f"{n} must be > 0")
        if self.substeps < 1 or self.noise < 0:
            raise ValueError("substeps >= 1 and noise >= 0")


@dataclass
class Px4Stats:
    steps: int = 0
    sensors_sent: int = 0
    actuators: int = 0
    """HIL_ACTUATOR_CONTROLS received."""
    other_msgs: int = 0
    bad_bytes: int = 0
    stalls: int = 0
    resets: list = field(default_factory=list)
    lost: list = field(default_factory=list)
    contacts: int = 0
    min_separation_m: float = math.inf


class _Link:
    """One firmware's TCP connection and its MAVLink parser."""

    def __init__(self, sock: socket.socket, sysid: int) -> None:
        self.sock = sock
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=51)
        self.mav.robust_parsing = True
        self.out = bytearray()

    def pack(self, msg) -> bytes:
        return msg.pack(self.mav)


class Px4Backend:
    """N vehicles of one world, each the physics of one PX4. Drive with :meth:`run` or :meth:`poll`."""

    def __init__(self, cfg: Px4BackendConfig, *, scenario: ScenarioConfig | None = None,
                 params: QuadXParams | None = None) -> None:
        self.cfg = cfg
        n = cfg.n_vehicles
        self.scenario = scenario or scenario_by_name(cfg.scenario)
        self.world = generate_worlds(self.scenario, 1, np.random.default_rng(cfg.seed), n_uavs=n)
        self.params = params or PX4_IRIS
        self.starts = np.zeros((n, 3))
        self.starts[:, :2] = start_positions(self.scenario, n)
        self.yaw0 = math.radians(cfg.yaw_deg)
        self.state: RigidBodyState = initial_rigid_state(self.starts, self.yaw0)
        self.dt = 1.0 / cfg.imu_rate_hz
        self.step_us = int(round(1e6 * self.dt))
        self.k = 0                                   # world steps so far; world time = k dt
        self.k_offset = np.zeros(n, np.int64)        # world step at which vehicle i's clock was 0
        self.controls = np.zeros((n, 4))
        self.armed = np.zeros(n, bool)
        self.links: list[_Link | None] = [None] * n
        self.locked = np.zeros(n, bool)              # has sent actuators: the world waits for it
        self.answered = np.zeros(n, bool)            # answered the last HIL_SENSOR we sent it
        self.stalled = np.zeros(n, bool)
        self.connected = np.zeros(n, bool)
        self.last_heard = np.full(n, -math.inf)
        self.last_sent_us = np.zeros(n, np.int64)    # time_usec of the last HIL_SENSOR sent to i
        self.stats = Px4Stats()
        self.contact_prev = np.zeros(n, bool)
        self.new_contacts: list[int] = []
        self._since_collisions = math.inf
        self._truth_next_s = 0.0
        self.truth = open(cfg.truth_log, "w", buffering=1) if cfg.truth_log else None
        self.sensors = WorldSensors.from_config(cfg, self.world, self.scenario, n, host=cfg.host, seed=cfg.seed)
        self._sensors_next_s = 0.0
        self.rng = np.random.default_rng([cfg.seed, 0x9E3779B9])
        self.field_ned = earth_field_ned(cfg.origin[0], cfg.origin[1])
        self.gps_every = max(1, int(round(cfg.imu_rate_hz / cfg.gps_rate_hz)))
        self.mag_every = max(1, int(round(cfg.imu_rate_hz / cfg.mag_baro_rate_hz)))
        self.sel = selectors.DefaultSelector()
        self.listeners: list[socket.socket] = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((cfg.host, px4_sim_port(cfg.instance0 + i)))
            except OSError as e:
                s.close()
                self.close()
                raise OSError(f"cannot listen for vehicle {i} on {cfg.host}:{px4_sim_port(cfg.instance0 + i)} "
                              f"({e.strerror}): another simulator holds it; choose another --instance0") from None
            s.listen(2)
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, ("listen", i))
            self.listeners.append(s)
        sub = self.dt / cfg.substeps
        rigid_step_fast(initial_rigid_state(self.starts[:1]), np.zeros((1, 4)), self.params, sub)  # compile now
        self.start_wall_s = time.monotonic()
        self._pace_wall = self.start_wall_s   # wall time at which world step _pace_k was due
        self._pace_k = 0

    # ---- geometry ---------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    def homes(self) -> list[tuple[float, float, float, float]]:
        """(lat, lon, alt AMSL, heading deg) of each vehicle's start."""
        return vehicle_homes(self.scenario, self.cfg.n_vehicles, self.cfg.origin, self.cfg.yaw_deg)

    @property
    def ports(self) -> list[int]:
        return [px4_sim_port(self.cfg.instance0 + i) for i in range(self.cfg.n_vehicles)]

    def latlon_alt(self, pos_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lat0, lon0, alt0 = self.cfg.origin
        lat = lat0 + np.degrees(pos_ned[:, 0] / EARTH_RADIUS_M)
        lon = lon0 + np.degrees(pos_ned[:, 1] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - pos_ned[:, 2]

    # ---- I/O --------------------------------------------------------------------------------

    def close(self) -> None:
        for i, link in enumerate(self.links):
            if link is not None:
                self._drop(i, "closing")
        for s in self.listeners:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
        self.listeners = []
        if self.truth:
            self.truth.close()
            self.truth = None
        if getattr(self, "sensors", None) is not None:
            self.sensors.close()

    def _log(self, text: str) -> None:
        print(json.dumps({"event": text, "t_s": round(self.t_s, 4)}), flush=True)

    def _accept(self, i: int, now: float) -> None:
        try:
            conn, addr = self.listeners[i].accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        restarted = self.links[i] is not None or self.stats.steps > 0 and self.last_heard[i] > -math.inf
        if self.links[i] is not None:
            self._drop(i, "replaced by a new connection")
        if restarted:
            self._reset_vehicle(i)
            self.stats.resets.append(i)
            self._log(f"vehicle {i}: firmware reconnected from {addr[0]}:{addr[1]}: restarted, vehicle reset")
        else:
            self._log(f"vehicle {i}: firmware connected from {addr[0]}:{addr[1]}")
        self.links[i] = _Link(conn, self.cfg.instance0 + i + 1)
        self.sel.register(conn, selectors.EVENT_READ, ("conn", i))
        self.k_offset[i] = self.k                 # its clock starts with the next step
        self.connected[i] = True
        self.locked[i] = self.answered[i] = self.stalled[i] = False
        self.last_heard[i] = now

    def _drop(self, i: int, why: str) -> None:
        link = self.links[i]
        if link is None:
            return
        try:
            self.sel.unregister(link.sock)
        except (KeyError, ValueError):
            pass
        link.sock.close()
        self.links[i] = None
        if self.connected[i]:
            self.connected[i] = False
            if why != "closing":
                self.stats.lost.append(i)
                self._log(f"vehicle {i}: firmware {why}: motors stop")
        self.locked[i] = self.answered[i] = False
        self.controls[i] = 0.0
        self.armed[i] = False

    def _reset_vehicle(self, i: int) -> None:
        fresh = initial_rigid_state(self.starts[i:i + 1], self.yaw0)
        for name in ("pos_ned_m", "vel_ned_m_s", "quat", "rates_rad_s", "command", "accel_body_m_s2", "on_ground",
                     "ground_down_m"):
            getattr(self.state, name)[i] = getattr(fresh, name)[0]
        self.controls[i] = 0.0
        self.armed[i] = False
        self.contact_prev[i] = False

    def _receive(self, i: int, now: float) -> None:
        link = self.links[i]
        if link is None:
            return
        while True:
            try:
                data = link.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self._drop(i, f"connection failed ({e.strerror})")
                return
            if not data:
                self._drop(i, "closed its connection")
                return
            try:
                msgs = link.mav.parse_buffer(data) or []
            except mavlink2.MAVError:
                self.stats.bad_bytes += len(data)
                msgs = []
            for m in msgs:
                if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                    self._actuators(i, m, now)
                elif m.get_type() == "BAD_DATA":
                    self.stats.bad_bytes += len(m.data)
                else:
                    self.stats.other_msgs += 1

    def _actuators(self, i: int, m, now: float) -> None:
        self.stats.actuators += 1
        self.controls[i] = np.clip(np.asarray(m.controls[:4], np.float64), 0.0, 1.0)
        self.armed[i] = bool(m.mode & ARMED_FLAG)
        if not self.armed[i]:
            self.controls[i] = 0.0
        if not self.connected[i]:
            self.connected[i] = True
            self._log(f"vehicle {i}: firmware back after {now - self.last_heard[i]:.1f} s of silence")
        self.last_heard[i] = now
        if not self.locked[i]:
            self.locked[i] = True
            self._log(f"vehicle {i}: lockstep (first actuators at its t {m.time_usec / 1e6:.3f} s)")
        if m.time_usec >= self.last_sent_us[i]:
            self.answered[i] = True
            self.stalled[i] = False

    # ---- lockstep ---------------------------------------------------------------------------

    def _barrier(self, now: float) -> bool:
        """Every live firmware in lockstep has answered (or is waited out)."""
        waiting = self.connected & self.locked & ~self.answered
        if not waiting.any():
            return True
        return bool((now - self.last_heard[waiting] > self.cfg.stall_timeout_s).all())

    def _paced(self, now: float) -> float:
        """Wall s until the next step is due by the speed limit (<= 0: due)."""
        due = self._pace_wall + (self.k + 1 - self._pace_k) * self.dt / self.cfg.speed
        if now - due > 0.1:  # fell behind (a slow firmware): do not race to catch up
            self._pace_wall, self._pace_k = now, self.k
            return 0.0
        return due - now

    def _check_lost(self, now: float) -> None:
        gone = self.connected & self.locked & (now - self.last_heard > self.cfg.lost_timeout_s)
        for i in np.flatnonzero(gone):
            self.connected[i] = False
            self.controls[i] = 0.0
            self.stats.lost.append(int(i))
            self._log(f"vehicle {i}: firmware lost (silent {now - self.last_heard[i]:.1f} s): motors stop")

    def step(self, now: float) -> None:
        """Advance the world one IMU step and send every connected firmware its sensors."""
        skipped = self.connected & self.locked & ~self.answered & ~self.stalled
        if skipped.any():
            self.stats.stalls += int(skipped.sum())
            self.stalled |= skipped
        sub = self.dt / self.cfg.substeps
        active = self.connected & self.armed
        for _ in range(self.cfg.substeps):
            self.state = rigid_step_fast(self.state, self.controls, self.params, sub, active=active)
        self.k += 1
        self.stats.steps += 1
        self._since_collisions += self.dt
        if self._since_collisions >= self.cfg.collision_period_s - 1e-9:
            self._since_collisions = 0.0
            self._collisions()
        self._send_sensors()
        if self.sensors is not None and self.t_s >= self._sensors_next_s - 1e-9:  # the agents' camera, proximity
            self._sensors_next_s = self.t_s + 0.01
            st = self.state
            self.sensors.tick(self.t_s, st.pos_ned_m, yaw_of(st.quat), ~st.on_ground)
        if self.truth is not None and self.t_s >= self._truth_next_s - 1e-9:
            self._truth_next_s = self.t_s + 1.0 / self.cfg.truth_hz
            self._write_truth(now)

    def _send_sensors(self) -> None:
        live = [i for i in range(self.cfg.n_vehicles) if self.links[i] is not None]
        if not live:
            return
        s = self.state
        nz = self.cfg.noise
        n = self.cfg.n_vehicles
        accel = s.accel_body_m_s2 + self.rng.normal(0.0, 0.02 * nz, (n, 3))
        gyro = s.rates_rad_s + self.rng.normal(0.0, 0.002 * nz, (n, 3))
        local_k = self.k - self.k_offset
        lat, lon, alt = self.latlon_alt(s.pos_ned_m)
        mag = baro = None
        if self.k % self.mag_every == 0:
            dcm = quat_to_dcm(s.quat)
            mag = np.einsum("nji,j->ni", dcm, self.field_ned) + self.rng.normal(0.0, 0.001 * nz, (n, 3))
            baro = alt + self.rng.normal(0.0, 0.02 * nz, n)
        gps = self.k % self.gps_every == 0
        if gps:
            gnoise = self.rng.normal(0.0, 0.01 * nz, (n, 3))
            vnoise = self.rng.normal(0.0, 0.01 * nz, (n, 3))
        for i in live:
            link = self.links[i]
            t_us = int(local_k[i]) * self.step_us
            if gps:
                la, lo, al = self.latlon_alt(s.pos_ned_m[i:i + 1] + gnoise[i:i + 1])
                link.out += link.pack(hil_gps_msg(GPS_EPOCH_US + t_us, float(la[0]), float(lo[0]), float(al[0]),
                                                  s.vel_ned_m_s[i] + vnoise[i]))
            link.out += link.pack(hil_sensor_msg(t_us, accel[i], gyro[i], None if mag is None else mag[i],
                                                 None if baro is None else float(baro[i])))
            self.last_sent_us[i] = t_us
            self.answered[i] = False
            self.stats.sensors_sent += 1
            self._flush(i)

    def _flush(self, i: int) -> None:
        link = self.links[i]
        while link is not None and link.out:
            try:
                k = link.sock.send(link.out)
                del link.out[:k]
            except (BlockingIOError, InterruptedError):
                if len(link.out) > 1 << 20:  # a firmware that stopped reading: drop its backlog
                    link.out.clear()
                return
            except OSError as e:
                self._drop(i, f"connection failed ({e.strerror})")
                return

    def _collisions(self) -> None:
        airborne = ~self.state.on_ground & self.connected
        c = detect_collisions(self.state.pos_ned_m[None], self.world, active=airborne[None],
                              body_radius_m=self.cfg.body_radius_m)
        if airborne.sum() >= 2:
            self.stats.min_separation_m = min(self.stats.min_separation_m, float(c.min_separation_m[0]))
        hit = c.any[0]
        new = hit & ~self.contact_prev
        self.new_contacts += [int(i) for i in np.flatnonzero(new)]
        self.stats.contacts += int(new.sum())
        self.contact_prev = hit

    def _write_truth(self, now: float) -> None:
        s = self.state
        self.truth.write(json.dumps({
            "t_s": round(self.t_s, 4), "wall_s": round(now, 4),
            "pos_ned_m": np.round(s.pos_ned_m, 4).tolist(), "vel_ned_m_s": np.round(s.vel_ned_m_s, 3).tolist(),
            "quat": np.round(s.quat, 5).tolist(), "armed": (self.armed & self.connected).tolist(),
            "on_ground": s.on_ground.tolist(), "connected": self.connected.tolist(),
            "contacts": self.new_contacts}) + "\n")
        self.new_contacts = []

    def status(self) -> dict:
        wall = time.monotonic() - self.start_wall_s
        st = self.stats
        return {"t_s": round(self.t_s, 3), "wall_s": round(wall, 3), "steps": st.steps, "sensors": st.sensors_sent,
                "actuators": st.actuators, "connected": self.connected.tolist(), "lockstep": self.locked.tolist(),
                "armed": self.armed.tolist(), "stalls": st.stalls, "lost": st.lost, "resets": st.resets,
                "bad_bytes": st.bad_bytes, "contacts": st.contacts, "cpu_s": round(time.process_time(), 2)}

    def poll(self, timeout_s: float) -> None:
        """Read what has arrived (waiting up to ``timeout_s``), then step if lockstep and pace allow."""
        for key, _ in self.sel.select(timeout_s):
            kind, i = key.data
            now = time.monotonic()
            if kind == "listen":
                self._accept(i, now)
            else:
                self._receive(i, now)
        now = time.monotonic()
        if self.connected.any() and self._barrier(now) and self._paced(now) <= 0:
            self.step(now)

    def run(self, *, duration_s: float | None = None, stop=None) -> Px4Stats:
        """Serve until ``stop()`` is true or ``duration_s`` of physics time has passed."""
        next_status = time.monotonic() + self.cfg.status_s if self.cfg.status_s > 0 else math.inf
        last_check = 0.0
        while not (stop and stop()) and (duration_s is None or self.t_s < duration_s - 1e-9):
            now = time.monotonic()
            timeout = 0.05
            if self.connected.any():
                wait = self._paced(now)
                waiting = self.connected & self.locked & ~self.answered
                if waiting.any():
                    wait = max(wait, float((self.last_heard[waiting] + self.cfg.stall_timeout_s).min() - now) + 1e-4)
                timeout = min(0.05, max(0.0, wait))
            self.poll(timeout)
            now = time.monotonic()
            if now - last_check > 0.1:
                last_check = now
                self._check_lost(now)
                if now >= next_status:
                    next_status = now + self.cfg.status_s
                    print(json.dumps(self.status()), flush=True)
        return self.stats


@dataclass(frozen=True)
class Px4BackendCli:
    backend: Px4BackendConfig = field(default_factory=Px4BackendConfig)
    duration: float | None = None
    """Stop after this many physics seconds (None: until SIGINT/SIGTERM)."""
    summary: str = ""
    """Write a JSON summary here on exit."""


def main(argv: list[str] | None = None) -> int:
    from .backend_cli import serve
    def first(b) -> dict:  # the line the launcher waits for
        return {"ports": b.ports, "homes": b.homes(), "starts_ned_m": b.starts.tolist()}
    return serve(Px4BackendCli, Px4Backend, first, argv,
                 prog="python -m sitl.px4_backend", description=(
        "Physics backend of real PX4 SITL (simulator_mavlink): vehicle i listens on TCP 4560+instance0+i, where "
        "PX4_SIM_MODEL=none_iris px4 -i instance0+i connects. Prints the ports and starts, then a JSON status line "
        "per second."))


if __name__ == "__main__":
    sys.exit(main())
