"""The agent's configuration, its error type, the logging hooks it calls, and where models live.

Shared by every part of ``autonomy.flight``'s agent: the setpoint type masks and altitude loop
gains, the roles, schemes and setpoint kinds, :class:`AgentConfig` (what ``swarm-agent``'s
flags fill in) and :class:`AgentError` (a condition the agent cannot fly with).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from tyro.conf import arg

from comms.dataclass_config import text_flag
from comms.radio.signing import Keyring, as_keyring, load_keyring
from sitl.camera import CameraPose

from ..policy.map_source import FALLBACK_S

__all__ = ["AgentConfig", "AgentError", "NullHooks", "resolve_model_path", "ROLES", "SCHEMES", "SETPOINTS"]

ACCEL_ONLY = 0x0C3F
ACCEL_XY_POS_Z = 0x0D3B
VEL_XY_POS_Z = 0x0DE3
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
"""North/east acceleration + altitude as a position: PX4 takes each axis on its own (ArduPilot
would read a used z as a position setpoint in all three axes, so it gets ACCEL_ONLY)."""
POLICY_DT_S = 0.1
ALT_KP, ALT_KD, ALT_ACCEL_MAX = 1.0, 1.6, 1.5
"""Altitude loop of the acceleration setpoints: az = KP * z error - KD * vz (m/s^2), clipped."""
ARDUPILOT_ACTUATOR_LAG_S = 0.25
"""Real ArduCopter over our physics with sitl/params/companion_accel.parm: its velocity follows the
acceleration setpoints best 0.25-0.3 s behind them (flown, N = 4 sparse; docs/firmware.md)."""
ALT_KV = 1.0
"""Altitude loop of the velocity setpoints: vz = KV * z error (1/s), clipped to 0.5 m/s."""
VEL_ONLY = 0x0DC7
POS_ONLY = 0x0DF8
ROLES = ("leader", "follower")
SCHEMES = ("semantic", "digital", "none")
SETPOINTS = ("accel", "velocity")


class AgentError(RuntimeError):
    """A condition the agent cannot fly with; the message says what to check."""


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--radio wants HOST:PORT with a port in 1..65535, got {text!r}")
    return host, int(port)


def _numbers(text: str, n: int, flag: str, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{flag} wants {what} (finite numbers), got {text!r}")
    return v


def _key_file(path: str) -> Keyring | None:
    return load_keyring(path) if path else None


_RADIO = text_flag(_host_port, lambda v: "%s:%d" % v, "HOST:PORT")
_ORIGIN = text_flag(lambda t: _numbers(t, 2, "--local-origin", "NORTH,EAST in metres"), lambda v: "%g,%g" % v, "N,E")
_TARGET = text_flag(lambda t: _numbers(t, 2, "--target", "NORTH,EAST in metres"), lambda v: "%g,%g" % v, "N,E")
_FENCE = text_flag(lambda t: _numbers(t, 4, "--geofence", "n_min,n_max,e_min,e_max in metres") if t else None,
                   lambda v: "" if v is None else ",".join("%g" % x for x in v), "N0,N1,E0,E1")
_KEY = text_flag(_key_file, lambda v: "", "FILE")


@dataclass(frozen=True)
class AgentConfig:
    """One UAV: its identity and links, its models, its mission and its safety."""

    role: Literal[ROLES] = "follower"
    """The leader (UAV 0, flies the camera) or a follower."""
    uav_index: Annotated[int, arg(name="uav")] = 1
    """UAV index (0 = leader); the MAVLink system id is index + 1."""
    n_uavs: int = 4
    """Swarm size."""
    autopilot: str = "udpout:127.0.0.1:15760"
    """pymavlink connection: udpout:HOST:PORT (SITL), udpin:0.0.0.0:14550, tcp:HOST:PORT, /dev/ttyACM0."""
    baud: int = 57600
    """Serial baud rate."""
    sensors: str = ""
    """pymavlink connection to the world's sensors (camera frames, proximity) when the autopilot is
    real firmware (swarm-launch --firmware: sitl.world_sensors); empty: they come over the
    autopilot link (sitl), or from --camera."""
    local_origin_ne_m: Annotated[tuple[float, float], arg(name="local-origin"), _ORIGIN] = (0.0, 0.0)
    """Where the autopilot's local NED origin lies in the swarm's frame (a real firmware's EKF
    origin is its own home): its positions are shifted by it, position setpoints shifted back."""
    autopilot_signing: bool = True
    """Sign the autopilot link (with a key given); --no-autopilot-signing for a firmware that was
    not given the key (stock ArduCopter SITL), the radio and the sensor link stay signed."""
    radio: Annotated[tuple[str, int], _RADIO] = ("127.0.0.1", 14600)
    """The swarm radio shim, HOST:PORT."""
    scheme: Literal[SCHEMES] = "semantic"
    """'semantic' (leader broadcasts its encoded camera), 'digital' (HEVC + 5G LDPC + QAM
    baseline in the same channel uses), or 'none' (DecAF: local sensing only)."""
    digital_scheme: str = "ldpc23_16qam"
    """Digital baseline: LDPC rate and QAM order (comms.codec.digital.DIGITAL_SCHEMES)."""
    channel_uses: int = 512
    """Digital baseline: complex channel uses per image (the semantic codec's budget)."""
    target_ne_m: Annotated[tuple[float, float], arg(name="target"), _TARGET] = (18.0, 0.0)
    """Target north,east in metres (local NED)."""
    altitude_m: Annotated[float, arg(name="altitude")] = 5.0
    """Flight altitude, m."""
    policy_path: Annotated[str, arg(name="policy")] = "models/policy_semanticbc.pt"
    """Policy weights (.pt with its manifest)."""
    codec_path: Annotated[str, arg(name="codec")] = "models/codec_ppo.pt"
    """Semantic codec weights."""
    detector_path: Annotated[str, arg(name="detector")] = "models/detector.pt"
    """Obstacle detector weights."""
    receiver: str = "awgn"
    """Which decoder of the codec this follower uses (its channel kind)."""
    image_rate_hz: Annotated[float, arg(name="image-rate")] = 2.0
    """Leader: payloads per second."""
    state_rate_hz: Annotated[float, arg(name="state-rate")] = 0.0
    """State broadcasts per second; 0: the highest of 10/5/2 Hz that keeps the swarm's link
    budget within 90 % of the radio (comms.radio.client.state_rate_for: 10 Hz up to 8 UAVs, 5 Hz up to 16)."""
    payload_fallback_s: Annotated[float, arg(name="fallback")] = FALLBACK_S
    """Follower: s without a payload before local sensing (DecAF), until payloads return; it
    also flies the policy's fallback policy then (--fallback-policy), as policy-eval does."""
    fallback_policy: bool = True
    """Follower: fly the policy manifest's fallback_policy (SemanticBC-DecAF names DecAF) after
    the fallback delay without a decoded payload (the start counts as one); off, the policy
    keeps flying on local sensing (the behaviour before session 7)."""
    setpoint: Literal[SETPOINTS] = "accel"
    """'accel' (the policy's own action; SITL default) or 'velocity' (integrated; gentler on real autopilots)."""
    actuator_lag_s: Annotated[float, arg(name="actuator-lag")] = 0.0
    """s from an acceleration setpoint to the vehicle making it. The shield judges its contacts from
    the state predicted that far ahead (the commands still in the pipe acting meanwhile), as the
    policy's training env, where the thrust is the command at once, has it. 0: sitl's airframe;
    swarm-launch --firmware ardupilot passes ARDUPILOT_ACTUATOR_LAG_S (docs/firmware.md)."""
    lag_scope: Literal["all", "shield"] = "all"
    """What --actuator-lag looks ahead for: 'all' (a Smith predictor: the policy's observation, the
    route and the shield, from the state predicted that far ahead) or 'shield' (the shield alone).
    On 8 ArduCopters on the wall scene 'all' flew 4/5 seeds without a contact, 'shield' 0/3
    (docs/firmware.md)."""
    sensing_radius_m: float = 1.5
    """Local sensing range (obstacle surface distance), m."""
    geofence_ne_m: Annotated[tuple[float, float, float, float] | None, arg(name="geofence"), _FENCE] = None
    """n_min,n_max,e_min,e_max (m): walls the shield keeps the vehicle inside; empty: no fence."""
    shield: bool = True
    """Collision shield between the policy and the autopilot (autonomy.flight.safety); --no-shield: the policy alone."""
    min_obstacle_radius_m: float = 0.3
    """Detections smaller than this are not obstacles (the smallest scenario obstacle is 0.45 m;
    UAV shadows are 0.18 m)."""
    uav_exclusion_m: float = 0.4
    """Detections this close to a known UAV position (own, or a neighbour's broadcast) are that UAV."""
    assemble_timeout_s: Annotated[float, arg(name="assemble-timeout")] = 60.0
    """After take-off, hold position until every other UAV broadcasts that it is at altitude,
    or this many seconds have passed (then fly with whoever is up)."""
    heartbeat_timeout_s: Annotated[float, arg(name="heartbeat-timeout")] = 15.0
    """Wall s to wait for the autopilot's first heartbeat."""
    ready_timeout_s: Annotated[float, arg(name="ready-timeout")] = 180.0
    """Wall s to wait for the estimator (LOCAL_POSITION_NED) and the pre-arm checks after the
    heartbeat: ArduCopter's EKF uses GPS ~40 s after boot in SITL, longer on hardware."""
    takeoff_timeout_s: Annotated[float, arg(name="takeoff-timeout")] = 60.0
    """Wall s to reach altitude."""
    camera: str = "mavlink"
    """Leader: 'mavlink' (frames over the autopilot link, SITL), a folder of images, or a cv2 device/file."""
    log_dir: str = ""
    """Write agent_<uav>.jsonl here."""
    log_observation: Annotated[bool, arg(name="log-obs")] = False
    """Also log each step's policy observation vector (for debugging a policy in flight)."""
    signing_key: Annotated[Keyring | None, _KEY] = field(default=None, repr=False)
    """MAVLink 2 signing key FILE for the autopilot and radio links (64 hex digits or 32 bytes,
    or a keyring holding this UAV's own 'autopilot' and 'radio' keys; /dev/fd/N for an
    inherited pipe); none: unsigned links."""

    def link_key(self, link: str) -> bytes | None:
        """The key of this UAV's ``link`` ('autopilot' or 'radio'): the run's one key, or its own."""
        ring = as_keyring(self.signing_key)
        return None if ring is None else ring.key(link, self.uav_index)

    @property
    def radio_host(self) -> str:
        return self.radio[0]

    @property
    def radio_port(self) -> int:
        return self.radio[1]

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if not 0.0 <= self.actuator_lag_s <= 1.0:
            raise ValueError(f"actuator_lag_s must be in [0, 1] s, got {self.actuator_lag_s}")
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
    """Logging hooks the agent calls (``agent``: the calling :class:`autonomy.flight.agent.Agent`;
    this module knows nothing of it, so the package's imports stay a DAG); the entry point
    passes a Rerun-backed implementation."""

    def step(self, agent, t_s: float, record: dict) -> None: ...
    def camera(self, agent, t_s: float, image: np.ndarray, pose: CameraPose | None = None) -> None: ...
    def decoded(self, agent, t_s: float, image: np.ndarray, dets: np.ndarray) -> None: ...
    def obstacle_map(self, agent, t_s: float, tracks: list) -> None: ...
    def event(self, agent, t_s: float, text: str, level: str = "INFO") -> None: ...
    def close(self) -> None: ...


REPO_ROOT = Path(__file__).resolve().parents[2]


def resolve_model_path(path: str) -> str:
    """A model path as given if it exists (absolute, or relative to the working directory),
    else relative to the installed project (where ``models/`` ships), so the defaults work
    from any directory."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return str(p)
    q = REPO_ROOT / p
    return str(q) if q.exists() else str(p)
