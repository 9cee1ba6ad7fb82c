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
"""

from __future__ import annotations

import bisect
import json
import math
import selectors
import socket
import struct
import time
from collections import Counter, OrderedDict
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.signing import LINK_AUTOPILOT, FrameSigner, Verifier, verified_messages

from .authorise import sender_allowed
from .camera import CameraModel, CameraPose, png_with_pose, read_png_pose, render_camera
from .dynamics import AIRFRAMES, DEFAULT_AIRFRAME, Command, WindConfig, detect_collisions, initial_state, step
from .flavours import DEFAULT_INTERVALS_S, NEEDS_POSITION
from .telemetry_batch import BATCHED_MSG_IDS, obstacle_distance_frames, telemetry_frames
from .vehicle import MavVehicle
from .vehicle_types import ControlRow, Kinematics, VehicleConfig
from .world import ScenarioConfig, generate_worlds, scenario_by_name, start_positions

__all__ = ["ServerConfig", "SimServer", "proximity_ranges", "CLOCKS",
           "PROXIMITY_SECTOR_DEG", "PROXIMITY_SECTORS"]

CLOCKS = ("realtime", "lockstep")
ENCAPSULATED_DATA_BYTES = 253
_MAX_PEERS = 16
"""Peers per vehicle link; a new address is taken only while there is room (live peers are
never evicted: a flood from many ports must not cut the ground station off)."""
_PEER_TIMEOUT_S = 10.0
# replies that belong to the link a request came from (COMMAND_ACK, TIMESYNC, FTP): never
# broadcast, so a station does not receive acknowledgements for commands it never sent
_REPLY_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_ACK, mavlink.MAVLINK_MSG_ID_TIMESYNC,
                            mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL})


@dataclass(frozen=True)
class ServerConfig:
    n_vehicles: int = 4
    scenario: str = "sparse"
    seed: int = 0
    flavour: str = "ardupilot"
    host: str = "127.0.0.1"
    base_port: int = 15760
    """Vehicle i listens on base_port + i."""
    clock: str = "realtime"
    speedup: float = 1.0
    physics_hz: float = 50.0
    lockstep_period_s: float = 0.1
    """Simulated time per lockstep step: the controllers' period (10 Hz policy)."""
    lockstep_timeout_s: float = 1.0
    telemetry_hz: float = 10.0
    """Rate of LOCAL_POSITION_NED and ATTITUDE where the flavour streams them unasked (PX4);
    ArduPilot streams them only at the rates a client asks for, as ArduCopter does."""
    estimator_delay_s: float | None = None
    """Simulated s from start until the vehicles have a position estimate; None: the flavour's
    realistic figure (ArduPilot 40 s, PX4 5 s)."""
    camera_hz: float = 2.0
    camera_vehicle: int = 0
    """Index of the vehicle whose link receives camera frames (the leader); -1 for none."""
    airframe: str = DEFAULT_AIRFRAME.name
    setpoint_timeout_s: float = 1.0
    link_timeout_s: float = 5.0
    wind_gust_std_m_s: float = 0.0
    proximity_range_m: float = 3.0
    """Range of the simulated 360-degree proximity sensor (OBSTACLE_DISTANCE, 72 x 5 degree
    sectors, 10 Hz, to the vehicle's own link): what local sensing (DecAF) sees. 0 = off."""
    proximity_hz: float = 10.0
    truth_log: str = ""
    """If set, a JSON-lines file of ground truth (one line per physics step batch)."""
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing key (32 bytes): every vehicle signs what it sends and acts only on
    correctly signed, fresh frames (comms.radio.signing). None: unsigned links, as stock autopilots."""
    sysid_enforce: bool = False
    """ArduPilot flavour: SYSID_ENFORCE = 1 at boot (obey only gcs_sysid and the vehicle's own id)."""
    gcs_sysid: int = 255
    """ArduPilot flavour: SYSID_MYGCS at boot."""

    def __post_init__(self) -> None:
        for name in ("speedup", "physics_hz", "lockstep_period_s", "lockstep_timeout_s", "telemetry_hz", "camera_hz",
                     "setpoint_timeout_s", "link_timeout_s", "wind_gust_std_m_s", "proximity_range_m", "proximity_hz"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if not self.telemetry_hz > 0:
            raise ValueError(f"telemetry_hz must be > 0, got {self.telemetry_hz}")
        if self.camera_hz < 0 or self.proximity_hz <= 0 or self.proximity_range_m < 0 or self.wind_gust_std_m_s < 0:
            raise ValueError("camera_hz, proximity_range_m and wind_gust_std_m_s must be >= 0 and proximity_hz > 0")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("signing_key must be 32 bytes")
        if self.sysid_enforce and self.flavour != "ardupilot":
            raise ValueError("GCS system-id enforcement is an ArduPilot option; PX4 relies on signing")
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


# ---- proximity sensor --------------------------------------------------------------------------

PROXIMITY_SECTOR_DEG = 5
PROXIMITY_SECTORS = 72


def proximity_ranges(pos_ne_m: np.ndarray, obstacle_ne_m: np.ndarray, obstacle_radius_m: np.ndarray,
                     max_range_m: float) -> np.ndarray:
    """Ray-cast 72 horizontal rays (sector k points at k x 5 degrees from north, clockwise,
    i.e. towards east) from each vehicle [N, 2] against the obstacle discs: [N, 72] ranges
    in metres to the first surface, inf where nothing is within ``max_range_m``."""
    ang = np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG)
    d = np.stack((np.cos(ang), np.sin(ang)), axis=-1)                      # [S, 2]
    if len(obstacle_ne_m) == 0:
        return np.full((len(pos_ne_m), PROXIMITY_SECTORS), np.inf)
    rel = obstacle_ne_m[None, :, :] - pos_ne_m[:, None, :]                  # [N, K, 2]
    proj = np.einsum("nkc,sc->nks", rel, d)                                 # along-ray distance of centre
    perp2 = (rel ** 2).sum(-1)[..., None] - proj ** 2                       # squared miss distance
    half = np.sqrt(np.maximum(obstacle_radius_m[None, :, None] ** 2 - perp2, 0.0))
    t = np.where(perp2 <= obstacle_radius_m[None, :, None] ** 2, proj - half, np.inf)
    t = np.where(t < 0, np.where(proj + half > 0, 0.0, np.inf), t)       # inside a disc: range 0
    r = t.min(axis=1)
    return np.where(r <= max_range_m, r, np.inf)


# ---- camera frames over MAVLink ---------------------------------------------------------------

# ---- the server ---------------------------------------------------------------------------------

@dataclass
class _Peer:
    last_seen_wall_s: float


# log-spaced latency bins (s): 0.1 ms .. ~13 s, about 12 % wide; constant memory however long the run
_LAT_EDGES_S = [1e-4 * 1.12 ** k for k in range(104)]


class LatencyHist:
    """Counts of latencies in log-spaced bins, the exact maximum, and percentiles read off the bins
    (the upper edge of the bin the rank falls in: at most ~12 % high). Constant memory, so an
    hour's soak does not grow the simulator."""

    __slots__ = ("counts", "n", "max_s")

    def __init__(self) -> None:
        self.counts = [0] * (len(_LAT_EDGES_S) + 1)
        self.n = 0
        self.max_s = 0.0

    def add(self, x_s: float) -> None:
        self.counts[bisect.bisect_left(_LAT_EDGES_S, x_s)] += 1
        self.n += 1
        if x_s > self.max_s:
            self.max_s = x_s

    def percentile_s(self, q: float) -> float | None:
        if not self.n:
            return None
        rank, acc = q / 100.0 * self.n, 0
        for k, c in enumerate(self.counts):
            acc += c
            if acc >= rank and c:
                return min(_LAT_EDGES_S[k] if k < len(_LAT_EDGES_S) else self.max_s, self.max_s)
        return self.max_s

    def summary(self, coarse_ms=(1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)) -> dict:
        """p50/p90/p99/max (ms) and a coarse histogram: counts at or below each edge (ms), then over."""
        hist, k0 = {}, 0
        for e in coarse_ms:
            k1 = bisect.bisect_left(_LAT_EDGES_S, e * 1e-3 * (1 + 1e-9))
            hist[f"<={e}ms"] = sum(self.counts[k0:k1])
            k0 = k1
        hist[f">{coarse_ms[-1]}ms"] = sum(self.counts[k0:])
        r = (lambda x: None if x is None else round(1e3 * x, 3))
        return {"count": self.n, "p50_ms": r(self.percentile_s(50)), "p90_ms": r(self.percentile_s(90)),
                "p99_ms": r(self.percentile_s(99)), "max_ms": r(self.max_s) if self.n else None, "hist": hist}


@dataclass
class Stats:
    steps: int = 0
    late_ticks: int = 0
    """Real-time clock: physics ticks that started more than half a period after their schedule."""
    ticks: int = 0
    telemetry_ticks: int = 0
    """Real-time clock: ticks that sent LOCAL_POSITION_NED to some vehicle (with 50 Hz physics and
    10 Hz telemetry: every tick, each for a fifth of the swarm)."""
    late_telemetry_ticks: int = 0
    """Telemetry ticks whose telemetry had not all left more than half a physics period after the
    tick's schedule (the lateness a controller sees, the tick's own work included)."""
    lockstep_stalls: int = 0
    datagrams_in: int = 0
    datagrams_out: int = 0
    bad_datagrams: int = 0
    camera_frames: int = 0
    collisions_obstacle: int = 0
    collisions_uav: int = 0
    collisions_bounds: int = 0
    min_separation_m: float = float("inf")
    extra: dict = field(default_factory=dict)


@dataclass
class ControlCounters:
    """One vehicle's control steps as the simulator sees them: every LOCAL_POSITION_NED sent is a
    control step due; a SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms echoes that telemetry's
    (what the agent does, to the millisecond) answers it. Answered within one telemetry period
    (wall, speedup applied): on time; later: late; never, or only a newer tick answered: skipped."""

    telemetry_sent: int = 0
    on_time: int = 0
    late: int = 0
    skipped: int = 0
    latency_max_ms: float = 0.0


_LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_ANSWER_WAIT_S = 2.0
"""Wall s a control step may stay unanswered before it counts as skipped."""


class SimServer:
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
        self.parser = new_parser()  # reset for every datagram: frames never span two
        self.verifiers = [Verifier(cfg.signing_key) if cfg.signing_key else None for _ in self.vehicles]
        # frames are signed at the socket, in the order they leave (comms.radio.signing.FrameSigner)
        self.signers = [FrameSigner(cfg.signing_key, LINK_AUTOPILOT, resequence=True) if cfg.signing_key else None
                        for _ in self.vehicles]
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

    def _send(self, i: int, bufs: list[bytes], now_wall_s: float) -> None:
        if not bufs:
            return
        peers = self.peers[i]
        for addr in [a for a, p in peers.items() if now_wall_s - p.last_seen_wall_s > _PEER_TIMEOUT_S]:
            del peers[addr]
        if not peers:
            return
        bufs = self._signed(i, bufs)  # once, in sending order: every peer gets the same stream
        for addr in list(peers):
            self._send_to(i, bufs, addr, signed=True)

    def _signed(self, i: int, bufs: list[bytes]) -> list[bytes]:
        signer = self.signers[i]
        return bufs if signer is None else [signer.sign(b) for b in bufs]

    def _send_to(self, i: int, bufs: list[bytes], addr, *, signed: bool = False) -> None:
        if not signed:
            bufs = self._signed(i, bufs)
        sock = self.socks[i]
        for b in bufs:
            try:
                sock.sendto(b, addr)
                self.stats.datagrams_out += 1
            except (BlockingIOError, ConnectionRefusedError, OSError):
                pass  # a full buffer or a vanished peer must not stop the simulator

    def _peer(self, i: int, addr, now: float) -> _Peer | None:
        """The peer for ``addr``, created if there is room; None (counted) if the table is full
        of live peers. Only called for a datagram that held a valid, authorised frame."""
        peers = self.peers[i]
        peer = peers.get(addr)
        if peer is not None:
            return peer
        if len(peers) >= _MAX_PEERS:
            for a in [a for a, p in peers.items() if now - p.last_seen_wall_s > _PEER_TIMEOUT_S]:
                del peers[a]
            if len(peers) >= _MAX_PEERS:
                self.security[i]["peers_refused"] += 1
                return None
        peer = peers[addr] = _Peer(now)
        return peer

    def poll(self, timeout_s: float) -> None:
        """Receive and handle every datagram that arrives within ``timeout_s``."""
        for key, _ in self.sel.select(max(timeout_s, 0.0)):
            i = key.data
            sock = key.fileobj
            for _ in range(256):  # bounded, so one flooded link cannot starve the clock
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self._datagram(i, data, addr)

    def _datagram(self, i: int, data: bytes, addr) -> None:
        now = time.monotonic()
        self.stats.datagrams_in += 1
        v = self.vehicles[i]
        verifier, sec = self.verifiers[i], self.security[i]
        if verifier is not None:  # signature and timestamp checked on the raw frames, before parsing
            before = dict(verifier.refused)
            msgs, bad, _ = verified_messages(self.parser, verifier, data)
            for k, n in verifier.refused.items():
                if n != before.get(k, 0):
                    sec[k] += n - before.get(k, 0)
        else:
            msgs, bad, _ = parse_datagram(self.parser, data)
        if bad or not msgs:
            self.stats.bad_datagrams += 1
            v.counters.bad_datagrams += 1
        good = []
        enforce = v.flavour.name == "ardupilot" and v.cfg.sysid_enforce >= 0.5
        for m in msgs:
            if m.get_srcSystem() == v.cfg.sysid:  # our own companion: count sequence gaps (lost frames)
                comp, seq = m.get_srcComponent(), m.get_seq()
                last = self.companion_seq[i].get(comp)
                if last is not None and (seq - last - 1) % 256:
                    sec["companion_seq_lost"] += (seq - last - 1) % 256
                self.companion_seq[i][comp] = seq
            if not sender_allowed(own_sysid=v.cfg.sysid, enforce=enforce, gcs_sysid=int(v.cfg.gcs_sysid), msg=m):
                sec["sysid_refused"] += 1
                continue
            good.append(m)
        if not good:
            return  # garbage, forgeries and refused senders keep neither the link nor the lockstep alive
        peer = self._peer(i, addr, now)
        if peer is None:
            return
        peer.last_seen_wall_s = now
        for m in good:
            if m.get_msgId() == _SETPOINT_ID:
                self._answered(i, int(m.time_boot_ms), now)
        kin = self.kin(i)
        out: list[bytes] = []
        for m in good:
            try:
                out += v.handle(m, self.t_sim_s, now, kin)
            except Exception as e:  # a malformed field must never take the simulator down
                v.counters.bad_datagrams += 1
                self.stats.extra["handler_errors"] = self.stats.extra.get("handler_errors", 0) + 1
                self.stats.extra["last_handler_error"] = f"{m.get_type()}: {e!r}"
        self.answered[i] = True
        replies = [b for b in out if _msg_id(b) in _REPLY_MSG_IDS]
        self._send_to(i, replies, addr)  # acknowledgements go back on the link the request came from
        self._send(i, [b for b in out if _msg_id(b) not in _REPLY_MSG_IDS], now)

    # ---- simulation -----------------------------------------------------------------------

    def physics_step(self, dt: float) -> None:
        rows: list[ControlRow] = []
        now = time.monotonic()
        for i, v in enumerate(self.vehicles):
            rows.append(v.control(self.t_sim_s, now, self.kin(i)))
        cmd = Command(np.array([[r.mode for r in rows]]), np.array([[r.pos_ned_m for r in rows]]),
                      np.array([[r.vel_ned_m_s for r in rows]]), np.array([[r.accel_ned_m_s2 for r in rows]]),
                      np.array([[r.yaw_rad for r in rows]]))
        # vehicles share the airframe unless a parameter changed it: step each group in one batch
        groups: dict = {}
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
                                         "contacts": self.new_contacts, "control": self.resolved}) + "\n")
            self.resolved = []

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
        """Every vehicle's due output (what ``MavVehicle.periodic`` gives each), the streamed
        messages encoded per message type for all vehicles due at once."""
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
        lpn = {i for i in due.get(_LPN_ID, ()) if vs[i].estimator_ready}
        self.lpn_sent = len(lpn)
        for i, out in enumerate(outs):
            if out:
                self._send(i, out, now)
                if i in lpn:  # a control step is due from the moment its telemetry left
                    self._control_due(i, time.monotonic())
        self._camera(now)
        self._proximity(now)

    # ---- control steps: telemetry out, the setpoint answering it in --------------------------

    def _control_due(self, i: int, now: float) -> None:
        pend = self.unanswered[i]
        while pend:
            ms, (sent, t_s) = next(iter(pend.items()))
            if now - sent <= _ANSWER_WAIT_S:
                break
            pend.popitem(last=False)
            self._skipped(i, t_s, None)
        pend[int(self.t_sim_s * 1000) & 0xFFFFFFFF] = (now, self.t_sim_s)
        self.control[i].telemetry_sent += 1

    def _skipped(self, i: int, t_s: float, waited_s: float | None) -> None:
        self.control[i].skipped += 1
        if self.truth:
            self.resolved.append([i, round(t_s, 3), None, None if waited_s is None else round(1e3 * waited_s, 2)])

    def _answered(self, i: int, time_boot_ms: int, now: float) -> None:
        """A setpoint echoing ``time_boot_ms`` came in: it answers that telemetry (the agent's
        float round trip may give the millisecond below); older unanswered steps are skipped."""
        pend = self.unanswered[i]
        key = time_boot_ms if time_boot_ms in pend else time_boot_ms + 1
        hit = pend.pop(key, None)
        if hit is None:
            return  # a repeat answer, or a setpoint not answering our telemetry
        while pend:
            ms, (sent, t_s) = next(iter(pend.items()))
            if ms > key:
                break
            pend.popitem(last=False)
            self._skipped(i, t_s, now - sent)
        sent, t_s = hit
        lat = now - sent
        c = self.control[i]
        interval = self.vehicles[i].intervals_s.get(_LPN_ID, 0.0) or 1.0 / self.cfg.telemetry_hz
        period = interval / self.cfg.speedup if self.cfg.clock == "realtime" else interval
        if lat <= period:
            c.on_time += 1
        else:
            c.late += 1
        c.latency_max_ms = max(c.latency_max_ms, round(1e3 * lat, 3))
        self.answer_latency.add(lat)
        if self.truth:
            self.resolved.append([i, round(t_s, 3), round(1e3 * lat, 2), None])

    def _proximity(self, now_wall_s: float) -> None:
        if self.cfg.proximity_range_m <= 0:
            return
        due = self.t_sim_s + 1e-9 >= self.next_proximity_s
        if not due.any():
            return
        self.next_proximity_s[due] = np.maximum(self.next_proximity_s[due] + 1.0 / self.cfg.proximity_hz, self.t_sim_s)
        rows = [int(i) for i in np.flatnonzero(due) if self.peers[i] and self.vehicles[i].airborne]
        if not rows:
            return
        obs, rad = self.world.obstacles(0)
        r = proximity_ranges(self.state.pos_ned_m[0, rows, :2], obs, rad, self.cfg.proximity_range_m)
        max_cm = int(round(self.cfg.proximity_range_m * 100))
        cm = np.clip(np.where(np.isfinite(r), np.round(r * 100), max_cm + 1), 0, max_cm + 1).astype(np.int64)
        frames = obstacle_distance_frames([self.vehicles[i] for i in rows], self.t_sim_s, cm,
                                          sensor_type=mavlink.MAV_DISTANCE_SENSOR_LASER,
                                          increment_deg=PROXIMITY_SECTOR_DEG, min_cm=10, max_cm=max_cm,
                                          increment_f_deg=float(PROXIMITY_SECTOR_DEG), angle_offset_deg=0.0,
                                          frame=mavlink.MAV_FRAME_LOCAL_NED)
        for i, f in zip(rows, frames):
            self._send(i, [f], now_wall_s)

    def _camera(self, now_wall_s: float) -> None:
        ci = self.cfg.camera_vehicle
        if ci < 0 or self.cfg.camera_hz <= 0 or self.t_sim_s + 1e-9 < self.next_camera_s or not self.peers[ci]:
            return
        self.next_camera_s = max(self.next_camera_s + 1.0 / self.cfg.camera_hz, self.t_sim_s)
        p = self.state.pos_ned_m[0, ci]
        if -p[2] < 0.5:
            return  # on the ground the nadir camera sees nothing useful
        pose = CameraPose(float(p[0]), float(p[1]), float(p[2]), float(self.state.yaw_rad[0, ci]))
        others = np.delete(self.state.pos_ned_m[0, :, :2], ci, axis=0)
        obs, rad = self.world.obstacles(0)
        img = render_camera(self.camera, pose, obs, rad, uav_ne_m=others, arena=self.scenario,
                            texture_seed=self.cfg.seed, rng=self.rng)
        self._send(ci, self.image_messages(self.vehicles[ci], png_with_pose(img, pose, self.t_sim_s)), now_wall_s)
        self.stats.camera_frames += 1

    @staticmethod
    def image_messages(v: MavVehicle, png: bytes) -> list[bytes]:
        """DATA_TRANSMISSION_HANDSHAKE then ENCAPSULATED_DATA fragments of one PNG frame."""
        n = (len(png) + ENCAPSULATED_DATA_BYTES - 1) // ENCAPSULATED_DATA_BYTES
        h, w = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED).shape[:2]
        out = [v._pack(v.mav.data_transmission_handshake_encode(mavlink.MAVLINK_DATA_STREAM_IMG_PNG, len(png), w, h,
                                                                n, ENCAPSULATED_DATA_BYTES, 100))]
        for k in range(n):
            chunk = png[k * ENCAPSULATED_DATA_BYTES:(k + 1) * ENCAPSULATED_DATA_BYTES]
            out.append(v._pack(v.mav.encapsulated_data_encode(k, chunk.ljust(ENCAPSULATED_DATA_BYTES, b"\0"))))
        return out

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

    def status_line(self) -> str:
        wall = time.monotonic() - self.start_wall_s
        armed = sum(v.armed for v in self.vehicles)
        air = sum(v.airborne for v in self.vehicles)
        links = sum(bool(p) for p in self.peers)
        s = self.stats
        coll = s.collisions_obstacle + s.collisions_uav + s.collisions_bounds
        return (f"t_sim {self.t_sim_s:8.2f} s  x{self.t_sim_s / max(wall, 1e-9):5.2f} real time  links {links}/"
                f"{len(self.vehicles)}  armed {armed}  airborne {air}  collisions {coll}  in {s.datagrams_in}  "
                f"out {s.datagrams_out}  bad {s.bad_datagrams}  late {s.late_ticks}/{s.ticks}  "
                f"late telemetry {s.late_telemetry_ticks}/{s.telemetry_ticks}  stalls {s.lockstep_stalls}")

    def summary(self) -> dict:
        d = asdict(self.stats)
        d["t_sim_s"] = self.t_sim_s
        d["wall_s"] = round(time.monotonic() - self.start_wall_s, 3)
        d["cpu_s"] = round(time.process_time() - self.start_cpu_s, 3)  # this process, since start-up
        d["tick_lateness"] = self.tick_lateness.summary()
        d["telemetry_lateness"] = self.telemetry_lateness.summary()
        ctl = [asdict(c) for c in self.control]
        d["control_steps"] = {
            "definition": "a LOCAL_POSITION_NED sent is a control step due; the setpoint echoing its time_boot_ms "
                          "answers it: on time within one telemetry period (wall), late after, skipped if never "
                          "answered (or only a newer one was)",
            **{k: sum(c[k] for c in ctl) for k in ("telemetry_sent", "on_time", "late", "skipped")},
            "pending": sum(len(p) for p in self.unanswered),
            "latency": self.answer_latency.summary()}
        d["vehicles"] = [{"sysid": v.cfg.sysid, "armed": v.armed, "mode": v.mode, "collided": v.collided,
                          **asdict(v.counters), "refused": dict(self.security[i]), "peers": len(self.peers[i]),
                          "control": ctl[i]}
                         for i, v in enumerate(self.vehicles)]
        d["signing"] = bool(self.cfg.signing_key)
        d["refused"] = dict(sum(self.security, Counter()))
        if not math.isfinite(d["min_separation_m"]):
            d["min_separation_m"] = None  # strict JSON has no Infinity
        return d


def _msg_id(frame: bytes) -> int:
    """Message id of one packed MAVLink 2 frame (our own output: always v2)."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16) if len(frame) > 9 and frame[0] == 0xFD else -1
