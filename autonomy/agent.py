"""The autonomy process of one UAV: autopilot link, swarm radio, perception, policy.

One process per UAV (``swarm-agent``), role ``leader`` or ``follower``. It does not know
whether its autopilot is the simulator or a real ArduPilot/PX4: it speaks MAVLink over
``udpout:``/``udpin:``/``tcp:`` or a serial device, reads the flavour from the heartbeat,
and uses each flavour's conventions (GUIDED and take-off with param7 on ArduPilot;
MIS_TAKEOFF_ALT, a setpoint stream and then OFFBOARD on PX4).

Per control step (one LOCAL_POSITION_NED, 10 Hz; in lockstep SITL the setpoint it sends is
also its answer to the step):

- leader: newest camera frame -> semantic encoder -> quantised payload -> swarm radio;
  its own detections on the raw frame feed its own obstacle map;
- follower: reassembled payload -> decoder (erasures as zeros) -> detector -> localise
  with the pose in the payload header -> EKF obstacle map; lost images only predict;
- all: the neighbours' state broadcasts, the obstacle list (the map while payloads keep
  coming, else local sensing from OBSTACLE_DISTANCE: the DecAF behaviour, logged),
  ``build_observation`` (the same function the policy was trained with), the policy's
  acceleration, sent as an acceleration (or integrated velocity) setpoint.

The pilot can always take over: once the vehicle leaves GUIDED/OFFBOARD the agent stops
commanding and exits. Logging is injected (``hooks``); this module never calls Rerun.
"""

from __future__ import annotations

import json
import math
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from comms.channel import complex_to_real, real_to_complex
from comms.payload import Footprint, LeaderPose, Payload, Scheme
from comms.radio import NeighbourState, RadioConfig, RadioLink, UavState, state_rate_for
from comms.reassembly import ReceivedPayload
from comms.signing import LINK_AUTOPILOT, KeyError_, Verifier, load_key, sign_outgoing
from sitl.camera import CameraModel, CameraPose, footprint_corners_ne, read_png_pose

from .observation import build_observation
from .safety import ShieldConfig, shield_acceleration
from .sensing import discs_from_ranges, ranges_from_obstacle_distance

__all__ = ["AgentConfig", "AgentError", "AutopilotLink", "MavlinkCamera", "FolderCamera", "VideoCamera",
           "Agent", "NullHooks"]

ACCEL_ONLY = 0x0C3F
VEL_ONLY = 0x0DC7
POS_ONLY = 0x0DF8
ROLES = ("leader", "follower")
SCHEMES = ("semantic", "digital", "none")
SETPOINTS = ("accel", "velocity")


class AgentError(RuntimeError):
    """A condition the agent cannot fly with; the message says what to check."""


@dataclass(frozen=True)
class AgentConfig:
    role: str = "follower"
    uav_index: int = 1
    """0 is the leader; the MAVLink system id is uav_index + 1."""
    n_uavs: int = 4
    autopilot: str = "udpout:127.0.0.1:15760"
    """pymavlink connection string (udpout:, udpin:, tcp:, or a serial device)."""
    baud: int = 57600
    radio_host: str = "127.0.0.1"
    radio_port: int = 14600
    scheme: str = "semantic"
    """'semantic' (leader broadcasts its encoded camera), 'digital' (HEVC + 5G LDPC + QAM
    baseline in the same channel uses), or 'none' (DecAF: local sensing only)."""
    digital_scheme: str = "ldpc23_16qam"
    """Digital baseline configuration (comms.digital.DIGITAL_SCHEMES)."""
    channel_uses: int = 512
    """Complex channel uses per image for the digital baseline: the semantic codec's budget."""
    target_ne_m: tuple[float, float] = (18.0, 0.0)
    altitude_m: float = 5.0
    policy_path: str = "models/policy_semanticbc.pt"
    codec_path: str = "models/codec_ppo.pt"
    detector_path: str = "models/detector.pt"
    receiver: str = "awgn"
    """Which decoder of the codec this follower uses (its channel kind)."""
    image_rate_hz: float = 2.0
    state_rate_hz: float = 0.0
    """State broadcasts per second; 0: the highest of 10/5/2 Hz that keeps the swarm's link
    budget within 90 % of the radio (comms.radio.state_rate_for: 10 Hz up to 8 UAVs, 5 Hz up to 16)."""
    payload_fallback_s: float = 3.0
    """No payload for this long: fall back to local sensing (DecAF), until payloads return."""
    setpoint: str = "accel"
    """'accel' (the policy's own action; SITL default) or 'velocity' (integrated; gentler on real autopilots)."""
    sensing_radius_m: float = 1.5
    geofence_ne_m: tuple[float, float, float, float] | None = None
    """(north_min, north_max, east_min, east_max) the shield keeps the vehicle inside; None: no fence."""
    shield: bool = True
    """Collision shield between the policy and the autopilot (autonomy.safety); off = the policy alone."""
    min_obstacle_radius_m: float = 0.3
    """Detections smaller than this are not obstacles (the smallest scenario obstacle is 0.45 m;
    UAV shadows are 0.18 m)."""
    uav_exclusion_m: float = 0.4
    """Detections this close to a known UAV position (own, or a neighbour's broadcast) are that UAV."""
    assemble_timeout_s: float = 60.0
    """After take-off, hold position until every other UAV broadcasts that it is at altitude,
    or this many seconds have passed (then fly with whoever is up)."""
    heartbeat_timeout_s: float = 15.0
    takeoff_timeout_s: float = 60.0
    camera: str = "mavlink"
    """'mavlink' (frames over the autopilot link, SITL), a folder of images, or a cv2 device/file."""
    log_dir: str = ""
    signing_key: bytes | None = field(default=None, repr=False)
    """MAVLink 2 signing key for both links (autopilot and radio); None: unsigned links."""

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.setpoint not in SETPOINTS:
            raise ValueError(f"setpoint must be one of {SETPOINTS}, got {self.setpoint!r}")
        if not 0 <= self.uav_index < self.n_uavs <= 250:
            raise ValueError(f"need 0 <= uav_index < n_uavs <= 250, got {self.uav_index}, {self.n_uavs}")
        if not (self.state_rate_hz >= 0 and self.image_rate_hz > 0):
            raise ValueError(f"need state_rate_hz >= 0 (0: automatic) and image_rate_hz > 0, got "
                             f"{self.state_rate_hz}, {self.image_rate_hz}")
        g = self.geofence_ne_m
        if g is not None and (len(g) != 4 or not (g[0] < g[1] and g[2] < g[3])):
            raise ValueError(f"geofence must be n_min,n_max,e_min,e_max with min < max, got {g}")
        if (self.role == "leader") != (self.uav_index == 0):
            raise ValueError("the leader is uav_index 0 and every follower has uav_index >= 1")

    @property
    def sysid(self) -> int:
        return self.uav_index + 1


