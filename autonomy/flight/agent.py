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

This module holds the agent's state, perception and the main loop; its parts live beside it:
``config`` (AgentConfig, AgentError, hooks), ``camera`` (frame sources), ``autopilot`` (the
MAVLink link), ``neighbours`` (what the swarm says), ``control`` (one control step), ``mission``
(take-off, take-over, landing) and ``cli`` (the ``swarm-agent`` command line).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from comms.channel import complex_to_real, real_to_complex
from comms.dataclass_config import dataclass_from_mapping
from comms.radio.client import NeighbourState, NeighbourStatus, RadioConfig, RadioLink, UavState, state_rate_for
from comms.radio.payload import Footprint, LeaderPose, Payload, Scheme
from comms.radio.reassembly import ReceivedPayload
from sitl.camera import CameraModel, CameraPose, footprint_corners_ne

from .autopilot import AutopilotLink
from .camera import FolderCamera, MavlinkCamera, VideoCamera, make_camera
from .config import POLICY_DT_S, POS_ONLY, AgentConfig, AgentError, NullHooks
from .control import ControlStep
from .mission import MissionPhases
from .models import Models
from .neighbours import _Neighbour, _SenderClock, payload_header_ok
from .safety import ShieldConfig

__all__ = ["Agent", "AgentStats", "missed_steps",
           # the agent's parts, importable from here too
           "AgentConfig", "AgentError", "AutopilotLink", "MavlinkCamera", "FolderCamera", "VideoCamera", "NullHooks"]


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
    fallback_policy_steps: int = 0
    """Control steps flown by the fallback policy (no decoded payload for payload_fallback_s)."""
    capture_to_map_ms: list = field(default_factory=list)
    step_ms: list = field(default_factory=list)
    """Wall time from a control step's telemetry to its setpoint (perception included)."""
    deadline_misses: int = 0
    """Steps whose processing took longer than the 100 ms policy period."""
    payloads_rejected: int = 0
    """Payloads not from the leader or with a non-finite / out-of-range pose or footprint."""
    state_rate_hz: float = 0.0
    """The state broadcast rate this agent used (AgentConfig.state_rate_hz or the automatic one)."""
    telemetry_merged: int = 0
    """Positions that queued behind another while the agent was busy: their control steps never ran."""
    control_first_s: float | None = None
    control_last_s: float | None = None
    """Autopilot time of the first and last policy step (the span the control steps were due in)."""
    step_cpu_ms: list = field(default_factory=list)
    """CPU of each control step (its share of the host's batched pass: the pass's thread CPU over its UAVs)."""
    process_cpu_first_s: float | None = None
    process_cpu_last_s: float | None = None
    """The process's CPU time at the first and last control step (what flying cost it, all threads)."""
    taken_over: dict | None = None
    """A pilot took this vehicle over mid-flight: {'t_s', 'mode', 'custom_mode'} when it happened."""
    piloted_neighbours: list = field(default_factory=list)
    """UAV indices this agent heard were taken over by a pilot (flown round as obstacles since)."""


