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
from comms.radio.payload import Footprint, LeaderPose, Payload, Scheme
from comms.radio.client import NeighbourState, RadioConfig, RadioLink, UavState, state_rate_for
from comms.radio.reassembly import ReceivedPayload
from comms.radio.signing import LINK_AUTOPILOT, KeyError_, Verifier, load_key, sign_outgoing
from sitl.camera import CameraModel, CameraPose, footprint_corners_ne, read_png_pose

from ..policy.observation import build_observation
from .safety import ShieldConfig, shield_acceleration
from .sensing import discs_from_ranges, ranges_from_obstacle_distance

__all__ = ["AgentConfig", "AgentError", "AutopilotLink", "MavlinkCamera", "FolderCamera", "VideoCamera",
           "Agent", "NullHooks"]

ACCEL_ONLY = 0x0C3F
ACCEL_XY_POS_Z = 0x0D3B
VEL_XY_POS_Z = 0x0DE3
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
"""North/east acceleration + altitude as a position: PX4 takes each axis on its own (ArduPilot
would read a used z as a position setpoint in all three axes, so it gets ACCEL_ONLY)."""
POLICY_DT_S = 0.1
ALT_KP, ALT_KD, ALT_ACCEL_MAX = 1.0, 1.6, 1.5
"""Altitude loop of the acceleration setpoints: az = KP * z error - KD * vz (m/s^2), clipped."""
ALT_KV = 1.0
"""Altitude loop of the velocity setpoints: vz = KV * z error (1/s), clipped to 0.5 m/s."""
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
    """Digital baseline configuration (comms.codec.digital.DIGITAL_SCHEMES)."""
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
    budget within 90 % of the radio (comms.radio.client.state_rate_for: 10 Hz up to 8 UAVs, 5 Hz up to 16)."""
    payload_fallback_s: float = 3.0
    """No payload for this long: fall back to local sensing (DecAF), until payloads return."""
    setpoint: str = "accel"
    """'accel' (the policy's own action; SITL default) or 'velocity' (integrated; gentler on real autopilots)."""
    sensing_radius_m: float = 1.5
    geofence_ne_m: tuple[float, float, float, float] | None = None
    """(north_min, north_max, east_min, east_max) the shield keeps the vehicle inside; None: no fence."""
    shield: bool = True
    """Collision shield between the policy and the autopilot (autonomy.flight.safety); off = the policy alone."""
    min_obstacle_radius_m: float = 0.3
    """Detections smaller than this are not obstacles (the smallest scenario obstacle is 0.45 m;
    UAV shadows are 0.18 m)."""
    uav_exclusion_m: float = 0.4
    """Detections this close to a known UAV position (own, or a neighbour's broadcast) are that UAV."""
    assemble_timeout_s: float = 60.0
    """After take-off, hold position until every other UAV broadcasts that it is at altitude,
    or this many seconds have passed (then fly with whoever is up)."""
    heartbeat_timeout_s: float = 15.0
    """Wall s to wait for the autopilot's first heartbeat."""
    ready_timeout_s: float = 180.0
    """Wall s to wait for the estimator (LOCAL_POSITION_NED) and the pre-arm checks after the
    heartbeat: ArduCopter's EKF uses GPS ~40 s after boot in SITL, longer on hardware."""
    takeoff_timeout_s: float = 60.0
    camera: str = "mavlink"
    """'mavlink' (frames over the autopilot link, SITL), a folder of images, or a cv2 device/file."""
    log_dir: str = ""
    log_observation: bool = False
    """Also log each step's policy observation vector (for debugging a policy in flight)."""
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
        if not (self.heartbeat_timeout_s > 0 and self.ready_timeout_s > 0 and self.takeoff_timeout_s > 0):
            raise ValueError("heartbeat, ready and take-off timeouts must be > 0 s")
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
    def camera(self, agent: "Agent", t_s: float, image: np.ndarray, pose: CameraPose | None = None) -> None: ...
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

REPO_ROOT = Path(__file__).resolve().parents[2]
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

# What the agent needs from a stock autopilot, and at what rate (Hz). ArduPilot streams none
# of it on a port whose stream rates are 0, so it is asked for before anything waits for it.
WANTED_STREAMS = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
# REQUEST_DATA_STREAM fallback (autopilots without SET_MESSAGE_INTERVAL): stream id, Hz
_LEGACY_STREAM = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (M.MAV_DATA_STREAM_POSITION, 10),
    M.MAVLINK_MSG_ID_ATTITUDE: (M.MAV_DATA_STREAM_EXTRA1, 10),
    M.MAVLINK_MSG_ID_SYS_STATUS: (M.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (M.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
    M.MAVLINK_MSG_ID_HOME_POSITION: (M.MAV_DATA_STREAM_EXTRA3, 2),
}
REQUEST_EVERY_S = 2.0
"""Re-request a wanted message not heard for this long (autopilot busy, rebooted, or a lost request)."""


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
        self.streams_on = False
        self.heard_s: dict[int, float] = {}     # message id -> wall time last heard
        self.asked: dict[int, int] = {}          # message id -> how many times requested
        self.next_ask_s = 0.0
        self.home_seen = False
        self.home_z: float | None = None

    def request_streams(self) -> None:
        """Ask for every wanted message now and keep asking (from :meth:`recv`) for any that
        does not arrive: SET_MESSAGE_INTERVAL, then also REQUEST_DATA_STREAM from the second
        round on. Fire-and-forget: an autopilot that refuses still gets the legacy request."""
        self.streams_on = True
        self.next_ask_s = 0.0
        self._ask()

    def missing_streams(self, max_age_s: float = 3.0) -> list[int]:
        now = time.monotonic()
        return [i for i in WANTED_STREAMS if now - self.heard_s.get(i, -1e9) > max_age_s]

    def _ask(self) -> None:
        now = time.monotonic()
        if not self.streams_on or now < self.next_ask_s:
            return
        self.next_ask_s = now + REQUEST_EVERY_S
        legacy = set()
        for msg_id in self.missing_streams(REQUEST_EVERY_S + 1.0):
            self.m.mav.command_long_send(self.target, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                         1e6 / WANTED_STREAMS[msg_id], 0, 0, 0, 0, 0)
            if self.asked.get(msg_id, 0) >= 1:
                legacy.add(_LEGACY_STREAM[msg_id])
            self.asked[msg_id] = self.asked.get(msg_id, 0) + 1
        for stream_id, hz in sorted(legacy):
            self.m.mav.request_data_stream_send(self.target, 1, stream_id, hz, 1)

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def recv(self, timeout_s: float) -> list:
        """Messages from the autopilot (its component 1) within ``timeout_s``; keeps state."""
        now = time.monotonic()
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self.heartbeat()
        self._ask()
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
                # a control step is due, on the newest state: what queued up behind this one
                # (the agent fell behind: a loaded CPU, an autopilot faster than real time) is
                # read now, or every later step would act on stale positions (seen diverge in
                # altitude against ArduCopter SITL at --speedup 5 on a loaded machine)
                while (more := self.m.recv_match(blocking=False)) is not None:
                    if more.get_type() != "BAD_DATA" and more.get_srcSystem() == self.target:
                        self._track(more)
                        out.append(more)
                break
            if time.monotonic() >= end:
                break
        return out

    def _track(self, msg) -> None:
        t = msg.get_type()
        self.heard_s[msg.get_msgId()] = time.monotonic()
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
        elif t == "HOME_POSITION":
            self.home_seen = True
            self.home_z = float(msg.z)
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

    @property
    def airborne(self) -> bool:
        """Armed and in the air: EXTENDED_SYS_STATE's landed state, else 1 m above the origin."""
        if not self.armed:
            return False
        if self.landed_state not in (None, M.MAV_LANDED_STATE_UNDEFINED):
            return self.landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF,
                                         M.MAV_LANDED_STATE_LANDING)
        return self.pos is not None and self.pos[2] < -1.0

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
    sent_s: float | None = None
    """When the sender sampled this state, on our clock (:class:`_SenderClock`); None: unknown."""

    def pos_at(self, t_s: float, max_age_s: float = 1.0) -> np.ndarray:
        """Dead reckoning from the time the state was sampled. Its age is the time since it
        arrived plus the time it spent on the air: states come at 5-10 Hz through a shared
        57.6 kbit/s radio that the leader's payload keeps busy, and queueing held them there
        0.3-0.4 s in an N = 8 flight (0.35 m of error at 1 m/s, from a receive-time-only
        reckoning that made the swarm compress into contacts)."""
        since = self.t_s if self.sent_s is None else min(self.sent_s, self.t_s)
        return self.pos + self.vel * min(max(t_s - since, 0.0), max_age_s)


class _SenderClock:
    """A neighbour's state stamps (its autopilot's time since boot) mapped onto our clock.

    Companion computers' clocks are not synchronised, so the offset is estimated: the
    smallest (receive time - stamp) seen is the clock offset plus the fastest delivery, and
    every state's time on the air beyond that fastest one is then known. The minimum is
    kept over two windows of ``window_s`` (so a drifting clock is followed) and restarts when
    the stamps go backwards (the sender rebooted)."""

    def __init__(self, window_s: float = 30.0) -> None:
        self.window_s = window_s
        self.last_stamp: float | None = None
        self.cur: float = math.inf
        self.prev: float = math.inf
        self.window_start: float | None = None

    def sent_at(self, stamp_s: float, received_s: float) -> float:
        if self.last_stamp is not None and stamp_s < self.last_stamp - 1.0:
            self.cur = self.prev = math.inf  # a reboot: the old offset means nothing
            self.window_start = None
        self.last_stamp = stamp_s
        if self.window_start is None or received_s - self.window_start > self.window_s:
            self.prev, self.cur, self.window_start = self.cur, math.inf, received_s
        self.cur = min(self.cur, received_s - stamp_s)
        return stamp_s + min(self.cur, self.prev)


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
        from comms.codec.semantic import load_codec

        from ..perception.detector import load_detector
        from ..perception.obstacle_map import ObstacleMap
        from ..policy.model import FormationPolicy

        self.cfg = cfg
        self.hooks = hooks or NullHooks()
        self.policy = FormationPolicy.load(resolve_model_path(cfg.policy_path))
        lo, hi = self.policy.cfg.n_uavs_min, self.policy.cfg.n_uavs_max
        if not lo <= cfg.n_uavs <= hi:
            raise AgentError(f"the policy {cfg.policy_path} was trained for swarms of {lo}..{hi} UAVs, not "
                             f"{cfg.n_uavs}: choose --n-uavs in that range or another --policy")
        self.obs_cfg = self.policy.cfg.observation
        from ..policy.route import RouteConfig
        env = self.policy.manifest.get("config", {}).get("env", {})
        # the planner as the policy was trained with it (its manifest's env); one design for both
        from ..policy.formation_env import EnvConfig
        self.planner = bool(env.get("planner", True))
        self.route_cfg = RouteConfig(**env.get("route", {}))
        self.route_reference = env.get("route_reference", EnvConfig.route_reference)
        self._route_cache: dict = {}
        self.use_payload = cfg.scheme in ("semantic", "digital")
        self.codec = load_codec(resolve_model_path(cfg.codec_path)) if cfg.scheme == "semantic" else None
        self.digital = None
        if cfg.scheme == "digital":
            from comms.codec.digital_payload import DigitalImageLink  # Sionna + pillow-heif: only for this baseline
            self.digital = DigitalImageLink(cfg.digital_scheme, cfg.channel_uses)
            self.digital_rng = np.random.default_rng(cfg.sysid)
        self.detector = load_detector(resolve_model_path(cfg.detector_path)) if (self.use_payload or cfg.role == "leader") else None
        if self.codec is not None:
            self.receiver = self.codec.config.receiver_index(cfg.receiver)
        self.map = ObstacleMap()
        self.shield = ShieldConfig(enabled=cfg.shield)
        self.cam_model = CameraModel()
        self.neighbours: dict[int, _Neighbour] = {}
        self._sender_clocks: dict[int, _SenderClock] = {}
        self.own_ne: np.ndarray | None = None
        self.stats = AgentStats()
        self.last_payload_s: float | None = None
        self.in_fallback = True
        self.image_id = 0
        self.next_image_s = 0.0
        self.vel_cmd = np.zeros(2)
        self.stop_requested = False
        self.ground_z = 0.0
        """Local z of the ground (the take-off point; on a take-over, home's z when known)."""
        self.in_control = False
        """True once this agent armed the vehicle or took it over: it must not leave it flying."""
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
        from ..perception.localise import measurement_cov
        c, r = self.detector.pixel_error_std
        return measurement_cov(self.cam_model, pose, centre_std_px=c, radius_std_px=r)

    def _uav_positions(self) -> np.ndarray:
        own = [] if self.own_ne is None else [self.own_ne]
        return np.array(own + [nb.pos for nb in self.neighbours.values()]).reshape(-1, 2)

    def _perceive(self, image: np.ndarray, pose: CameraPose, t_s: float, captured_s: float) -> np.ndarray:
        from ..perception.localise import localise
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
        pose = frame.pose or CameraPose(float(ap.pos[0]), float(ap.pos[1]), float(ap.pos[2]), float(ap.yaw))
        self.hooks.camera(self, t_s, frame.image_rgb, pose)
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
        dets = self._perceive(image, pose, self._map_time(h.capture_time_us * 1e-6, t_s), captured)
        self.hooks.decoded(self, t_s, image, dets)
        self.last_payload_s = t_s

    def _map_time(self, capture_s: float, t_s: float) -> float:
        """The time a payload's obstacles are put in the map at: the capture time in its header
        where it reads on our clock (SITL, or clocks synchronised by GPS: it lies within the
        fallback window before now), else the receive time; never before the map's own time."""
        t = capture_s if t_s - self.cfg.payload_fallback_s <= capture_s <= t_s else t_s
        mt = self.map.time_s
        return t if mt is None else max(t, mt)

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
        return discs_from_ranges(ap.pos[:2], bearing, rng, sensing_radius_m=self.cfg.sensing_radius_m,
                                 max_range_m=prox.max_distance / 100.0)

    def _act(self, obs: np.ndarray):
        """One actor pass: the formation and avoidance parts, the acceleration action, and (for a
        'velocity' policy) the desired velocity it stands for."""
        import torch
        actor = self.policy.actor
        with torch.no_grad():
            o = self.policy.check(obs[None])
            f, a = actor.parts(o)
            u = f + a
            accel = actor.to_accel(u, o).numpy().astype(np.float64)[0]
        cfg = self.policy.cfg
        scale = cfg.max_accel_m_s2 if cfg.action == "accel" else cfg.observation.max_speed_m_s
        v_des = None
        if cfg.action == "velocity":
            v_des = u.numpy().astype(np.float64)[0] * cfg.observation.max_speed_m_s
            n = np.linalg.norm(v_des)
            v_des *= min(1.0, cfg.observation.max_speed_m_s / max(n, 1e-9))
        return f.numpy().astype(np.float64) * scale, a.numpy().astype(np.float64) * scale, accel, v_des

    def _velocity_command(self, vel: np.ndarray, accel: np.ndarray, v_des, shielded: bool) -> np.ndarray:
        """The velocity setpoint: the policy's own desired velocity (a 'velocity' policy), or the
        velocity the shield's acceleration leads to through the airframe's velocity loop; an
        'accel' policy integrates its accelerations on the command, not on the measured velocity
        (measured + a*dt brakes weakly behind a lagging velocity loop: 18 m became 22.8 m on PX4)."""
        vmax = self.obs_cfg.max_speed_m_s
        actor = self.policy.actor
        if self.policy.cfg.action == "velocity":
            if v_des is not None and not shielded:
                cmd = v_des
            else:  # invert the action model: a = (v_cmd - v) * gain + drag * v
                cmd = vel + (accel - float(actor.drag) * vel) / float(actor.loop_gain)
        else:
            base = self.vel_cmd if self.stats.steps else vel
            cmd = np.clip(base + accel * POLICY_DT_S, vel - 1.0, vel + 1.0)  # never far from what it flies
        n = np.linalg.norm(cmd)
        return cmd * min(1.0, vmax / max(n, 1e-9))

    def route_target(self, pos: np.ndarray, ob_ne: np.ndarray, ob_r: np.ndarray,
                     nb_pos: np.ndarray | None = None) -> np.ndarray:
        """The point the policy's target block takes: the mission target, or with the planner
        the route target round the obstacles this UAV knows (autonomy.policy.route, as in training):
        with ``route_reference`` 'centroid' on the swarm's path, from the centroid of this UAV
        and the neighbours ``nb_pos`` it hears."""
        target = np.asarray(self.cfg.target_ne_m, np.float64)
        if not self.planner or len(ob_r) == 0:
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
        route_t = self.route_target(pos, ob_ne, ob_r, nb_pos)  # planned on the broadcast map (or local discs)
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
        form, avoid, policy_accel, v_des = self._act(obs)
        # the shield sees what the policy saw plus the proximity sensor, which is always there
        loc_ne, loc_r = self._local_discs(ap)
        accel, acted = shield_acceleration(policy_accel, pos, vel, neighbour_ne=nb_pos, neighbour_vel_ne=nb_vel,
                                           obstacle_ne=np.concatenate((ob_ne, loc_ne)),
                                           obstacle_radius_m=np.concatenate((ob_r, loc_r)),
                                           fence_ne_m=self.cfg.geofence_ne_m, cfg=self.shield)
        self.stats.shield_steps += acted > 0
        z_target = self.ground_z - self.cfg.altitude_m  # local NED: the estimator's origin need not be the ground
        z_err = z_target - float(ap.pos[2])  # > 0 means too high
        if self.cfg.setpoint == "accel":
            # an acceleration-only setpoint leaves nothing holding altitude on PX4 (it crept
            # 1 m in a minute there): the vertical component is our own altitude loop
            if ap.flavour == "px4":
                ap.setpoint(ACCEL_XY_POS_Z, pos=(0.0, 0.0, z_target), acc=(accel[0], accel[1], 0.0))
            else:  # ArduPilot integrates the acceleration into its targets: az closes our loop
                az = float(np.clip(ALT_KP * z_err - ALT_KD * float(ap.vel[2]), -ALT_ACCEL_MAX, ALT_ACCEL_MAX))
                ap.setpoint(ACCEL_ONLY, acc=(accel[0], accel[1], az))
        else:
            self.vel_cmd = self._velocity_command(vel, accel, v_des, acted > 0)
            if ap.flavour == "px4":  # PX4 holds the altitude itself from a z position
                ap.setpoint(VEL_XY_POS_Z, pos=(0.0, 0.0, z_target), vel=(self.vel_cmd[0], self.vel_cmd[1], 0.0))
            else:
                ap.setpoint(VEL_ONLY, vel=(self.vel_cmd[0], self.vel_cmd[1], float(np.clip(ALT_KV * z_err, -0.5, 0.5))))
        self.stats.steps += 1
        return {"t_s": round(t_s, 3), "pos_ned_m": np.round(ap.pos, 3).tolist(), "vel_ned_m_s": np.round(ap.vel, 3).tolist(),
                "accel_cmd": np.round(accel, 3).tolist(), "policy_accel": np.round(policy_accel, 3).tolist(),
                "shield": int(acted), "formation_part": np.round(form[0], 3).tolist(),
                "avoidance_part": np.round(avoid[0], 3).tolist(), "neighbours": len(live), "obstacles": len(ob_r),
                "route_target": np.round(route_t, 2).tolist(),
                "source": source, **({"obs": np.round(obs, 3).tolist()} if self.cfg.log_observation else {})}

    # -- the mission -----------------------------------------------------------------------

    def _wait_heartbeat(self, ap: AutopilotLink) -> None:
        end = time.monotonic() + self.cfg.heartbeat_timeout_s
        while ap.flavour is None:
            if time.monotonic() > end:
                raise AgentError(f"no heartbeat from system {ap.target} on {self.cfg.autopilot} within "
                                 f"{self.cfg.heartbeat_timeout_s:.0f} s: check the connection string, baud and system id")
            ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt

    def _waiting_for(self, ap: AutopilotLink, *, prearm: bool) -> list[str]:
        what = []
        if ap.pos is None:
            what.append("LOCAL_POSITION_NED (the estimator has no position yet, or the autopilot ignores the "
                        "stream requests: set its stream rates, e.g. MAVn_POSITION / SRn_POSITION)")
        if ap.missing_streams(1e9).count(M.MAVLINK_MSG_ID_SYS_STATUS):
            what.append("SYS_STATUS")
        elif prearm and not ap.gps_ok:
            what.append("GPS health in SYS_STATUS")
        elif prearm and not ap.prearm_ok:
            what.append("the pre-arm checks (SYS_STATUS pre-arm bit)")
        return what

    def _wait_ready(self, ap: AutopilotLink) -> None:
        """Position estimate, health and (unless armed already) the pre-arm checks, with a
        generous timeout and a progress line every 10 s saying what is still awaited."""
        t0 = time.monotonic()
        end, next_note = t0 + self.cfg.ready_timeout_s, t0 + 10.0
        while True:
            msgs = ap.recv(0.2)
            if self.stop_requested:
                raise KeyboardInterrupt
            waiting = self._waiting_for(ap, prearm=not ap.armed)
            if not waiting:
                # EXTENDED_SYS_STATE (landed state) is wanted but optional: give it a moment
                if ap.landed_state is not None or time.monotonic() - t0 > 3.0:
                    return
            now = time.monotonic()
            if now > end:
                raise AgentError(f"autopilot not ready within {self.cfg.ready_timeout_s:.0f} s: waiting for "
                                 + "; ".join(waiting or ["EXTENDED_SYS_STATE"]) + " (--ready-timeout sets the wait)")
            if now >= next_note and waiting:
                next_note = now + 10.0
                self._event(ap.t_boot_s, f"waiting for {'; '.join(waiting)} ({now - t0:.0f} s)")
            if msgs:
                ap.heartbeat()  # in lockstep SITL, answers the step so that simulated time moves on

    def _climbing(self, ap: AutopilotLink, z0: float) -> bool:
        return ap.landed_state in (M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_IN_AIR) or (
            ap.pos is not None and ap.pos[2] < z0 - 0.3)

    def _take_off(self, ap: AutopilotLink) -> None:
        if ap.flavour == "ardupilot" and ap.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
            raise AgentError("autopilot refused GUIDED mode")
        if ap.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            raise AgentError("autopilot refused to arm: " + (ap.texts[-1] if ap.texts else "no reason given"))
        self.in_control = True  # from here on, a stop or an error lands the vehicle
        if ap.flavour == "px4":
            ap.m.mav.param_set_send(ap.target, 1, b"MIS_TAKEOFF_ALT", self.cfg.altitude_m, M.MAV_PARAM_TYPE_REAL32)
        alt = self.cfg.altitude_m if ap.flavour == "ardupilot" else math.nan
        z0 = float(ap.pos[2])
        self.ground_z = z0  # altitudes are above the take-off point (PX4's local origin sits off the ground)
        # NaN latitude/longitude: "here" (PX4 reads 0, 0 as a take-off towards latitude 0,
        # longitude 0); NaN yaw: keep the heading
        nan = math.nan
        res = ap.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, alt)
        if res != 0:
            ap.recv(0.5)
            if not self._climbing(ap, z0):  # a retry refused because the first one is climbing is fine
                raise AgentError(f"autopilot refused to take off (result {res})")
        self._event(ap.t_boot_s, f"armed, taking off to {self.cfg.altitude_m:.1f} m ({ap.flavour})")
        end = time.monotonic() + self.cfg.takeoff_timeout_s
        while True:
            msgs = ap.recv(0.2)
            if time.monotonic() > end:
                raise AgentError(f"take-off did not reach {self.cfg.altitude_m} m in {self.cfg.takeoff_timeout_s:.0f} s"
                                 + (f" (last autopilot text: {ap.texts[-1]!r})" if ap.texts else ""))
            if self.stop_requested:
                raise KeyboardInterrupt
            if not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                continue
            if ap.pos[2] < self.ground_z - self.cfg.altitude_m + 0.2:
                break
            # PX4 ends its take-off in AUTO LOITER at MIS_TAKEOFF_ALT above home, which may sit
            # a few decimetres off our take-off point: done when it says so and is near
            if (ap.flavour == "px4" and ap.custom_mode == PX4_AUTO_LOITER and ap.landed_state == M.MAV_LANDED_STATE_IN_AIR
                    and ap.pos[2] < self.ground_z - self.cfg.altitude_m + 0.8):
                break
            ap.heartbeat()  # answers the lockstep step while climbing
        self._engage(ap)

    def _engage(self, ap: AutopilotLink) -> None:
        """Into the mode that takes our setpoints: GUIDED (ArduPilot), OFFBOARD (PX4). PX4 makes
        OFFBOARD available once it holds a setpoint younger than COM_OF_LOSS_T: send a hold
        setpoint, ask, and keep streaming while it refuses."""
        hold = ap.pos.copy()
        if ap.flavour == "ardupilot":
            if not ap.in_offboard_mode() and ap.command(M.MAV_CMD_DO_SET_MODE, 1, 4) != 0:
                raise AgentError("autopilot refused GUIDED mode")
            return
        end = time.monotonic() + 10.0
        while not ap.in_offboard_mode():
            ap.setpoint(POS_ONLY, pos=hold)
            if ap.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0:
                return
            if time.monotonic() > end:
                raise AgentError("autopilot refused OFFBOARD for 10 s with setpoints streaming")
            if self.stop_requested:
                raise KeyboardInterrupt
            ap.recv(0.1)

    def _take_over(self, ap: AutopilotLink) -> None:
        """An agent (re)started while the vehicle flies: take it over in GUIDED/OFFBOARD without a
        take-off; in any other mode the pilot has it, and we leave it alone."""
        if not ap.airborne:
            raise AgentError("the vehicle is armed on the ground by someone else: not taking it over "
                             "(disarm it, or let its pilot fly)")
        if not ap.in_offboard_mode():
            raise AgentError(f"the vehicle is flying in custom_mode {ap.custom_mode}, not GUIDED/OFFBOARD: a pilot "
                             "or a failsafe (PX4: offboard loss) has it; not taking over")
        self.in_control = True
        self.ground_z = ap.home_z if ap.home_z is not None else 0.0
        self._event(ap.t_boot_s, f"vehicle already airborne at {-ap.pos[2]:.1f} m in GUIDED/OFFBOARD: taking over "
                                 "without a take-off")
        ap.setpoint(POS_ONLY, pos=ap.pos.copy())  # hold where it is until the policy runs
        self._engage(ap)

    def _land(self, ap: AutopilotLink) -> None:
        self._event(ap.t_boot_s, "commanding LAND")
        try:
            res = ap.command(M.MAV_CMD_NAV_LAND, timeout_s=0.5, retries=3)
            if res != 0:
                self._event(ap.t_boot_s, f"LAND refused (result {res})", "WARN")
        except AgentError as e:
            self._event(ap.t_boot_s, f"LAND not acknowledged: {e}", "ERROR")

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
            ap.request_streams()  # before waiting for any of it: a stock ArduPilot streams nothing unasked
            self._wait_heartbeat(ap)
            self._event(ap.t_boot_s, f"autopilot {ap.flavour} system {ap.target} found")
            self._wait_ready(ap)
            if ap.armed:
                self._take_over(ap)
            else:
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
                            clock = self._sender_clocks.setdefault(ev.sysid, _SenderClock())
                            self.neighbours[ev.sysid] = _Neighbour(np.array(ev.state.pos_ned_m[:2]),
                                                                   np.array(ev.state.vel_ned_m_s[:2]), t,
                                                                   float(ev.state.pos_ned_m[2]),
                                                                   clock.sent_at(ev.state.time_s, t))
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
        except AgentError as e:
            self._event(ap.t_boot_s, str(e), "ERROR")
            code = 2
        except KeyboardInterrupt:
            pass
        except Exception:
            if self.in_control:  # a bug must not leave the vehicle flying either
                self._land(ap)
            raise
        try:
            # every phase after arming (or a take-over): a stop or an error lands the vehicle;
            # a pilot's take-over (the loop's break) leaves it to the pilot
            if self.in_control and (self.stop_requested or code != 0):
                self._land(ap)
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
    p.add_argument("--heartbeat-timeout", type=float, default=d.heartbeat_timeout_s,
                   help="wall s to wait for the autopilot's first heartbeat")
    p.add_argument("--ready-timeout", type=float, default=d.ready_timeout_s,
                   help="wall s to wait for the position estimate and the pre-arm checks after it")
    p.add_argument("--assemble-timeout", type=float, default=d.assemble_timeout_s,
                   help="s at altitude to wait for the rest of the swarm before flying with whoever is up")
    p.add_argument("--takeoff-timeout", type=float, default=d.takeoff_timeout_s, help="wall s to reach altitude")
    p.add_argument("--log-dir", default="", help="write agent_<uav>.jsonl here")
    p.add_argument("--log-obs", action="store_true", help="also log each step's policy observation vector")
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
                          setpoint=a.setpoint, shield=not a.no_shield, camera=a.camera, log_observation=a.log_obs,
                          geofence_ne_m=tuple(float(x) for x in a.geofence.split(",")) if a.geofence else None, heartbeat_timeout_s=a.heartbeat_timeout,
                          ready_timeout_s=a.ready_timeout, assemble_timeout_s=a.assemble_timeout, takeoff_timeout_s=a.takeoff_timeout,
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
    from comms.codec.weights import WeightsError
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