class NullHooks:
    """Logging hooks the agent calls; the entry point passes a Rerun-backed implementation."""

    def step(self, agent: "Agent", t_s: float, record: dict) -> None: ...
    def camera(self, agent: "Agent", t_s: float, image: np.ndarray) -> None: ...
    def decoded(self, agent: "Agent", t_s: float, image: np.ndarray, dets: np.ndarray) -> None: ...
    def obstacle_map(self, agent: "Agent", t_s: float, tracks: list) -> None: ...
    def event(self, agent: "Agent", t_s: float, text: str, level: str = "INFO") -> None: ...
    def close(self) -> None: ...


# ---- cameras ------------------------------------------------------------------------------------

@dataclass
class Frame:
    image_rgb: np.ndarray   # [64, 64, 3] uint8
    pose: CameraPose | None  # capture pose if the source knows it
    t_s: float | None


class MavlinkCamera:
    """Frames from DATA_TRANSMISSION_HANDSHAKE + ENCAPSULATED_DATA on the autopilot link."""

    def __init__(self, size_px: int = 64) -> None:
        self.size = size_px
        self.expect: Any = None
        self.parts: dict[int, bytes] = {}
        self.latest: Frame | None = None
        self.frames = 0
        self.dropped = 0

    def feed(self, msg) -> None:
        t = msg.get_type()
        if t == "DATA_TRANSMISSION_HANDSHAKE":
            if self.expect is not None and self.parts:
                self.dropped += 1  # the previous frame never completed
            self.expect, self.parts = msg, {}
        elif t == "ENCAPSULATED_DATA" and self.expect is not None:
            self.parts[msg.seqnr] = bytes(msg.data)
            if len(self.parts) == self.expect.packets:
                data = b"".join(self.parts[k] for k in range(self.expect.packets) if k in self.parts)[: self.expect.size]
                self.expect, self.parts = None, {}
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    self.dropped += 1
                    return
                p = read_png_pose(data)
                pose = CameraPose(p["north_m"], p["east_m"], p["down_m"], p["yaw_rad"]) if p else None
                self.latest = Frame(_to_size(img[:, :, ::-1], self.size), pose, p["t_s"] if p else None)
                self.frames += 1

    def take(self) -> Frame | None:
        f, self.latest = self.latest, None
        return f


def _to_size(rgb: np.ndarray, size: int) -> np.ndarray:
    if rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


class FolderCamera:
    """Frames from a folder of images (sorted), looping: companion-mode testing without a camera."""

    def __init__(self, folder: str, size_px: int = 64) -> None:
        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        if not self.files:
            raise AgentError(f"camera folder {folder} holds no .png/.jpg/.bmp images")
        self.size, self.k = size_px, 0

    def feed(self, msg) -> None:
        pass

    def take(self) -> Frame | None:
        img = cv2.imread(str(self.files[self.k % len(self.files)]), cv2.IMREAD_COLOR)
        self.k += 1
        return None if img is None else Frame(_to_size(img[:, :, ::-1], self.size), None, None)


class VideoCamera:
    """Frames from ``cv2.VideoCapture`` (a device index or a video file)."""

    def __init__(self, source: str, size_px: int = 64) -> None:
        self.cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self.cap.isOpened():
            raise AgentError(f"cannot open camera {source!r} with cv2.VideoCapture")
        self.size = size_px

    def feed(self, msg) -> None:
        pass

    def take(self) -> Frame | None:
        ok, img = self.cap.read()
        return Frame(_to_size(img[:, :, ::-1], self.size), None, None) if ok else None


def make_camera(spec: str):
    if spec == "mavlink":
        return MavlinkCamera()
    if Path(spec).is_dir():
        return FolderCamera(spec)
    return VideoCamera(spec)


# ---- what the agent believes ------------------------------------------------------------------

REPO_ROOT = Path(__file__).resolve().parent.parent
MAX_POSITION_M = 1.0e4
MAX_SPEED_M_S = 100.0


