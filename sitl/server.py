"""The simulator process: N MAVLink vehicles on UDP, one world, one clock.

Vehicle ``i`` (system id ``i + 1``, component 1) listens on ``base_port + i`` and answers
every peer that has sent to it (pymavlink's ``udpin:`` semantics), so a client connects
with ``udpout:127.0.0.1:<port>`` (pymavlink) or ``udp://:<port>`` style ground stations
pointed at that port. Nothing is sent to a vehicle's link before a peer has spoken, except
that nothing is lost: telemetry simply starts when the first peer appears.

Clocks:

- ``realtime``: physics at ``physics_hz`` simulated Hz, paced to wall time x ``speedup``.
- ``lockstep``: simulated time advances by ``lockstep_period_s`` only once every vehicle
  with a live controller has *answered* the telemetry of the current step (sent any
  message after it; normally its setpoint), so runs are deterministic in simulated time
  and run as fast as the controllers allow. A controller silent for ``lockstep_timeout_s``
  (wall) does not block the swarm: the step goes on and ``lockstep_stalls`` counts it.
  With no controller connected at all, time runs at real-time pace.

SYSTEM_TIME and TIMESYNC report simulated time; heartbeats go at 1 Hz of wall time, since
that is what ground stations time out on.

This module owns the configuration, the construction of the swarm and its sockets, the batched
physics step, collisions, the telemetry emission and the two clocks; the links, the sensors and
the statistics are mixins of :class:`SimServer` in ``sitl.server_links``, ``sitl.server_sensors``
and ``sitl.server_stats``.
"""

from __future__ import annotations

import json
import math
import selectors
import socket
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from tyro.conf import arg

from comms.dataclass_config import text_flag
from comms.radio.datagram import new_parser
from comms.radio.signing import LINK_AUTOPILOT, FrameSigner, Keyring, Verifier, as_keyring, load_keyring

from .camera import CameraModel
from .dynamics import AIRFRAMES, DEFAULT_AIRFRAME, Command, WindConfig, detect_collisions, initial_state, step
from .fastmav import FastParser, FastSigner
from .flavours import DEFAULT_INTERVALS_S, FLAVOURS, NEEDS_POSITION
from .server_links import LinksMixin, _Peer
from .server_sensors import SensorsMixin
from .server_stats import _LPN_ID, ControlCounters, LatencyHist, Stats, StatsMixin
from .telemetry_batch import BATCHED_MSG_IDS, telemetry_frames
from .vehicle import MavVehicle
from .vehicle_types import ControlRow, Kinematics, VehicleConfig
from .world import ScenarioConfig, generate_worlds, scenario_by_name, start_positions

__all__ = ["ServerConfig", "SimServer", "CLOCKS"]

CLOCKS = ("realtime", "lockstep")


_KEY = text_flag(lambda path: load_keyring(path) if path else None, lambda v: "", "FILE")