class Agent(ControlStep, MissionPhases):
    def __init__(self, cfg: AgentConfig, *, hooks: NullHooks | None = None, models: Models | None = None) -> None:
        """``models``: the process's loaded models, shared with the other agents of an agent
        host (:mod:`autonomy.flight.host`); by default this agent loads its own."""
        import torch
        torch.set_num_threads(1)  # per-UAV process on a shared CPU: small tensors are faster on one thread

        from ..perception.obstacle_map import ObstacleMap

        self.cfg = cfg
        self.hooks = hooks or NullHooks()
        self.models = models or Models()
        self.policy = self.models.policy(cfg.policy_path)
        lo, hi = self.policy.cfg.n_uavs_min, self.policy.cfg.n_uavs_max
        if not lo <= cfg.n_uavs <= hi:
            raise AgentError(f"the policy {cfg.policy_path} was trained for swarms of {lo}..{hi} UAVs, not "
                             f"{cfg.n_uavs}: choose --n-uavs in that range or another --policy")
        self.obs_cfg = self.policy.cfg.observation
        self.fallback_policy, self.fallback_planner, self._policy_t0 = None, False, None
        if cfg.fallback_policy and cfg.role == "follower" and cfg.scheme in ("semantic", "digital"):
            try:
                self.fallback_policy = self.policy.fallback(self.models.policy)
            except ValueError as e:
                raise AgentError(str(e)) from None
        if self.fallback_policy is not None:
            self.fallback_planner = bool(self.fallback_policy.manifest.get("config", {}).get("env", {}).get("planner", True))
        from ..policy.geodesic import RouteConfig
        env = self.policy.manifest.get("config", {}).get("env", {})
        # the planner as the policy was trained with it (its manifest's env); one design for both
        from ..policy.env_config import EnvConfig
        self.planner = bool(env.get("planner", True))
        self.route_cfg = dataclass_from_mapping(RouteConfig, env.get("route", {}), f"{cfg.policy_path} env.route", AgentError)
        self.route_reference = env.get("route_reference", EnvConfig.route_reference)
        from ..policy.geodesic import FieldBank
        self.route_bank, self.route_row = FieldBank(1, self.route_cfg.resolution_m), 0
        """The planner's field cache: this UAV's row of a bank (an agent host shares one among its UAVs)."""
        if self.planner or self.fallback_planner:
            _warm_planner(self.route_cfg)
        self.use_payload = cfg.scheme in ("semantic", "digital")
        self.codec = self.models.codec(cfg.codec_path) if cfg.scheme == "semantic" else None
        self.digital = None
        if cfg.scheme == "digital":
            from comms.codec.digital_payload import DigitalImageLink  # Sionna + pillow-heif: only for this baseline
            self.digital = DigitalImageLink(cfg.digital_scheme, cfg.channel_uses)
            self.digital_rng = np.random.default_rng(cfg.sysid)
        self.detector = self.models.detector(cfg.detector_path) if (self.use_payload or cfg.role == "leader") else None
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
        self.accel_sent: deque[np.ndarray] = deque(maxlen=10)
        """The horizontal accelerations of the last setpoints sent, oldest first (the shield's
        look-ahead over the autopilot's lag, --actuator-lag)."""
        self.stop_requested = False
        self.stepper = None
        """In an agent host: the host's batcher of control steps (``stepper((agent, link, t_s))``
        runs this step in one pass with the others of its tick); None: :meth:`control` alone."""
        self.ground_z = 0.0
        """Local z of the ground (the take-off point; on a take-over, home's z when known)."""
        self.in_control = False
        """True once this agent armed the vehicle or took it over: it must not leave it flying."""
        self.piloted_uavs: set[int] = set()
        """System ids of neighbours a pilot has taken over: out of the formation (the policy's
        neighbours and its swarm size), avoided as obstacles (ControlStep._piloted_discs)."""
        self.piloted = False
        """A pilot has taken this vehicle over: no more setpoints from this agent."""
        self.t_now_s: float | None = None
        """The autopilot time of the loop's latest tick."""
        self.radio: RadioLink | None = None
        self.log_file = None
        if cfg.log_dir:
            Path(cfg.log_dir).mkdir(parents=True, exist_ok=True)
            self.log_file = open(Path(cfg.log_dir) / f"agent_{cfg.uav_index}.jsonl", "w")

    NEIGHBOUR_GONE_S = 5.0
    """A neighbour heard before and silent this long is gone (its agent or firmware died)."""

    @property
    def formation_n(self) -> int:
        """The swarm size the formation is flown for: N less the UAVs pilots have taken over and
        the neighbours gone silent (heard once, not for NEIGHBOUR_GONE_S), within the policy's
        trained range."""
        t = self.t_now_s
        gone = sum(1 for sid, nb in self.neighbours.items()
                   if sid not in self.piloted_uavs and t is not None and t - nb.t_s > self.NEIGHBOUR_GONE_S)
        # never below the policy's trained range (its size input, not the Hausdorff template): N = 4
        # less one flies as 4 with a neighbour missing, which the policy refuses to be told
        return max(self.policy.cfg.n_uavs_min, self.cfg.n_uavs - len(self.piloted_uavs) - gone)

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
        dets = self.models.detect(self.detector, image)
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
            image = self.models.decode(self.codec, values, self.receiver, erased[:n])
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

    # -- the mission (its phases: MissionPhases; each control step: ControlStep) ------------

    def run(self) -> int:
        cfg = self.cfg
        if threading.current_thread() is threading.main_thread():
            # in an agent host the agent runs in a thread: the host's handlers stop every agent
            signal.signal(signal.SIGTERM, lambda *_: setattr(self, "stop_requested", True))
            signal.signal(signal.SIGINT, lambda *_: setattr(self, "stop_requested", True))
        ap = AutopilotLink(cfg.autopilot, sysid=cfg.sysid, baud=cfg.baud,
                           signing_key=cfg.link_key("autopilot") if cfg.autopilot_signing else None,
                           sensors=cfg.sensors, sensors_key=cfg.link_key("autopilot"),
                           local_origin_ne_m=cfg.local_origin_ne_m)
        # the autopilot's warnings and EVENTs (PX4 gives some refusals only as EVENTs) go into the log
        ap.on_notice = lambda text, level: self._event(ap.t_boot_s, text, level)
        rate = cfg.state_rate_hz or state_rate_for(cfg.n_uavs, image_rate_hz=cfg.image_rate_hz)
        # the radio's timers (state rate, heartbeats, reassembly time-outs) run on the autopilot's
        # clock: in SITL faster than real time (lockstep) a wall-clock state timer sent 2-3x the
        # states per simulated second, over the shim's radio cap (which runs on simulated time),
        # and 15 % of control steps lost a neighbour for a second; on a real autopilot the two
        # clocks run at the same rate
        radio = self.radio = RadioLink(cfg.radio_host, cfg.radio_port, sysid=cfg.sysid,
                                       config=RadioConfig(state_rate_hz=rate, n_uavs=cfg.n_uavs, leader_sysid=1),
                                       clock=lambda: ap.t_boot_s, signing_key=cfg.link_key("radio"))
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
                t = self.t_now_s = ap.t_boot_s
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
                    elif isinstance(ev, NeighbourStatus):
                        if ev.piloted and ev.sysid != cfg.sysid and ev.sysid not in self.piloted_uavs:
                            self.piloted_uavs.add(ev.sysid)
                            self.stats.piloted_neighbours.append(ev.sysid - 1)
                            self._event(t, f"UAV {ev.sysid - 1} was taken over by a pilot: flying round it as an "
                                           f"obstacle, formation of {self.formation_n}", "WARN")
                    elif isinstance(ev, ReceivedPayload) and cfg.role == "follower":
                        self.follower_payload(ev, t)
                n_pos = sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
                if not n_pos:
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
                last = self.stats.control_last_s
                if last is not None and t - last < 0.75 * POLICY_DT_S:
                    # positions faster than the policy's period (PX4's onboard link streams them at
                    # ~30 Hz): the policy steps at the rate it was trained at; its velocity command
                    # integrates accel x POLICY_DT_S, 3x too fast if it stepped on every position
                    continue
                if engaged and not self.piloted and not ap.in_offboard_mode():
                    # a take-over (a ground station or the RC changed the mode): the pilot has the
                    # vehicle. The agent stops commanding it for good (it never lands or re-engages
                    # it), and keeps broadcasting its state, flagged, so that the swarm flies round it
                    self.piloted, self.in_control = True, False
                    self.stats.taken_over = {"t_s": round(t, 3), "mode": ap.mode_name(), "custom_mode": ap.custom_mode}
                    radio.protocol.set_piloted(True)
                    self._event(t, f"taken over: the mode was changed to {ap.mode_name()} by someone else; the pilot "
                                   "has control, the agent stops commanding and goes on broadcasting its state", "WARN")
                if self.piloted:
                    if cfg.role == "leader":
                        self.leader_step(ap, radio, camera, t)  # its camera still sees for the swarm
                    continue
                engaged = engaged or ap.in_offboard_mode()
                t_step = time.monotonic()
                if cfg.role == "leader":
                    self.leader_step(ap, radio, camera, t)
                if self.stats.process_cpu_first_s is None:
                    self.stats.process_cpu_first_s = time.process_time()
                record = self.control(ap, t) if self.stepper is None else self.stepper((self, ap, t))
                self.stats.process_cpu_last_s = time.process_time()
                step_ms = 1000.0 * (time.monotonic() - t_step)
                self.stats.step_ms.append(step_ms)
                self.stats.deadline_misses += step_ms > 1000.0 * POLICY_DT_S
                self.stats.telemetry_merged += n_pos - 1
                if self.stats.control_first_s is None:
                    self.stats.control_first_s = t
                self.stats.control_last_s = t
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
            cpu = summary.pop("step_cpu_ms")
            summary["step_cpu_ms_median"] = float(np.median(cpu)) if cpu else None
            summary.update(missed_steps(self.stats, steps))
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