def resolve_model_path(path: str) -> str:
    """A model path as given if it exists (absolute, or relative to the working directory),
    else relative to the installed project (where ``models/`` ships), so the defaults work
    from any directory."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return str(p)
    q = REPO_ROOT / p
    return str(q) if q.exists() else str(p)


def _finite(*xs, bound: float) -> bool:
    return all(math.isfinite(x) and abs(x) <= bound for x in xs)


def autopilot_message_ok(msg) -> bool:
    """Whether a message from the autopilot has usable fields: the ones the agent flies on
    must be finite and bounded; anything else is dropped and counted, never raised."""
    t = msg.get_type()
    if t == "LOCAL_POSITION_NED":
        return _finite(msg.x, msg.y, msg.z, bound=MAX_POSITION_M) and _finite(msg.vx, msg.vy, msg.vz,
                                                                            bound=MAX_SPEED_M_S)
    if t == "ATTITUDE":
        return _finite(msg.yaw, msg.roll, msg.pitch, bound=100.0)
    if t == "OBSTACLE_DISTANCE":
        return _finite(msg.increment_f, msg.angle_offset, bound=360.0)
    return True


def payload_header_ok(h) -> bool:
    """The leader pose and footprint a payload carries must be finite and bounded."""
    pose = (h.pose.north_m, h.pose.east_m, h.pose.down_m, h.pose.yaw_rad)
    corners = [c for xy in h.footprint.corners_ne_m for c in xy] if hasattr(h.footprint, "corners_ne_m") else []
    return _finite(*pose, *corners, bound=MAX_POSITION_M) and -MAX_POSITION_M < h.pose.down_m < 0.0


# ---- autopilot link -----------------------------------------------------------------------------

class AutopilotLink:
    """The companion computer's MAVLink connection to its flight controller."""

    def __init__(self, conn: str, *, sysid: int, baud: int = 57600, signing_key: bytes | None = None) -> None:
        if signing_key and mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
            # mavutil starts in MAVLink 1 (which cannot be signed) and swaps its parser for a new,
            # unsigned one when the first MAVLink 2 frame arrives: pick MAVLink 2 from the start
            import os
            os.environ["MAVLINK20"] = "1"
            mavutil.set_dialect(mavutil.current_dialect)
        try:
            self.m = mavutil.mavlink_connection(conn, baud=baud, source_system=sysid,
                                                source_component=M.MAV_COMP_ID_ONBOARD_COMPUTER, autoreconnect=False)
        except Exception as e:  # pymavlink raises OSError, SerialException, ValueError...
            raise AgentError(f"cannot open autopilot connection {conn!r}: {e}") from None
        # signed both ways: we sign what we send; only frames the autopilot signed correctly count
        self.verifier = Verifier(signing_key) if signing_key else None
        if signing_key:
            sign_outgoing(self.m.mav, signing_key, LINK_AUTOPILOT)
        self.refused: dict[str, int] = {}
        self.target = sysid
        self.flavour: str | None = None
        self.armed = False
        self.custom_mode: int | None = None
        self.landed_state: int | None = None
        self.prearm_ok = False
        self.gps_ok = False
        self.pos = None
        self.vel = None
        self.yaw = 0.0
        self.t_boot_s = 0.0
        self.acks: dict[int, int] = {}
        self.proximity: Any = None
        self.texts: list[str] = []
        self.next_hb = 0.0

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def recv(self, timeout_s: float) -> list:
        """Messages from the autopilot (its component 1) within ``timeout_s``; keeps state."""
        now = time.monotonic()
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self.heartbeat()
        out = []
        end = now + timeout_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(end - time.monotonic(), 0.0))
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != self.target:
                continue
            reason = self.verifier.check(msg) if self.verifier is not None else None
            if reason is None and not autopilot_message_ok(msg):
                reason = "bad_field"
            if reason is not None:
                self.refused[reason] = self.refused.get(reason, 0) + 1
                continue
            self._track(msg)
            out.append(msg)
            if msg.get_type() == "LOCAL_POSITION_NED":
                break  # a control step is due
            if time.monotonic() >= end:
                break
        return out

    def _track(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.flavour = {M.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", M.MAV_AUTOPILOT_PX4: "px4"}.get(msg.autopilot)
            self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = msg.custom_mode
        elif t == "LOCAL_POSITION_NED":
            self.pos = np.array([msg.x, msg.y, msg.z])
            self.vel = np.array([msg.vx, msg.vy, msg.vz])
            self.t_boot_s = msg.time_boot_ms / 1000.0
        elif t == "ATTITUDE":
            self.yaw = msg.yaw
        elif t == "SYS_STATUS":
            h = msg.onboard_control_sensors_health
            self.prearm_ok = bool(h & M.MAV_SYS_STATUS_PREARM_CHECK)
            self.gps_ok = bool(h & msg.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_GPS)
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif t == "OBSTACLE_DISTANCE":
            self.proximity = msg
        elif t == "STATUSTEXT":
            self.texts.append(msg.text)

    def command(self, cmd: int, *params: float, timeout_s: float = 0.5, retries: int = 3) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries + 1):
            self.acks.pop(cmd, None)
            self.m.mav.command_long_send(self.target, 1, cmd, confirmation, *p)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                self.recv(0.05)
                if cmd in self.acks:
                    return self.acks[cmd]
        raise AgentError(f"autopilot did not acknowledge command {cmd} after {retries + 1} tries")

    def set_interval(self, msg_id: int, hz: float) -> None:
        try:
            self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, timeout_s=0.3, retries=1)
        except AgentError:
            pass  # an autopilot that ignores it keeps its default rates; we adapt to them

    def setpoint(self, mask: int, *, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        self.m.mav.set_position_target_local_ned_send(int(self.t_boot_s * 1000) & 0xFFFFFFFF, self.target, 1,
                                                      M.MAV_FRAME_LOCAL_NED, mask, *map(float, pos), *map(float, vel),
                                                      *map(float, acc), 0.0, 0.0)

    def in_offboard_mode(self) -> bool:
        if self.flavour == "ardupilot":
            return self.custom_mode == 4
        return self.custom_mode is not None and (self.custom_mode >> 16) & 0xFF == 6

    def close(self) -> None:
        self.m.close()


# ---- the agent ----------------------------------------------------------------------------------

@dataclass
class _Neighbour:
    pos: np.ndarray
    vel: np.ndarray
    t_s: float
    down_m: float = 0.0

    def pos_at(self, t_s: float, max_age_s: float = 0.5) -> np.ndarray:
        """Dead reckoning from the last state received: states come at 5-10 Hz, so the one in
        hand is up to 0.1-0.2 s old (0.1-0.4 m at the closing speeds of two UAVs). Our own
        receive time, not the sender's stamp: companion computers' clocks are not synchronised."""
        return self.pos + self.vel * min(max(t_s - self.t_s, 0.0), max_age_s)


@dataclass
class AgentStats:
    steps: int = 0
    payloads_sent: int = 0
    payloads_received: int = 0
    payloads_incomplete: int = 0
    payloads_undecodable: int = 0
    """Digital baseline: a block or the bitstream failed (the receiver has no image)."""
    symbols_erased: int = 0
    frames_captured: int = 0
    detections_rejected: int = 0
    shield_steps: int = 0
    """Control steps in which the collision shield changed the policy's acceleration."""
    fallback_steps: int = 0
    fallback_events: int = 0
    capture_to_map_ms: list = field(default_factory=list)
    step_ms: list = field(default_factory=list)
    """Wall time from a control step's telemetry to its setpoint (perception included)."""
    deadline_misses: int = 0
    """Steps whose processing took longer than the 100 ms policy period."""
    payloads_rejected: int = 0
    """Payloads not from the leader or with a non-finite / out-of-range pose or footprint."""
    state_rate_hz: float = 0.0
    """The state broadcast rate this agent used (AgentConfig.state_rate_hz or the automatic one)."""


class Agent:
    def __init__(self, cfg: AgentConfig, *, hooks: NullHooks | None = None) -> None:
        import torch
        torch.set_num_threads(1)  # per-UAV process on a shared CPU: small tensors are faster on one thread
        from comms.codec import load_codec

        from .detector import load_detector
        from .obstacle_map import ObstacleMap
        from .policy import FormationPolicy

        self.cfg = cfg
        self.hooks = hooks or NullHooks()
        self.policy = FormationPolicy.load(resolve_model_path(cfg.policy_path))
        lo, hi = self.policy.cfg.n_uavs_min, self.policy.cfg.n_uavs_max
        if not lo <= cfg.n_uavs <= hi:
            raise AgentError(f"the policy {cfg.policy_path} was trained for swarms of {lo}..{hi} UAVs, not "
                             f"{cfg.n_uavs}: choose --n-uavs in that range or another --policy")
        self.obs_cfg = self.policy.cfg.observation
        from .route import RouteConfig
        env = self.policy.manifest.get("config", {}).get("env", {})
        # the planner as the policy was trained with it (its manifest's env); one design for both
        self.planner = bool(env.get("planner", True))
        self.route_cfg = RouteConfig(**env.get("route", {}))
        self._route_cache: dict = {}
        self.use_payload = cfg.scheme in ("semantic", "digital")
        self.codec = load_codec(resolve_model_path(cfg.codec_path)) if cfg.scheme == "semantic" else None
        self.digital = None
        if cfg.scheme == "digital":
            from comms.digital_payload import DigitalImageLink  # Sionna + pillow-heif: only for this baseline
            self.digital = DigitalImageLink(cfg.digital_scheme, cfg.channel_uses)
            self.digital_rng = np.random.default_rng(cfg.sysid)
        self.detector = load_detector(resolve_model_path(cfg.detector_path)) if (self.use_payload or cfg.role == "leader") else None
        if self.codec is not None:
            self.receiver = self.codec.config.receiver_index(cfg.receiver)
        self.map = ObstacleMap()
        self.shield = ShieldConfig(enabled=cfg.shield)
        self.cam_model = CameraModel()
        self.neighbours: dict[int, _Neighbour] = {}
        self.own_ne: np.ndarray | None = None
        self.stats = AgentStats()
        self.last_payload_s: float | None = None
        self.in_fallback = True
        self.image_id = 0
        self.next_image_s = 0.0
        self.vel_cmd = np.zeros(2)
        self.stop_requested = False
        self.radio: RadioLink | None = None
        self.log_file = None
        if cfg.log_dir:
            Path(cfg.log_dir).mkdir(parents=True, exist_ok=True)
            self.log_file = open(Path(cfg.log_dir) / f"agent_{cfg.uav_index}.jsonl", "w")

    # -- small pieces ----------------------------------------------------------------------

    def _log(self, record: dict) -> None:
        if self.log_file:
            self.log_file.write(json.dumps(record) + "\n")

    def _event(self, t_s: float, text: str, level: str = "INFO") -> None:
        self._log({"t_s": round(t_s, 3), "event": text, "level": level})
        self.hooks.event(self, t_s, text, level)
        print(f"agent[{self.cfg.uav_index}] t={t_s:6.2f}s {level}: {text}", flush=True)

    def _measurement_cov(self, pose: CameraPose) -> np.ndarray:
        from .localise import measurement_cov
        c, r = self.detector.pixel_error_std
        return measurement_cov(self.cam_model, pose, centre_std_px=c, radius_std_px=r)

    def _uav_positions(self) -> np.ndarray:
        own = [] if self.own_ne is None else [self.own_ne]
        return np.array(own + [nb.pos for nb in self.neighbours.values()]).reshape(-1, 2)

    def _perceive(self, image: np.ndarray, pose: CameraPose, t_s: float, captured_s: float) -> np.ndarray:
        from .localise import localise
        dets = self.detector.detect(image)
        ne, rad, score = localise(dets, self.cam_model, pose)
        # the camera also sees the swarm below it; a reconstruction blurs those small dark
        # shapes into blobs. Drop detections smaller than any obstacle the detector was
        # trained on, and those sitting on a UAV whose position we know.
        keep = rad >= self.cfg.min_obstacle_radius_m
        uavs = self._uav_positions()
        if len(uavs) and len(ne):
            keep &= np.linalg.norm(ne[:, None] - uavs[None], axis=-1).min(1) > self.cfg.uav_exclusion_m
        self.stats.detections_rejected += int((~keep).sum())
        obs = (ne[keep], rad[keep], score[keep])
        dets = dets[keep]
        self.map.predict(t_s)
        self.map.update(obs, t_s, self._measurement_cov(pose), footprint_ne_m=footprint_corners_ne(self.cam_model, pose))
        self.stats.capture_to_map_ms.append(1000.0 * (time.monotonic() - captured_s))
        return dets

    # -- leader ----------------------------------------------------------------------------

    def leader_step(self, ap: AutopilotLink, radio: RadioLink, camera, t_s: float) -> None:
        frame = camera.take()
        if frame is None:
            return
        captured = time.monotonic()
        self.stats.frames_captured += 1
        pose = frame.pose or CameraPose(float(ap.pos[0]), float(ap.pos[1]), float(min(ap.pos[2], -0.5)), float(ap.yaw))
        self.hooks.camera(self, t_s, frame.image_rgb)
        if pose.down_m > -0.5:
            return
        dets = self._perceive(frame.image_rgb, pose, t_s, captured)
        self.hooks.decoded(self, t_s, frame.image_rgb, dets)
        if not self.use_payload or t_s + 1e-9 < self.next_image_s:
            return
        self.next_image_s = t_s + 1.0 / self.cfg.image_rate_hz
        if self.digital is not None:
            enc = self.digital.encode(frame.image_rgb, self.digital_rng)
            if enc is None:
                self._event(t_s, "frame does not fit the digital budget even at the lowest quality", "WARN")
                return
            symbols, scheme, bits, scale = complex_to_real(enc[0][None])[0], Scheme.DIGITAL, 8, 2.0
        else:
            symbols = self.codec.encode(frame.image_rgb[None])[0]
            scheme, bits, scale = Scheme.SEMANTIC, self.codec.config.bits_per_value, self.codec.config.quant_scale
        corners = footprint_corners_ne(self.cam_model, pose)
        payload = Payload.from_values(
            symbols, image_id=self.image_id & 0xFFFF, capture_time_us=int((frame.t_s or t_s) * 1e6),
            pose=LeaderPose(pose.north_m, pose.east_m, pose.down_m, pose.yaw_rad),
            footprint=Footprint(tuple(map(tuple, corners))), bits_per_symbol=bits, scale=scale, scheme=scheme)
        self.image_id += 1
        radio.send_payload(payload)
        self.stats.payloads_sent += 1

    # -- follower --------------------------------------------------------------------------

    def follower_payload(self, rp: ReceivedPayload, t_s: float) -> None:
        want = Scheme.DIGITAL if self.digital is not None else Scheme.SEMANTIC
        if not self.use_payload or rp.header.scheme != want:
            return
        if rp.source_sysid != 1 or not payload_header_ok(rp.header):
            self.stats.payloads_rejected += 1  # only the leader's, with a usable pose
            return
        captured = time.monotonic()
        self.stats.payloads_received += 1
        if not rp.complete:
            self.stats.payloads_incomplete += 1
        erased = ~np.asarray(rp.received_mask, bool)
        self.stats.symbols_erased += int(erased.sum())
        values = np.asarray(rp.values, np.float32)
        if self.digital is not None:
            # lost fragments are zeros: soft demapping gives them ~zero LLRs, i.e. erasures
            image = self.digital.decode(real_to_complex(np.where(erased, 0.0, values)[None])[0])
            if image is None:
                self.stats.payloads_undecodable += 1
                return  # no image this frame: the map only predicts
        else:
            n = self.codec.config.n_real
            if len(values) != n:
                self._event(t_s, f"payload with {len(values)} symbols, codec expects {n}: dropped", "WARN")
                return
            image = self.codec.decode(values[None], receiver=self.receiver, erasure_mask=erased[None, :n])[0]
        h = rp.header
        pose = CameraPose(h.pose.north_m, h.pose.east_m, h.pose.down_m, h.pose.yaw_rad)
        dets = self._perceive(image, pose, t_s, captured)
        self.hooks.decoded(self, t_s, image, dets)
        self.last_payload_s = t_s

    # -- control ---------------------------------------------------------------------------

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
        prox = ap.proximity
        if prox is None:
            return np.zeros((0, 2)), np.zeros(0)
        bearing, rng = ranges_from_obstacle_distance(prox.distances, increment_deg=prox.increment_f or prox.increment,
                                                     angle_offset_deg=prox.angle_offset,
                                                     max_distance_cm=prox.max_distance)
        return discs_from_ranges(ap.pos[:2], bearing, rng, sensing_radius_m=self.cfg.sensing_radius_m)

    def route_target(self, pos: np.ndarray, ob_ne: np.ndarray, ob_r: np.ndarray) -> np.ndarray:
        """The point the policy's target block takes: the mission target, or with the planner
        the route target round the obstacles this UAV knows (autonomy.route, as in training)."""
        target = np.asarray(self.cfg.target_ne_m, np.float64)
        if not self.planner or len(ob_r) == 0:
            return target
        from .route import route_targets
        g = self.cfg.geofence_ne_m or (-1e3, 1e3, -1e3, 1e3)
        # the map changes at the camera rate, the plan is re-used in between (same known discs)
        version = np.array([hash((ob_ne.tobytes(), ob_r.tobytes())) % (1 << 62)])
        return route_targets(pos[None], target[None], ob_ne[None], ob_r[None], np.ones((1, len(ob_r)), bool),
                             arena_north=(g[0], g[1]), arena_east=(g[2], g[3]), cfg=self.route_cfg,
                             groups=np.zeros(1, np.int64), cache=self._route_cache, versions=version)[0]

    def control(self, ap: AutopilotLink, t_s: float) -> dict:
        pos, vel = ap.pos[:2], ap.vel[:2]
        live = [nb for sid, nb in self.neighbours.items() if t_s - nb.t_s <= 1.0]
        nb_pos = np.array([nb.pos_at(t_s) for nb in live]).reshape(-1, 2)
        nb_vel = np.array([nb.vel for nb in live]).reshape(-1, 2)
        ob_ne, ob_r, source = self.obstacles(ap, t_s)
        route_t = self.route_target(pos, ob_ne, ob_r)
        obs = build_observation(pos, vel, nb_pos, nb_vel, np.ones(len(live), bool), route_t,
                                ob_ne, ob_r, np.ones(len(ob_r), bool), self.cfg.n_uavs, self.obs_cfg)
        form, avoid = self.policy.act_parts(obs[None])
        policy_accel = self.policy.act(obs[None])[0]
        # the shield sees what the policy saw plus the proximity sensor, which is always there
        loc_ne, loc_r = self._local_discs(ap)
        accel, acted = shield_acceleration(policy_accel, pos, vel, neighbour_ne=nb_pos, neighbour_vel_ne=nb_vel,
                                           obstacle_ne=np.concatenate((ob_ne, loc_ne)),
                                           obstacle_radius_m=np.concatenate((ob_r, loc_r)),
                                           fence_ne_m=self.cfg.geofence_ne_m, cfg=self.shield)
        self.stats.shield_steps += acted > 0
        alt_err = -self.cfg.altitude_m - ap.pos[2]
        if self.cfg.setpoint == "accel":
            ap.setpoint(ACCEL_ONLY, acc=(accel[0], accel[1], 0.0))
        else:
            dt = 0.1
            self.vel_cmd = vel + accel * dt
            sp = np.linalg.norm(self.vel_cmd)
            self.vel_cmd *= min(1.0, self.obs_cfg.max_speed_m_s / max(sp, 1e-9))
            ap.setpoint(VEL_ONLY, vel=(self.vel_cmd[0], self.vel_cmd[1], float(np.clip(alt_err, -0.5, 0.5))))
        self.stats.steps += 1
        return {"t_s": round(t_s, 3), "pos_ned_m": np.round(ap.pos, 3).tolist(), "vel_ned_m_s": np.round(ap.vel, 3).tolist(),
                "accel_cmd": np.round(accel, 3).tolist(), "policy_accel": np.round(policy_accel, 3).tolist(),
                "shield": int(acted), "formation_part": np.round(form[0], 3).tolist(),
                "avoidance_part": np.round(avoid[0], 3).tolist(), "neighbours": len(live), "obstacles": len(ob_r),
                "route_target": np.round(route_t, 2).tolist(),
                "source": source}

    # -- the mission -----------------------------------------------------------------------

    def _wait_heartbeat(self, ap: AutopilotLink) -> None:
        end = time.monotonic() + self.cfg.heartbeat_timeout_s
        while ap.flavour is None or ap.pos is None:
            if time.monotonic() > end:
                what = "no heartbeat" if ap.flavour is None and ap.custom_mode is None else "no LOCAL_POSITION_NED"
                raise AgentError(f"{what} from system {ap.target} on {self.cfg.autopilot} within "
                                 f"{self.cfg.heartbeat_timeout_s:.0f} s: check the connection string, baud and system id")
            ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt

    def _preflight(self, ap: AutopilotLink) -> None:
        end = time.monotonic() + 5.0
        while not (ap.prearm_ok and ap.gps_ok):
            if time.monotonic() > end:
                raise AgentError("autopilot is not armable (SYS_STATUS pre-arm check or GPS health missing)")
            ap.recv(0.1)

    def _take_off(self, ap: AutopilotLink) -> None:
        if ap.flavour == "ardupilot" and ap.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
            raise AgentError("autopilot refused GUIDED mode")
        if ap.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            raise AgentError("autopilot refused to arm")
        if ap.flavour == "px4":
            ap.m.mav.param_set_send(ap.target, 1, b"MIS_TAKEOFF_ALT", self.cfg.altitude_m, M.MAV_PARAM_TYPE_REAL32)
        alt = self.cfg.altitude_m if ap.flavour == "ardupilot" else math.nan
        if ap.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) != 0:
            raise AgentError("autopilot refused to take off")
        self._event(ap.t_boot_s, f"armed, taking off to {self.cfg.altitude_m:.1f} m ({ap.flavour})")
        end = time.monotonic() + self.cfg.takeoff_timeout_s
        hold = None
        streamed = 0
        while True:
            msgs = ap.recv(0.2)
            if time.monotonic() > end:
                raise AgentError(f"take-off did not reach {self.cfg.altitude_m} m in {self.cfg.takeoff_timeout_s:.0f} s")
            if self.stop_requested:
                raise KeyboardInterrupt
            if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                continue
            climbed = ap.pos[2] < -self.cfg.altitude_m + 0.2
            if not climbed:
                ap.heartbeat()  # answers the lockstep step while climbing
                continue
            if ap.flavour == "ardupilot":
                return
            hold = ap.pos.copy() if hold is None else hold
            ap.setpoint(POS_ONLY, pos=hold)  # PX4: stream before asking for OFFBOARD
            streamed += 1
            if streamed >= 12:
                if ap.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0:
                    return
                streamed = 0

    def run(self) -> int:
        cfg = self.cfg
        signal.signal(signal.SIGTERM, lambda *_: setattr(self, "stop_requested", True))
        signal.signal(signal.SIGINT, lambda *_: setattr(self, "stop_requested", True))
        ap = AutopilotLink(cfg.autopilot, sysid=cfg.sysid, baud=cfg.baud, signing_key=cfg.signing_key)
        rate = cfg.state_rate_hz or state_rate_for(cfg.n_uavs, image_rate_hz=cfg.image_rate_hz)
        # the radio's timers (state rate, heartbeats, reassembly time-outs) run on the autopilot's
        # clock: in SITL faster than real time (lockstep) a wall-clock state timer sent 2-3x the
        # states per simulated second, over the shim's radio cap (which runs on simulated time),
        # and 15 % of control steps lost a neighbour for a second; on a real autopilot the two
        # clocks run at the same rate
        radio = self.radio = RadioLink(cfg.radio_host, cfg.radio_port, sysid=cfg.sysid,
                                       config=RadioConfig(state_rate_hz=rate, n_uavs=cfg.n_uavs, leader_sysid=1),
                                       clock=lambda: ap.t_boot_s, signing_key=cfg.signing_key)
        self.stats.state_rate_hz = rate
        camera = make_camera(cfg.camera) if cfg.role == "leader" else None
        code = 0
        try:
            ap.heartbeat()
            self._wait_heartbeat(ap)
            self._event(ap.t_boot_s, f"autopilot {ap.flavour} system {ap.target} found")
            for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
                ap.set_interval(msg_id, 10.0)
            self._preflight(ap)
            self._take_off(ap)
            self._event(ap.t_boot_s, "at altitude, waiting for the swarm to assemble")
            hold = ap.pos.copy()
            assemble_until = ap.t_boot_s + cfg.assemble_timeout_s
            assembled = False
            engaged = False
            while not self.stop_requested:
                msgs = ap.recv(0.5)
                for m in msgs:
                    if camera is not None:
                        camera.feed(m)
                t = ap.t_boot_s
                own = UavState(t, tuple(map(float, ap.pos)), tuple(map(float, ap.vel)))
                self.own_ne = ap.pos[:2].copy()
                for ev in radio.poll(own_state=own):
                    if isinstance(ev, NeighbourState):
                        if ev.sysid != cfg.sysid and 1 <= ev.sysid <= cfg.n_uavs:  # known UAVs only
                            self.neighbours[ev.sysid] = _Neighbour(np.array(ev.state.pos_ned_m[:2]),
                                                                   np.array(ev.state.vel_ned_m_s[:2]), t,
                                                                   float(ev.state.pos_ned_m[2]))
                    elif isinstance(ev, ReceivedPayload) and cfg.role == "follower":
                        self.follower_payload(ev, t)
                if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                    continue
                if not assembled:
                    # every UAV takes off on its own clock: the policy starts once all are up
                    up = sum(abs(nb.down_m + cfg.altitude_m) < 0.5 and t - nb.t_s <= 1.0
                             for nb in self.neighbours.values())
                    if up >= cfg.n_uavs - 1 or t >= assemble_until:
                        assembled = True
                        self._event(t, f"swarm assembled ({up + 1} of {cfg.n_uavs} at altitude): "
                                       "flying the formation policy", "INFO" if up >= cfg.n_uavs - 1 else "WARN")
                    else:
                        ap.setpoint(POS_ONLY, pos=hold)
                        continue
                if engaged and not ap.in_offboard_mode():
                    self._event(t, f"mode changed by someone else (custom_mode {ap.custom_mode}): pilot has control, "
                                   "agent stops commanding", "WARN")
                    break
                engaged = engaged or ap.in_offboard_mode()
                t_step = time.monotonic()
                if cfg.role == "leader":
                    self.leader_step(ap, radio, camera, t)
                record = self.control(ap, t)
                step_ms = 1000.0 * (time.monotonic() - t_step)
                self.stats.step_ms.append(step_ms)
                self.stats.deadline_misses += step_ms > 100.0
                record["step_ms"] = round(step_ms, 2)
                self._log(record)
                self.hooks.step(self, t, record)
                if self.stats.steps % 10 == 0:
                    self.hooks.obstacle_map(self, t, self.map.tracks())
                    self._log({"t_s": round(t, 3), "map": [{"id": tr.id, "ne_m": np.round(tr.ne_m, 3).tolist(),
                                                           "radius_m": round(float(tr.radius_m), 3)}
                                                          for tr in self.map.tracks()]})
            if self.stop_requested and ap.armed:
                try:
                    ap.command(M.MAV_CMD_NAV_LAND, timeout_s=0.3, retries=1)
                except AgentError:
                    pass
        except AgentError as e:
            self._event(ap.t_boot_s, str(e), "ERROR")
            code = 2
        except KeyboardInterrupt:
            pass
        finally:
            summary = asdict(self.stats)
            lat = summary.pop("capture_to_map_ms")
            summary["capture_to_map_ms_median"] = float(np.median(lat)) if lat else None
            steps = summary.pop("step_ms")
            summary["step_ms_median"] = float(np.median(steps)) if steps else None
            summary["step_ms_p99"] = float(np.percentile(steps, 99)) if steps else None
            summary.update(_memory_mb())
            summary["radio"] = asdict(radio.stats)
            summary["autopilot_refused"] = dict(ap.refused)
            # MAVLink sequence gaps on the autopilot link (pymavlink counts them per source)
            summary["autopilot_link"] = {"frames_sent": ap.m.mav.total_packets_sent, "frames_received": ap.m.mav_count,
                                         "seq_lost": ap.m.mav_loss}
            self._log({"summary": summary})
            if self.log_file:
                self.log_file.close()
            radio.close()
            ap.close()
            self.hooks.close()
        return code


