"""sitl as the physics of real ArduCopter SITL: ArduPilot's JSON interface (issue 28).

``arducopter -I k --model JSON:127.0.0.1`` sends one servo packet per physics step to UDP
``9002 + 10 k`` and waits for the answer from that port. Vehicle ``i`` of this backend is
firmware instance ``k = instance0 + i``. One process, N vehicles, one world, one clock:

- **In** (per datagram, little-endian): ``uint16 magic, uint16 frame_rate, uint32 frame_count,
  uint16 pwm[16]`` (magic 18458) or ``pwm[32]`` (magic 29569, SERVO_32_ENABLE). Any other size
  or magic is ignored and counted. A ``frame_count`` lower than the last one means the firmware
  restarted: its vehicle goes back to its start, on the ground, and its clock to zero.
- **Physics**: ``sitl.rigid_body`` (motor-level quad-X) for every vehicle in one call per step
  of ``1 / frame_rate`` s; collisions with the world's obstacles, each other and the arena
  from ``sitl.dynamics.detect_collisions``, the same world (``sitl.world``) as ``sitl``'s.
- **Out**: one compact JSON object per reply, framed by newlines (ArduPilot's parser takes
  the text between the last two newlines and finds keys by substring, so no spaces):
  ``timestamp`` (s, that firmware's physics time), ``imu.gyro`` (rad/s body),
  ``imu.accel_body`` (specific force, m/s^2 body, -9.81 in z at rest), ``position`` (NED m from
  that vehicle's ``--home``), ``velocity`` (NED m/s), ``quaternion`` ([w, x, y, z]) and, if
  configured, ``rng_1..rng_6`` (m, horizontal rays to the world's discs).
- **Lockstep**: the world advances one step once every live firmware has sent its packet for
  it; each firmware's clock follows the timestamps it gets. A firmware silent for
  ``stall_timeout_s`` (wall) is not waited for (the step goes on, ``stalls`` counts it); one
  silent for ``lost_timeout_s`` is reported lost and its motors stop.

Positions: world NED has its origin at ``origin`` (lat, lon, alt AMSL); vehicle ``i`` starts
at ``start_positions(scenario, n)[i]``, which is its home: ``homes()`` gives the ``--home``
string for each firmware. The truth log (JSON lines, like ``sitl``'s) has world-frame
positions.
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from tyro.conf import arg

from .dynamics import DEFAULT_AIRFRAME, detect_collisions
from .rigid_body import QUADX_PARM, QuadXParams, RigidBodyState, initial_rigid_state, rigid_step_fast, yaw_of
from .world import ScenarioConfig, generate_worlds, scenario_by_name, start_positions
from .world_sensors import WorldSensors, WorldSensorsConfig

__all__ = ["JsonBackendConfig", "JsonBackend", "parse_servo_packet", "sensor_json", "json_port",
           "SERVO_MAGIC_16", "SERVO_MAGIC_32", "EARTH_RADIUS_M", "vehicle_homes", "home_arg", "main"]

SERVO_MAGIC_16, SERVO_MAGIC_32 = 18458, 29569
_HEADER = struct.Struct("<HHI")
_SIZES = {SERVO_MAGIC_16: _HEADER.size + 2 * 16, SERVO_MAGIC_32: _HEADER.size + 2 * 32}
EARTH_RADIUS_M = 6_378_137.0
CMAC = (-35.363261, 149.165230, 584.0)
"""ArduPilot's SITL test field (Canberra model aircraft club), the default origin."""


def json_port(instance: int) -> int:
    """The UDP port ``arducopter -I instance --model JSON`` sends its servo packets to."""
    return 9002 + 10 * int(instance)