def _warm_planner(cfg) -> None:
    """One throwaway planner query, so that loading (or compiling) the planner's kernels happens
    before the mission: on a first control step it took 0.4-0.6 s here with numba's cache warm,
    and a vehicle without setpoints for 1 s brakes (PX4 and our sitl: setpoint timeout)."""
    from ..policy.geodesic import FieldBank
    from ..policy.route import route_targets_batched
    route_targets_batched(np.array([[0.0, 0.0]]), np.array([[8.0, 0.0]]), np.array([[[4.0, 0.0]]]), np.array([[1.0]]),
                          np.ones((1, 1), bool), arena_north=(-4.0, 12.0), arena_east=(-8.0, 8.0), cfg=cfg,
                          bank=FieldBank(1, cfg.resolution_m), groups=np.zeros(1, np.int64), versions=np.array([1]),
                          reference_ne=np.array([[0.0, 0.0]]))


def missed_steps(stats: AgentStats, step_ms: list[float], dt_s: float = POLICY_DT_S) -> dict:
    """The control steps that did not happen on time, over those that were due.

    Due: one per telemetry period over the span the policy flew (first to last step, on the
    autopilot's clock). On time: a step that ran and finished within its period. Everything
    else is missed: late (ran, but over the period), merged (its position queued behind a
    newer one and was never acted on) or skipped (no position reached the agent at all)."""
    if stats.control_first_s is None:
        return {"expected_steps": 0, "missed_steps": 0, "missed_step_fraction": None}
    due = int(round((stats.control_last_s - stats.control_first_s) / dt_s)) + 1
    on_time = sum(ms <= 1000.0 * dt_s for ms in step_ms)
    missed = max(0, due - on_time)
    return {"expected_steps": due, "missed_steps": missed, "missed_step_fraction": round(missed / due, 4)}


def _memory_mb() -> dict:
    """Peak RSS, and the current unique (private) and proportional set sizes: RSS counts the
    torch/cv2 shared libraries in full in every agent, USS only what this agent adds. USS/PSS
    from psutil (``/proc/self/smaps_rollup`` on Linux); peak RSS from getrusage (psutil has none)."""
    import resource

    import psutil

    # the process's figures: an agent host's agents all report the same ones (the launcher counts each pid once)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    out = {"pid": os.getpid(), "max_rss_mb": ru.ru_maxrss / 1024.0, "cpu_s": round(ru.ru_utime + ru.ru_stime, 2)}
    try:
        full = psutil.Process().memory_full_info()
    except (psutil.Error, OSError):
        return out  # no access to the process's maps: RSS only
    out["uss_mb"] = full.uss / 2 ** 20
    if hasattr(full, "pss"):  # Linux only
        out["pss_mb"] = full.pss / 2 ** 20
    return out


if __name__ == "__main__":
    # ``python -m autonomy.flight.agent`` (older command lines, the tests) runs the one CLI,
    # autonomy.flight.cli; as __main__ this file is not the package's agent module, so no cycle
    from autonomy.flight.cli import main
    raise SystemExit(main())