def _memory_mb() -> dict:
    """Peak RSS, and the current unique (private) and proportional set sizes: RSS counts the
    torch/cv2 shared libraries in full in every agent, USS only what this agent adds."""
    import resource
    out = {"max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    try:
        fields = {}
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines()[1:]:
            key, val = line.split(":", 1)
            fields[key.strip()] = int(val.split()[0])
        out["uss_mb"] = (fields.get("Private_Clean", 0) + fields.get("Private_Dirty", 0)) / 1024.0
        out["pss_mb"] = fields.get("Pss", 0) / 1024.0
    except (OSError, ValueError):
        pass  # not Linux: RSS only
    return out


# ---- entry point --------------------------------------------------------------------------------

def build_parser():
    import argparse
    d = AgentConfig()
    p = argparse.ArgumentParser(
        prog="swarm-agent", description="The autonomy process of one UAV (leader or follower). Talks MAVLink to its "
        "autopilot (the simulator, or a real ArduPilot/PX4 in companion-computer mode) and to the swarm radio.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--role", choices=ROLES, default=d.role)
    p.add_argument("--uav", type=int, default=d.uav_index, help="UAV index (0 = leader); system id = index + 1")
    p.add_argument("--n-uavs", type=int, default=d.n_uavs, help="swarm size")
    p.add_argument("--autopilot", default=d.autopilot,
                   help="pymavlink connection: udpout:HOST:PORT (SITL), udpin:0.0.0.0:14550, tcp:HOST:PORT, /dev/ttyACM0")
    p.add_argument("--baud", type=int, default=d.baud, help="serial baud rate")
    p.add_argument("--radio", default=f"{d.radio_host}:{d.radio_port}", help="swarm radio shim HOST:PORT")
    p.add_argument("--scheme", choices=SCHEMES, default=d.scheme,
                   help="semantic broadcast, digital (HEVC + LDPC + QAM baseline), or none (DecAF)")
    p.add_argument("--digital-scheme", default=d.digital_scheme, help="digital baseline: LDPC rate and QAM order")
    p.add_argument("--channel-uses", type=int, default=d.channel_uses, help="digital baseline: channel uses per image")
    p.add_argument("--target", default="%g,%g" % d.target_ne_m, help="target north,east in metres (local NED)")
    p.add_argument("--altitude", type=float, default=d.altitude_m, help="flight altitude, m")
    p.add_argument("--policy", default=d.policy_path)
    p.add_argument("--codec", default=d.codec_path)
    p.add_argument("--detector", default=d.detector_path)
    p.add_argument("--receiver", default=d.receiver, help="codec decoder to use (its channel kind)")
    p.add_argument("--image-rate", type=float, default=d.image_rate_hz, help="leader: payloads per second")
    p.add_argument("--state-rate", type=float, default=d.state_rate_hz,
                   help="state broadcasts per second (0: the highest of 10/5/2 Hz the radio budget allows for the swarm)")
    p.add_argument("--fallback", type=float, default=d.payload_fallback_s, help="s without payload before local sensing")
    p.add_argument("--setpoint", choices=SETPOINTS, default=d.setpoint)
    p.add_argument("--no-shield", action="store_true", help="fly the policy without the collision shield")
    p.add_argument("--geofence", default="", help="n_min,n_max,e_min,e_max (m): walls the shield keeps the vehicle inside")
    p.add_argument("--camera", default=d.camera, help="leader: mavlink, a folder of images, or a cv2 device/file")
    p.add_argument("--heartbeat-timeout", type=float, default=d.heartbeat_timeout_s)
    p.add_argument("--log-dir", default="", help="write agent_<uav>.jsonl here")
    p.add_argument("--rrd", default="", help="write this process's Rerun recording here")
    p.add_argument("--recording-id", default="", help="Rerun recording id shared by the run's processes")
    p.add_argument("--signing-key", default="", metavar="FILE",
                   help="MAVLink 2 signing key for the autopilot and radio links (64 hex digits or 32 bytes; "
                        "/dev/fd/N for an inherited pipe)")
    return p


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--radio wants HOST:PORT with a port in 1..65535, got {text!r}")
    return host, int(port)


def main(argv: list[str] | None = None) -> int:
    import sys
    a = build_parser().parse_args(argv)
    try:
        host, port = _host_port(a.radio)
        try:
            tn, te = (float(x) for x in a.target.split(","))
        except ValueError:
            raise ValueError(f"--target wants NORTH,EAST in metres, got {a.target!r}") from None
        if not (math.isfinite(tn) and math.isfinite(te)):
            raise ValueError(f"--target must be finite, got {a.target!r}")
        key = load_key(a.signing_key) if a.signing_key else None
        cfg = AgentConfig(role=a.role, uav_index=a.uav, n_uavs=a.n_uavs, autopilot=a.autopilot, baud=a.baud,
                          radio_host=host, radio_port=int(port), scheme=a.scheme, digital_scheme=a.digital_scheme,
                          channel_uses=a.channel_uses, target_ne_m=(tn, te),
                          altitude_m=a.altitude, policy_path=a.policy, codec_path=a.codec, detector_path=a.detector,
                          receiver=a.receiver, image_rate_hz=a.image_rate, state_rate_hz=a.state_rate,
                          payload_fallback_s=a.fallback,
                          setpoint=a.setpoint, shield=not a.no_shield, camera=a.camera,
                          geofence_ne_m=tuple(float(x) for x in a.geofence.split(",")) if a.geofence else None, heartbeat_timeout_s=a.heartbeat_timeout,
                          log_dir=a.log_dir, signing_key=key)
    except (KeyError_, ValueError) as e:
        print(f"swarm-agent: error: {e}", file=sys.stderr)
        return 2
    hooks = None
    if a.rrd:
        import uuid

        from viz.agent_hooks import RerunAgentHooks  # entry point: the only place that wires Rerun in
        from viz.rerun_log import RunLogger
        logger = RunLogger(recording_id=a.recording_id or str(uuid.uuid4()), process=f"agent{a.uav}", path=a.rrd)
        hooks = RerunAgentHooks(logger, uav=a.uav, altitude_m=a.altitude)
    from comms.weights import WeightsError
    try:
        agent = Agent(cfg, hooks=hooks)
    except AgentError as e:
        print(f"swarm-agent: error: {e}", file=sys.stderr)
        return 2
    except (WeightsError, FileNotFoundError, ValueError) as e:
        print(f"swarm-agent: error: cannot load a model: {e}", file=sys.stderr)
        return 2
    try:
        return agent.run()
    except AgentError as e:
        print(f"swarm-agent: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