def parse_servo_packet(data: bytes) -> tuple[int, int, np.ndarray] | str:
    """(frame_rate, frame_count, pwm [16 or 32] us) of one datagram, or why not: 'size' or 'magic'."""
    if len(data) < _HEADER.size:
        return "size"
    magic, rate, count = _HEADER.unpack_from(data)
    size = _SIZES.get(magic)
    if size is None:
        return "magic"
    if len(data) != size:
        return "size"
    return rate, count, np.frombuffer(data, "<u2", offset=_HEADER.size).astype(np.float64)


def sensor_json(t_s: float, gyro: np.ndarray, accel: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                quat: np.ndarray, rng: np.ndarray | None = None) -> bytes:
    """One reply: compact JSON between newlines (ArduPilot parses between the last two)."""
    g, a, p, v, q = gyro.tolist(), accel.tolist(), pos.tolist(), vel.tolist(), quat.tolist()
    text = ('\n{"timestamp":%.6f,"imu":{"gyro":[%.7f,%.7f,%.7f],"accel_body":[%.6f,%.6f,%.6f]},'
            '"position":[%.5f,%.5f,%.5f],"velocity":[%.5f,%.5f,%.5f],"quaternion":[%.8f,%.8f,%.8f,%.8f]'
            % (t_s, *g, *a, *p, *v, *q))
    if rng is not None:
        text += "".join(',"rng_%d":%.3f' % (k + 1, d) for k, d in enumerate(rng.tolist()))
    return (text + "}\n").encode()


def _offset_latlon(lat: float, lon: float, north_m: float, east_m: float) -> tuple[float, float]:
    return (lat + math.degrees(north_m / EARTH_RADIUS_M),
            lon + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat)))))


def vehicle_homes(scenario: ScenarioConfig, n: int, origin: tuple[float, float, float] = CMAC,
                  yaw_deg: float = 0.0) -> list[tuple[float, float, float, float]]:
    """(lat, lon, alt AMSL, heading deg) of vehicle i's start (``start_positions``) in a world whose
    NED origin is at ``origin``: what its firmware's ``--home`` must say."""
    lat0, lon0, alt0 = origin
    out = []
    for n_m, e_m in start_positions(scenario, n):
        lat, lon = _offset_latlon(lat0, lon0, float(n_m), float(e_m))
        out.append((lat, lon, float(alt0), float(yaw_deg)))
    return out


def home_arg(home: tuple[float, float, float, float]) -> str:
    return "%.8f,%.8f,%.3f,%g" % home


@dataclass(frozen=True)
class JsonBackendConfig(WorldSensorsConfig):
    """The physics backend of N real ArduCopter SITL firmwares; every field is a flag."""

    n_vehicles: Annotated[int, arg(name="n", aliases=("-n",))] = 1
    """Number of vehicles (firmware instances instance0 .. instance0 + n - 1)."""
    scenario: str = "empty"
    """A built-in scenario (sitl.world.SCENARIOS) or a .toml/.json scenario file."""
    seed: int = 0
    """World seed."""
    host: str = "127.0.0.1"
    """Address to bind (the firmware's --model JSON:ADDRESS)."""
    instance0: int = 0
    """Firmware instance of vehicle 0: vehicle i answers on UDP 9002 + 10 (instance0 + i)."""
    origin: tuple[float, float, float] = CMAC
    """Latitude, longitude (deg) and altitude AMSL (m) of the world's NED origin."""
    yaw_deg: float = 0.0
    """Heading of every vehicle at its start (and in its --home)."""
    stall_timeout_s: Annotated[float, arg(name="stall-timeout")] = 0.25
    """Wall s to wait for a firmware's packet before stepping without it."""
    lost_timeout_s: Annotated[float, arg(name="lost-timeout")] = 3.0
    """Wall s of silence after which a firmware is reported lost and its motors stop."""
    truth_log: str = ""
    """If set, a JSON-lines file of ground truth (world-frame positions)."""
    truth_hz: float = 50.0
    """Truth lines per simulated s."""
    rangefinders_deg: tuple[float, ...] = ()
    """Body bearings (deg from the nose, right positive) of up to six horizontal rangefinders,
    sent as rng_1.. (set RNGFNDn_TYPE 100 in the firmware to use them)."""
    rangefinder_max_m: float = 10.0
    """Range reported when a ray hits nothing."""
    body_radius_m: float = DEFAULT_AIRFRAME.body_radius_m
    """Contact radius: sitl's airframe's (a contact means the same thing in the env, sitl and here;
    the 0.35 m rotor tips would count as contacts passes the training env calls clear)."""
    collision_period_s: Annotated[float, arg(name="collision-period")] = 0.01
    """Simulated s between contact checks (obstacles, other vehicles, arena bounds)."""
    parm: str = str(QUADX_PARM)
    """The .parm file whose MOT_* values the motor model uses (the firmware's --defaults)."""
    status_s: float = 1.0
    """Wall s between status lines (JSON on stdout); 0: none."""

    def __post_init__(self) -> None:
        if not 1 <= self.n_vehicles <= 64:
            raise ValueError(f"n_vehicles must be in 1..64, got {self.n_vehicles}")
        if not (0 <= self.instance0 and json_port(self.instance0 + self.n_vehicles - 1) <= 65535):
            raise ValueError(f"instance0 {self.instance0} leaves no port for {self.n_vehicles} vehicles")
        if len(self.rangefinders_deg) > 6:
            raise ValueError("at most six rangefinders (rng_1..rng_6)")
        for n in ("stall_timeout_s", "lost_timeout_s", "truth_hz", "rangefinder_max_m"):
            if not getattr(self, n) > 0:
                raise ValueError(f"{n} must be > 0")