@dataclass(frozen=True)
class ServerConfig:
    """The simulated swarm; every field is a ``sitl`` flag."""

    n_vehicles: Annotated[int, arg(name="vehicles", aliases=("-n",))] = 4
    """Number of vehicles."""
    scenario: str = "sparse"
    """A built-in scenario (sitl.world.SCENARIOS) or a .toml/.json scenario file."""
    seed: int = 0
    """World and noise seed."""
    flavour: Literal[tuple(sorted(FLAVOURS))] = "ardupilot"
    """The autopilot to imitate."""
    host: str = "127.0.0.1"
    """Address to bind."""
    base_port: int = 15760
    """Vehicle i listens on base_port + i."""
    clock: Literal[CLOCKS] = "realtime"
    """Real time, or lockstep with the controllers."""
    speedup: float = 1.0
    """Real-time clock: simulated s per wall s."""
    physics_hz: float = 50.0
    """Physics rate (simulated Hz)."""
    lockstep_period_s: Annotated[float, arg(name="lockstep-period")] = 0.1
    """Simulated time per lockstep step: the controllers' period (10 Hz policy)."""
    lockstep_timeout_s: Annotated[float, arg(name="lockstep-timeout")] = 1.0
    """Lockstep: wall s to wait for a silent controller."""
    telemetry_hz: float = 10.0
    """Rate of LOCAL_POSITION_NED and ATTITUDE where the flavour streams them unasked (PX4);
    ArduPilot streams them only at the rates a client asks for, as ArduCopter does."""
    estimator_delay_s: Annotated[float | None, arg(name="estimator-delay")] = None
    """Simulated s from start until the vehicles have a position estimate (LOCAL_POSITION_NED,
    GPS health, arming); None: the flavour's realistic figure (ArduPilot 40 s, PX4 5 s)."""
    camera_hz: float = 2.0
    """Camera frames to the leader, per simulated s."""
    camera_vehicle: int = 0
    """Index of the vehicle whose link receives camera frames (the leader); -1 for none."""
    airframe: Literal[tuple(sorted(AIRFRAMES))] = DEFAULT_AIRFRAME.name
    """The airframe's dynamics (sitl.dynamics.AIRFRAMES)."""
    setpoint_timeout_s: Annotated[float, arg(name="setpoint-timeout")] = 1.0
    """S without a setpoint in guided/offboard flight: brake and hold after."""
    link_timeout_s: Annotated[float, arg(name="link-timeout")] = 5.0
    """S of link silence in flight: land after."""
    wind_gust_std_m_s: Annotated[float, arg(name="wind-gust")] = 0.0
    """Gust std, m/s."""
    proximity_range_m: Annotated[float, arg(name="proximity-range")] = 3.0
    """Range of the simulated 360-degree proximity sensor (OBSTACLE_DISTANCE, 72 x 5 degree
    sectors, 10 Hz, to the vehicle's own link): what local sensing (DecAF) sees. 0 = off."""
    proximity_hz: float = 10.0
    """Proximity sensor rate (simulated Hz)."""
    truth_log: str = ""
    """If set, a JSON-lines file of ground truth (one line per physics step batch)."""
    signing_key: Annotated[Keyring | bytes | None, _KEY] = field(default=None, repr=False)
    """MAVLink 2 signing key FILE (64 hex digits or 32 bytes; /dev/fd/N for an inherited pipe):
    every vehicle signs what it sends and acts only on correctly signed, fresh frames
    (comms.radio.signing). A keyring file with per-vehicle keys: vehicle i uses its own
    'autopilot i' key. None: unsigned links, as stock autopilots."""
    sysid_enforce: bool = False
    """ArduPilot flavour: SYSID_ENFORCE = 1 at boot (obey only gcs_sysid and the vehicle's own id)."""
    gcs_sysid: int = 255
    """ArduPilot flavour: SYSID_MYGCS at boot."""
    fast_mavlink: bool = True
    """Decode inbound setpoints and heartbeats with sitl.fastmav's struct path and sign with its
    signer (the same messages and bytes as pymavlink's); False: pymavlink for every frame."""
    datagram_bytes: int = 1400
    """Pack the frames a vehicle sends at once into UDP datagrams of at most this many bytes
    (as PX4 and ArduPilot do); 0: one frame per datagram."""

    def __post_init__(self) -> None:
        for name in ("speedup", "physics_hz", "lockstep_period_s", "lockstep_timeout_s", "telemetry_hz", "camera_hz",
                     "setpoint_timeout_s", "link_timeout_s", "wind_gust_std_m_s", "proximity_range_m", "proximity_hz"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if not self.telemetry_hz > 0:
            raise ValueError(f"telemetry_hz must be > 0, got {self.telemetry_hz}")
        if self.camera_hz < 0 or self.proximity_hz <= 0 or self.proximity_range_m < 0 or self.wind_gust_std_m_s < 0:
            raise ValueError("camera_hz, proximity_range_m and wind_gust_std_m_s must be >= 0 and proximity_hz > 0")
        object.__setattr__(self, "signing_key", as_keyring(self.signing_key))  # a run key or a keyring
        if self.signing_key is not None and self.signing_key.per_vehicle_keys:
            missing = [i for i in range(self.n_vehicles) if ("autopilot", i) not in self.signing_key.keys]
            if missing:
                raise ValueError(f"the keyring holds no autopilot key for vehicles {missing[:8]}")
        if self.sysid_enforce and self.flavour != "ardupilot":
            raise ValueError("GCS system-id enforcement is an ArduPilot option; PX4 relies on signing")
        if not 0 <= self.datagram_bytes <= 65507:
            raise ValueError(f"datagram_bytes must be in 0..65507 (a UDP payload), got {self.datagram_bytes}")
        if not 1 <= self.gcs_sysid <= 255:
            raise ValueError(f"gcs_sysid must be in 1..255, got {self.gcs_sysid}")
        if not 1 <= self.n_vehicles <= 250:
            raise ValueError(f"n_vehicles must be in 1..250, got {self.n_vehicles}")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if self.airframe not in AIRFRAMES:
            raise ValueError(f"airframe must be one of {sorted(AIRFRAMES)}, got {self.airframe!r}")
        if not 1 <= self.base_port <= 65535 - self.n_vehicles:
            raise ValueError(f"base_port {self.base_port} leaves no room for {self.n_vehicles} ports")
        if not self.speedup > 0 or not self.physics_hz > 0 or not self.lockstep_period_s > 0:
            raise ValueError("speedup, physics_hz and lockstep_period_s must be > 0")
        if not -1 <= self.camera_vehicle < self.n_vehicles:
            raise ValueError(f"camera_vehicle must be -1 or in 0..{self.n_vehicles - 1}")


# ---- the server ---------------------------------------------------------------------------------

class SimServer(LinksMixin, SensorsMixin, StatsMixin):
    """N vehicles, one world. Call :meth:`run` (blocking) or drive it with :meth:`poll`."""

    def __init__(self, cfg: ServerConfig, *, scenario: ScenarioConfig | None = None) -> None:
        self.cfg = cfg
        self.scenario = scenario or scenario_by_name(cfg.scenario)
        self.rng = np.random.default_rng(cfg.seed)
        self.world = generate_worlds(self.scenario, 1, self.rng, n_uavs=cfg.n_vehicles)
        self.airframe = AIRFRAMES[cfg.airframe]
        starts = np.zeros((1, cfg.n_vehicles, 3))
        starts[0, :, :2] = start_positions(self.scenario, cfg.n_vehicles)
        self.state = initial_state(starts)
        # a swarm big enough for the compiled collision loop loads it now, not at the first
        # tick with vehicles in the air (numba's import and cache load stalled that tick by
        # 0.6-0.9 s at N = 250: 9-17 % of the bench's physics ticks late)
        detect_collisions(self.state.pos_ned_m, self.world, active=np.zeros((1, cfg.n_vehicles), bool))
        self.wind = WindConfig(gust_std_m_s=cfg.wind_gust_std_m_s)
        self.camera = CameraModel()
        self.t_sim_s = 0.0
        self.start_wall_s = time.monotonic()
        self.start_cpu_s = time.process_time()
        unix0 = time.time()
        self.vehicles = [
            MavVehicle(VehicleConfig(sysid=i + 1, flavour=cfg.flavour, setpoint_timeout_s=cfg.setpoint_timeout_s,
                                     link_timeout_s=cfg.link_timeout_s, takeoff_alt_m=self.scenario.altitude_m,
                                     estimator_delay_s=cfg.estimator_delay_s,
                                     sysid_enforce=float(cfg.sysid_enforce), gcs_sysid=float(cfg.gcs_sysid)),
                       self.airframe, starts[0, i], start_wall_s=self.start_wall_s, unix_epoch_s=unix0)
            for i in range(cfg.n_vehicles)]
        # real time: vehicle i's streams and proximity run on phase (i mod k) physics ticks of the
        # telemetry period, so each tick sends 1/k of the swarm's telemetry instead of all of it every
        # k-th tick (250 vehicles' telemetry on one tick made it ~30 ms long: late). Lockstep sends
        # every vehicle's telemetry of a step together, as before.
        k = max(1, int(round(cfg.physics_hz / cfg.telemetry_hz))) if cfg.clock == "realtime" else 1
        self.phase_s = np.array([(i % k) / cfg.physics_hz for i in range(cfg.n_vehicles)])
        for i, v in enumerate(self.vehicles):
            for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE):
                v.set_default_interval(msg_id, 1.0 / cfg.telemetry_hz)
            if k > 1:
                v.stream_phase_s = float(self.phase_s[i])
                v.next_heartbeat_wall_s += float(self.phase_s[i])
        self.peers: list[dict[tuple, _Peer]] = [{} for _ in self.vehicles]
        # reset for every datagram: frames never span two
        self.parser = FastParser() if cfg.fast_mavlink else new_parser()
        keys = cfg.signing_key  # vehicle i: its own key under per-vehicle keys, else the run's
        self.verifiers = [Verifier(keys.autopilot(i)) if keys else None for i in range(len(self.vehicles))]
        # frames are signed at the socket, in the order they leave (comms.radio.signing.FrameSigner)
        signer = FastSigner if cfg.fast_mavlink else FrameSigner
        self.signers = [signer(keys.autopilot(i), LINK_AUTOPILOT, resequence=True) if keys else None
                        for i in range(len(self.vehicles))]
        # per vehicle: frames refused by signing or authorisation, peers refused, ...
        self.security: list[Counter] = [Counter() for _ in self.vehicles]
        self.companion_seq: list[dict[int, int]] = [{} for _ in self.vehicles]
        self.sel = selectors.DefaultSelector()
        self.socks: list[socket.socket] = []
        for i in range(cfg.n_vehicles):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            try:
                s.bind((cfg.host, cfg.base_port + i))
            except OSError as e:
                for t in self.socks:
                    t.close()
                s.close()
                raise OSError(f"cannot bind vehicle {i + 1} to {cfg.host}:{cfg.base_port + i} ({e.strerror}); "
                              f"choose another --base-port") from None
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, i)
            self.socks.append(s)
        self.stats = Stats()
        self.tick_lateness = LatencyHist()
        """Real-time clock: how late each physics tick started."""
        self.telemetry_lateness = LatencyHist()
        """Real-time clock: how late each telemetry tick's telemetry had all left."""
        self.answer_latency = LatencyHist()
        """Telemetry sent -> the setpoint answering it received, all vehicles."""
        self.control = [ControlCounters() for _ in range(cfg.n_vehicles)]
        # per vehicle: time_boot_ms of each LOCAL_POSITION_NED not yet answered -> (wall sent, t_sim)
        self.unanswered: list[OrderedDict] = [OrderedDict() for _ in range(cfg.n_vehicles)]
        self.mode_changes: list[list] = []
        """Mode changes commanded by a message since the last truth line: [vehicle, t_s, mode,
        sender sysid, sender compid] (a ground station's take-over is one from another system)."""
        self.resolved: list[list] = []
        """Control steps resolved since the last truth line: [vehicle, t_s, latency_ms | None,
        waited_ms | None]; a skipped step's waited_ms is how long until a newer one was answered."""
        self.lpn_sent = 0
        """LOCAL_POSITION_NED frames the latest emit_telemetry sent (a telemetry tick if any)."""
        self.collided_prev = np.zeros(cfg.n_vehicles, bool)
        self.new_contacts: list[int] = []
        self.next_camera_s = 0.0
        self.next_proximity_s = self.phase_s.copy()  # per vehicle
        self.frame_id = 0
        self.answered = [False] * cfg.n_vehicles
        self.step_sent_wall_s = time.monotonic()
        self.truth = open(cfg.truth_log, "w", buffering=1) if cfg.truth_log else None  # line-buffered: the launcher tails it

    # ---- I/O edge -------------------------------------------------------------------------

    @property
    def ports(self) -> list[int]:
        return [self.cfg.base_port + i for i in range(self.cfg.n_vehicles)]

    def close(self) -> None:
        for s in self.socks:
            self.sel.unregister(s)
            s.close()
        self.socks = []
        if self.truth:
            self.truth.close()

    def kin(self, i: int) -> Kinematics:
        s = self.state
        return Kinematics(s.pos_ned_m[0, i], s.vel_ned_m_s[0, i], s.accel_ned_m_s2[0, i], float(s.yaw_rad[0, i]))

    # ---- simulation -----------------------------------------------------------------------

    def physics_step(self, dt: float) -> None:
        now = time.monotonic()
        s, t = self.state, self.t_sim_s
        pos, vel, acc, yaw = s.pos_ned_m[0], s.vel_ned_m_s[0], s.accel_ned_m_s2[0], s.yaw_rad[0].tolist()
        rows: list[ControlRow] = [v.control(t, now, Kinematics(pos[i], vel[i], acc[i], yaw[i]))
                                  for i, v in enumerate(self.vehicles)]
        n = len(rows)
        cmd = Command(np.array([[r.mode for r in rows]]), np.concatenate([r.pos_ned_m for r in rows]).reshape(1, n, 3),
                      np.concatenate([r.vel_ned_m_s for r in rows]).reshape(1, n, 3),
                      np.concatenate([r.accel_ned_m_s2 for r in rows]).reshape(1, n, 3),
                      np.array([[r.yaw_rad for r in rows]], np.float64))
        # vehicles share the airframe unless a parameter changed it: step each group in one batch
        af0 = self.vehicles[0].airframe
        groups: dict = {af0: None}
        if any(v.airframe is not af0 for v in self.vehicles):
            groups = {}
            for i, v in enumerate(self.vehicles):
                groups.setdefault(v.airframe, []).append(i)
        if len(groups) == 1:
            self.state = step(self.state, cmd, self.vehicles[0].airframe, dt, wind=self.wind, rng=self.rng)
        else:
            new = self.state.copy()
            for af, idx in groups.items():
                res = step(self.state, cmd, af, dt, wind=self.wind, rng=self.rng)
                for name in ("pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2", "yaw_rad"):
                    getattr(new, name)[0, idx] = getattr(res, name)[0, idx]
                new.wind_ned_m_s = res.wind_ned_m_s
            self.state = new
        self.t_sim_s += dt
        self.stats.steps += 1
        self._collisions()
        if self.truth:
            self.truth.write(json.dumps({"t_s": round(self.t_sim_s, 4), "wall_s": round(time.monotonic(), 4),
                                         "pos_ned_m": np.round(self.state.pos_ned_m[0], 4).tolist(),
                                         "vel_ned_m_s": np.round(self.state.vel_ned_m_s[0], 3).tolist(),
                                         "armed": [v.armed for v in self.vehicles],
                                         "contacts": self.new_contacts, "control": self.resolved,
                                         **({"modes": self.mode_changes} if self.mode_changes else {})}) + "\n")
            self.resolved = []
            self.mode_changes = []

    def _collisions(self) -> None:
        airborne = np.array([[v.airborne for v in self.vehicles]])
        c = detect_collisions(self.state.pos_ned_m, self.world, active=airborne,
                              body_radius_m=self.airframe.body_radius_m)
        if airborne.sum() >= 2:
            self.stats.min_separation_m = min(self.stats.min_separation_m, float(c.min_separation_m[0]))
        hit = c.any[0]
        self.new_contacts = [int(i) for i in np.flatnonzero(hit & ~self.collided_prev)]
        for i in np.flatnonzero(hit & ~self.collided_prev):
            kind = "obstacle" if c.obstacle[0, i] else "uav" if c.uav[0, i] else "bounds"
            counter = f"collisions_{kind}"
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
            self.vehicles[i].collided = True
            self.vehicles[i]._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Collision: {kind}")
        self.collided_prev = hit

    def emit_telemetry(self) -> None:
        """Every vehicle's due output (what ``MavVehicle.periodic`` gives each, then its proximity
        sensor's), the streamed messages encoded per message type for all vehicles due at once, and
        each vehicle's sent together (sitl.fastmav.datagrams)."""
        now = time.monotonic()
        t = self.t_sim_s
        vs = self.vehicles
        outs: list[list[bytes]] = []
        due: dict[int, list[int]] = {}
        for i, v in enumerate(vs):
            outs.append(v.pending_and_heartbeat(t, now))
            if self.peers[i]:
                for msg_id in v.due_streams(t):
                    due.setdefault(msg_id, []).append(i)
        if due:
            s = self.state
            for msg_id in DEFAULT_INTERVALS_S:  # the order periodic() sends them in
                rows = due.get(msg_id)
                if not rows:
                    continue
                if msg_id in NEEDS_POSITION:
                    rows = [i for i in rows if vs[i].estimator_ready]
                if msg_id in BATCHED_MSG_IDS:
                    idx = np.array(rows, np.intp)
                    frames = telemetry_frames(msg_id, [vs[i] for i in rows], t, s.pos_ned_m[0, idx],
                                              s.vel_ned_m_s[0, idx], s.accel_ned_m_s2[0, idx], s.yaw_rad[0, idx])
                    for i, f in zip(rows, frames):
                        outs[i].append(f)
                else:
                    for i in rows:
                        msg = vs[i]._message(msg_id, t, self.kin(i))
                        if msg is not None:
                            outs[i].append(vs[i]._pack(msg))
        self._proximity(outs)
        lpn = {i for i in due.get(_LPN_ID, ()) if vs[i].estimator_ready}
        self.lpn_sent = len(lpn)
        for i, out in enumerate(outs):
            if out:
                self._send(i, out, now)
                if i in lpn:  # a control step is due from the moment its telemetry left
                    self._control_due(i, time.monotonic())
        self._camera(now)

    # ---- clocks ---------------------------------------------------------------------------

    def _lockstep_ready(self, now: float) -> bool:
        """Every vehicle with a live controller (heard within the lockstep timeout) has answered."""
        for i, v in enumerate(self.vehicles):
            heard = v.last_heard_wall_s
            if not self.answered[i] and heard is not None and now - heard < self.cfg.lockstep_timeout_s:
                return False
        return True

    def _any_controller(self, now: float) -> bool:
        return any(v.last_heard_wall_s is not None and now - v.last_heard_wall_s < self.cfg.lockstep_timeout_s
                   for v in self.vehicles)

    def run(self, *, duration_s: float | None = None, stop=None, status=None) -> Stats:
        """Serve until ``stop()`` is true or ``duration_s`` of simulated time has passed.

        ``status(server)`` is called about once per wall second (the CLI prints a line).
        """
        dt = 1.0 / self.cfg.physics_hz
        next_status = time.monotonic() + 1.0
        self.emit_telemetry()
        next_tick = time.monotonic()
        while not (stop and stop()) and (duration_s is None or self.t_sim_s < duration_s - 1e-9):
            now = time.monotonic()
            if self.cfg.clock == "realtime":
                if now >= next_tick:
                    self.stats.ticks += 1
                    late_s = 0.5 * dt / self.cfg.speedup
                    if now - next_tick > late_s:
                        self.stats.late_ticks += 1
                    self.tick_lateness.add(now - next_tick)
                    # read what has arrived first: a simulator running behind (CPU starved) must not
                    # step physics on stale input, nor take controllers queued in its socket for
                    # silent ones (the link-loss failsafe landed a whole 16-UAV swarm that way)
                    self.poll(0.0)
                    self.physics_step(dt)
                    self.emit_telemetry()
                    if self.lpn_sent:
                        sent_late_s = time.monotonic() - next_tick
                        self.stats.telemetry_ticks += 1
                        self.stats.late_telemetry_ticks += sent_late_s > late_s
                        self.telemetry_lateness.add(sent_late_s)
                    next_tick += dt / self.cfg.speedup
                    if now - next_tick > 1.0:  # far behind (suspended?): resynchronise, do not spiral
                        next_tick = now
                    continue
                self.poll(next_tick - now)
            else:
                period = self.cfg.lockstep_period_s
                idle = not self._any_controller(now)
                due = (now - self.step_sent_wall_s >= period) if idle else (
                    self._lockstep_ready(now) or now - self.step_sent_wall_s > self.cfg.lockstep_timeout_s)
                if due:
                    # with no controller connected, time runs at real-time pace rather than racing ahead
                    if not idle and not self._lockstep_ready(now):
                        self.stats.lockstep_stalls += 1
                    n_sub = max(1, int(round(period / dt)))
                    for _ in range(n_sub):
                        self.physics_step(period / n_sub)
                    self.answered = [False] * len(self.vehicles)
                    self.emit_telemetry()
                    self.step_sent_wall_s = time.monotonic()
                    self.poll(0.0)
                else:
                    wait = period - (now - self.step_sent_wall_s) if idle else 0.002
                    self.poll(min(max(wait, 0.0), 0.01))
            if status is not None and now >= next_status:
                next_status = now + 1.0
                status(self)
        return self.stats