@dataclass
class BackendStats:
    steps: int = 0
    packets: int = 0
    bad_size: int = 0
    bad_magic: int = 0
    duplicates: int = 0
    stalls: int = 0
    """Times a live firmware was waited out (silent past the stall timeout; once per silence)."""
    resets: list = field(default_factory=list)
    """Vehicles reset because their firmware restarted (frame_count fell)."""
    lost: list = field(default_factory=list)
    """Vehicles whose firmware went silent past the lost timeout."""
    contacts: int = 0
    min_separation_m: float = math.inf


class JsonBackend:
    """N vehicles of one world, each the physics of one ArduCopter. Drive with :meth:`run` or
    :meth:`poll`."""

    def __init__(self, cfg: JsonBackendConfig, *, scenario: ScenarioConfig | None = None,
                 params: QuadXParams | None = None) -> None:
        self.cfg = cfg
        n = cfg.n_vehicles
        self.scenario = scenario or scenario_by_name(cfg.scenario)
        self.world = generate_worlds(self.scenario, 1, np.random.default_rng(cfg.seed), n_uavs=n)
        self.params = params or QuadXParams.from_parm(cfg.parm)
        self.starts = np.zeros((n, 3))
        self.starts[:, :2] = start_positions(self.scenario, n)
        self.yaw0 = math.radians(cfg.yaw_deg)
        self.state: RigidBodyState = initial_rigid_state(self.starts, self.yaw0)
        self.t_s = 0.0
        self.t_offset = np.zeros(n)            # world time at which vehicle i's firmware clock was 0
        self.pwm = np.zeros((n, 32))
        self.pending = np.zeros(n, bool)       # sent its packet for the coming step
        self.stalled = np.zeros(n, bool)       # waited out (silent past the stall timeout), not yet back
        self.connected = np.zeros(n, bool)     # heard, not lost
        self.last_heard = np.full(n, -math.inf)
        self.frame_count = np.full(n, -1, np.int64)
        self.frame_rate = np.full(n, 400.0)
        self.addr: list[tuple | None] = [None] * n
        self.stats = BackendStats()
        self.contact_prev = np.zeros(n, bool)
        self.new_contacts: list[int] = []
        self._since_collisions = math.inf
        self._truth_next_s = 0.0
        self.truth = open(cfg.truth_log, "w", buffering=1) if cfg.truth_log else None
        self.rng_bearing = np.radians(np.asarray(cfg.rangefinders_deg, np.float64))
        obs_c, obs_r = self.world.obstacles(0)
        self._obs_c, self._obs_r = obs_c, obs_r
        self.sel = selectors.DefaultSelector()
        self.socks: list[socket.socket] = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            try:
                s.bind((cfg.host, json_port(cfg.instance0 + i)))
            except OSError as e:
                s.close()
                self.close()
                raise OSError(f"cannot bind vehicle {i} to {cfg.host}:{json_port(cfg.instance0 + i)} ({e.strerror}): "
                              "another backend or firmware instance holds it; choose another --instance0") from None
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, i)
            self.socks.append(s)
        self.sensors = WorldSensors.from_config(cfg, self.world, self.scenario, n, host=cfg.host, seed=cfg.seed)
        self._sensors_next_s = 0.0
        # compile (or load from numba's cache) the physics step now, not on the first firmware packet
        rigid_step_fast(initial_rigid_state(self.starts[:1]), np.zeros((1, 4)), self.params, 0.0025)
        self.start_wall_s = time.monotonic()

    # ---- geometry ---------------------------------------------------------------------------

    def homes(self) -> list[tuple[float, float, float, float]]:
        """(lat, lon, alt AMSL, heading deg) of each vehicle's start: its firmware's --home."""
        return vehicle_homes(self.scenario, self.cfg.n_vehicles, self.cfg.origin, self.cfg.yaw_deg)

    def home_args(self) -> list[str]:
        """The ``--home`` value for each vehicle's firmware."""
        return [home_arg(h) for h in self.homes()]

    @property
    def ports(self) -> list[int]:
        return [json_port(self.cfg.instance0 + i) for i in range(self.cfg.n_vehicles)]

    # ---- I/O --------------------------------------------------------------------------------

    def close(self) -> None:
        for s in self.socks:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
        self.socks = []
        if self.truth:
            self.truth.close()
            self.truth = None
        if getattr(self, "sensors", None) is not None:
            self.sensors.close()

    def _receive(self, i: int, now: float) -> None:
        s = self.socks[i]
        while True:
            try:
                data, addr = s.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from a firmware that is gone
                return
            got = parse_servo_packet(data)
            if isinstance(got, str):
                if got == "size":
                    self.stats.bad_size += 1
                else:
                    self.stats.bad_magic += 1
                continue
            rate, count, pwm = got
            self.stats.packets += 1
            if self.frame_count[i] < 0 or count < self.frame_count[i]:
                if self.frame_count[i] >= 0:  # the firmware restarted: its vehicle starts over
                    self._reset_vehicle(i)
                    self.stats.resets.append(i)
                    self._log(f"vehicle {i}: firmware restarted (frame_count {self.frame_count[i]} -> {count}): reset")
                else:
                    self._log(f"vehicle {i}: firmware connected from {addr[0]}:{addr[1]}")
                self.t_offset[i] = self.t_s  # its clock starts at 0 with this step
                self.connected[i] = True
            elif not self.connected[i]:  # back after being lost, not restarted: the same clock
                self.connected[i] = True
                self._log(f"vehicle {i}: firmware back after {now - self.last_heard[i]:.1f} s of silence")
            elif count == self.frame_count[i]:
                self.stats.duplicates += 1
            self.frame_count[i] = count
            self.frame_rate[i] = rate if rate > 0 else 400.0
            n = min(pwm.shape[0], 32)
            self.pwm[i, :n] = pwm[:n]
            self.addr[i] = addr
            self.last_heard[i] = now
            self.pending[i] = True
            self.stalled[i] = False

    def _reset_vehicle(self, i: int) -> None:
        fresh = initial_rigid_state(self.starts[i:i + 1], self.yaw0)
        for name in ("pos_ned_m", "vel_ned_m_s", "quat", "rates_rad_s", "command", "accel_body_m_s2", "on_ground",
                     "ground_down_m"):
            getattr(self.state, name)[i] = getattr(fresh, name)[0]
        self.pwm[i] = 0.0
        self.contact_prev[i] = False

    def _log(self, text: str) -> None:
        print(json.dumps({"event": text, "t_s": round(self.t_s, 4)}), flush=True)

    # ---- lockstep ---------------------------------------------------------------------------

    def _due(self, now: float) -> bool:
        """Step now? Every connected firmware has sent, or the ones that have not are stalled."""
        if not self.pending.any():
            return False
        waiting = self.connected & ~self.pending
        if not waiting.any():
            return True
        silent = now - self.last_heard[waiting]
        return bool((silent > self.cfg.stall_timeout_s).all())

    def _check_lost(self, now: float) -> None:
        gone = self.connected & (now - self.last_heard > self.cfg.lost_timeout_s)
        for i in np.flatnonzero(gone):
            self.connected[i] = False
            self.pending[i] = False
            self.stats.lost.append(int(i))
            self._log(f"vehicle {i}: firmware lost (silent {now - self.last_heard[i]:.1f} s): motors stop")

    def step(self, now: float) -> None:
        """Advance the world one physics step and answer every firmware that asked for it."""
        rates = self.frame_rate[self.pending]
        dt = 1.0 / float(np.clip(rates.max() if rates.size else 400.0, 50.0, 4000.0))
        skipped = self.connected & ~self.pending & ~self.stalled
        if skipped.any():  # live firmwares waited out: counted once each until they send again
            self.stats.stalls += int(skipped.sum())
            self.stalled |= skipped
        self.state = rigid_step_fast(self.state, self.pwm, self.params, dt, active=self.connected)
        self.t_s += dt
        self.stats.steps += 1
        self._since_collisions += dt
        if self._since_collisions >= self.cfg.collision_period_s - 1e-9:  # contacts at 100 Hz, not per step
            self._since_collisions = 0.0
            self._collisions()
        s = self.state
        rel = s.pos_ned_m - self.starts
        rng = self._rangefinders() if self.rng_bearing.size else None
        for i in np.flatnonzero(self.pending):
            msg = sensor_json(self.t_s - self.t_offset[i], s.rates_rad_s[i], s.accel_body_m_s2[i], rel[i],
                              s.vel_ned_m_s[i], s.quat[i], None if rng is None else rng[i])
            try:
                self.socks[i].sendto(msg, self.addr[i])
            except OSError:
                pass
        self.pending[:] = False
        if self.sensors is not None and self.t_s >= self._sensors_next_s - 1e-9:  # 100 Hz is plenty for 10 Hz sensors
            self._sensors_next_s = self.t_s + 0.01
            self.sensors.tick(self.t_s, s.pos_ned_m, yaw_of(s.quat), ~s.on_ground)
        if self.truth is not None and self.t_s >= self._truth_next_s - 1e-9:
            self._truth_next_s = self.t_s + 1.0 / self.cfg.truth_hz
            self._write_truth(now)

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

    def _rangefinders(self) -> np.ndarray:
        """[N, R] distances (m) along horizontal rays at the configured body bearings."""
        s = self.state
        yaw = yaw_of(s.quat)
        ang = yaw[:, None] + self.rng_bearing[None, :]                       # [N, R]
        u = np.stack([np.cos(ang), np.sin(ang)], -1)                         # [N, R, 2]
        out = np.full(ang.shape, self.cfg.rangefinder_max_m)
        if self._obs_r.size:
            d = self._obs_c[None, :, :] - s.pos_ned_m[:, None, :2]           # [N, K, 2]
            proj = np.einsum("nrc,nkc->nrk", u, d)                           # [N, R, K]
            perp2 = (d * d).sum(-1)[:, None, :] - proj ** 2
            r2 = (self._obs_r ** 2)[None, None, :]
            inside = (d * d).sum(-1)[:, None, :] <= r2
            hit = (perp2 < r2) & (proj > 0)
            dist = np.where(inside, 0.0, np.where(hit, proj - np.sqrt(np.maximum(r2 - perp2, 0.0)), np.inf))
            out = np.minimum(out, dist.min(-1))
        return out

    def _write_truth(self, now: float) -> None:
        s = self.state
        p = self.params
        spinning = (self.pwm[:, :4] > p.pwm_min + 0.05 * (p.pwm_max - p.pwm_min)).any(-1) & self.connected
        self.truth.write(json.dumps({
            "t_s": round(self.t_s, 4), "wall_s": round(now, 4),
            "pos_ned_m": np.round(s.pos_ned_m, 4).tolist(), "vel_ned_m_s": np.round(s.vel_ned_m_s, 3).tolist(),
            "quat": np.round(s.quat, 5).tolist(), "armed": spinning.tolist(), "on_ground": s.on_ground.tolist(),
            "connected": self.connected.tolist(), "contacts": self.new_contacts}) + "\n")
        self.new_contacts = []

    def status(self) -> dict:
        wall = time.monotonic() - self.start_wall_s
        st = self.stats
        return {"t_s": round(self.t_s, 3), "wall_s": round(wall, 3), "steps": st.steps, "packets": st.packets,
                "connected": self.connected.tolist(), "stalls": st.stalls, "lost": st.lost, "resets": st.resets,
                "bad_size": st.bad_size, "bad_magic": st.bad_magic, "duplicates": st.duplicates,
                "contacts": st.contacts, "cpu_s": round(time.process_time(), 2),
                **({"camera_frames": self.sensors.camera_frames, "proximity_frames": self.sensors.proximity_frames}
                   if self.sensors is not None else {})}

    def poll(self, timeout_s: float) -> None:
        """Read what has arrived (waiting up to ``timeout_s``), then step if the barrier allows."""
        for key, _ in self.sel.select(timeout_s):
            self._receive(key.data, time.monotonic())
        now = time.monotonic()
        if self._due(now):
            self.step(now)

    def run(self, *, duration_s: float | None = None, stop=None) -> BackendStats:
        """Serve until ``stop()`` is true or ``duration_s`` of physics time has passed."""
        next_status = time.monotonic() + self.cfg.status_s if self.cfg.status_s > 0 else math.inf
        last_check = 0.0
        while not (stop and stop()) and (duration_s is None or self.t_s < duration_s - 1e-9):
            waiting = self.connected & ~self.pending
            timeout = 0.05
            if self.pending.any() and waiting.any():  # wake at the stall deadline at the latest
                timeout = max(0.0, float((self.last_heard[waiting] + self.cfg.stall_timeout_s).min()
                                         - time.monotonic()) + 1e-4)
                timeout = min(timeout, 0.05)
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
class JsonBackendCli:
    backend: JsonBackendConfig = field(default_factory=JsonBackendConfig)
    duration: float | None = None
    """Stop after this many physics seconds (None: until SIGINT/SIGTERM)."""
    summary: str = ""
    """Write a JSON summary here on exit."""


def main(argv: list[str] | None = None) -> int:
    from .backend_cli import serve
    def first(b) -> dict:  # the line the launcher waits for
        return {"homes": b.home_args(), "ports": b.ports, "starts_ned_m": b.starts.tolist()}
    return serve(JsonBackendCli, JsonBackend, first, argv,
                 prog="python -m sitl.ardupilot_json", description=(
        "Physics backend of real ArduCopter SITL over ArduPilot's JSON interface: vehicle i answers firmware "
        "instance instance0+i (arducopter -I instance0+i --model JSON:127.0.0.1) on UDP 9002+10(instance0+i). "
        "Prints each vehicle's --home, then a JSON status line per second."))


if __name__ == "__main__":
    sys.exit(main())
