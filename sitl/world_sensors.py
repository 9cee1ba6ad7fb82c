"""The world's sensors for agents whose autopilot is real firmware (issue 28).

Under ``swarm-launch --firmware`` each agent talks MAVLink to a real ArduCopter or PX4, whose
own physics know nothing of our world. What the world alone can give, this module gives over
one more MAVLink link per vehicle, the way a companion computer's own sensors would reach it:

- the leader's nadir camera: PNG frames with the pose chunk, as DATA_TRANSMISSION_HANDSHAKE +
  ENCAPSULATED_DATA (the same frames ``sitl`` sends on its vehicle links), rendered by the
  world at the vehicle's true pose;
- each vehicle's 360-degree proximity sensor: OBSTACLE_DISTANCE (72 sectors of 5 degrees).

Vehicle i's sensors answer on UDP ``port0 + i`` to whoever speaks to it (the agent sends its
heartbeat there: ``AutopilotLink(..., sensors="udpout:HOST:PORT")``). Frames come from system
id i + 1, component MAV_COMP_ID_CAMERA, so the agent's checks (its vehicle's system id; on a
signed run the vehicle's autopilot key, link id LINK_AUTOPILOT) apply unchanged. Positions are
the world's NED frame: the agent maps its autopilot's local frame onto it (``--local-origin``).
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from tyro.conf import arg
from pymavlink.dialects.v20 import common as mavlink

from comms.dataclass_config import text_flag
from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.signing import LINK_AUTOPILOT, FrameSigner, Keyring, Verifier, as_keyring, verified_messages

from .camera import CameraModel, CameraPose, png_with_pose, render_camera
from .server_sensors import ENCAPSULATED_DATA_BYTES, PROXIMITY_SECTOR_DEG, proximity_ranges_near

__all__ = ["WorldSensors", "WorldSensorsConfig"]

_CAMERA_COMPID = mavlink.MAV_COMP_ID_CAMERA


def _load_keys(path: str):
    from comms.radio.signing import load_keyring
    return load_keyring(path) if path else None


_KEY = text_flag(_load_keys, lambda v: "", "FILE")


@dataclass(frozen=True)
class WorldSensorsConfig:
    """The world's sensors of a firmware backend (sitl.ardupilot_json, sitl.px4_backend): flags."""

    sensors_port0: Annotated[int, arg(name="sensors-port0")] = 0
    """If > 0: the world's camera (vehicle camera_vehicle) and proximity sensors for the agents,
    vehicle i's on UDP sensors_port0 + i (sitl.world_sensors); 0: none."""
    camera_vehicle: int = 0
    """The vehicle whose nadir camera the world renders (the leader)."""
    camera_hz: float = 2.0
    """Camera frames per simulated s."""
    proximity_hz: float = 10.0
    """OBSTACLE_DISTANCE messages per simulated s, per airborne vehicle."""
    proximity_range_m: Annotated[float, arg(name="proximity-range")] = 3.0
    """Range of the 360-degree proximity sensor."""
    signing_key: Annotated[object, _KEY] = field(default=None, repr=False)
    """Signing key or keyring FILE for the sensor links (vehicle i: its autopilot key)."""


class WorldSensors:
    """Camera and proximity of N vehicles of one world, over one UDP port each."""

    def __init__(self, world, scenario, n: int, *, port0: int, host: str = "127.0.0.1", camera_vehicle: int = 0,
                 camera_hz: float = 2.0, proximity_hz: float = 10.0, proximity_range_m: float = 3.0,
                 keys: "bytes | Keyring | None" = None, seed: int = 0) -> None:
        self.world, self.scenario, self.n = world, scenario, n
        self.camera_vehicle, self.camera_hz = camera_vehicle, camera_hz
        self.proximity_hz, self.proximity_range_m = proximity_hz, proximity_range_m
        self.seed = seed
        self.camera = CameraModel()
        self.rng = np.random.default_rng(seed)
        ring = as_keyring(keys)
        self.signers = [FrameSigner(ring.autopilot(i), LINK_AUTOPILOT, resequence=True) if ring else None
                        for i in range(n)]
        self.verifiers = [Verifier(ring.autopilot(i)) if ring else None for i in range(n)]
        self.mavs = [mavlink.MAVLink(None, srcSystem=i + 1, srcComponent=_CAMERA_COMPID) for i in range(n)]
        self.parser = new_parser()
        self.peers: list[tuple | None] = [None] * n
        self.socks: list[socket.socket] = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind((host, port0 + i))
            except OSError as e:
                s.close()
                self.close()
                raise OSError(f"cannot bind the sensors of vehicle {i} to {host}:{port0 + i} ({e.strerror})") from None
            s.setblocking(False)
            self.socks.append(s)
        self.next_camera_s = 0.0
        self.next_proximity_s = 0.0
        self.camera_frames = 0
        self.proximity_frames = 0
        self.refused = 0

    @classmethod
    def from_config(cls, cfg: WorldSensorsConfig, world, scenario, n: int, *, host: str, seed: int):
        """The sensors a backend's config asks for, or None (``sensors_port0`` 0)."""
        if cfg.sensors_port0 <= 0:
            return None
        return cls(world, scenario, n, port0=cfg.sensors_port0, host=host, camera_vehicle=cfg.camera_vehicle,
                   camera_hz=cfg.camera_hz, proximity_hz=cfg.proximity_hz, proximity_range_m=cfg.proximity_range_m,
                   keys=cfg.signing_key, seed=seed)

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []

    def _listen(self) -> None:
        """Learn each vehicle's agent address from what it sends (checked on a signed run)."""
        for i, s in enumerate(self.socks):
            while True:
                try:
                    data, addr = s.recvfrom(4096)
                except (BlockingIOError, InterruptedError, OSError):
                    break
                v = self.verifiers[i]
                msgs = verified_messages(self.parser, v, data)[0] if v is not None else parse_datagram(self.parser, data)[0]
                if any(m.get_srcSystem() == i + 1 for m in msgs):
                    self.peers[i] = addr
                else:
                    self.refused += 1

    def _send(self, i: int, frames: list[bytes]) -> None:
        if self.peers[i] is None:
            return
        signer = self.signers[i]
        for f in frames:
            try:
                self.socks[i].sendto(signer.sign(f) if signer is not None else f, self.peers[i])
            except OSError:
                pass

    def _pack(self, i: int, msg) -> bytes:
        mav = self.mavs[i]
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def tick(self, t_s: float, pos_ned_m: np.ndarray, yaw_rad: np.ndarray, airborne: np.ndarray) -> None:
        """Send what is due at physics time ``t_s`` (world-frame positions [N, 3], yaw [N])."""
        self._listen()
        if self.proximity_range_m > 0 and t_s + 1e-9 >= self.next_proximity_s:
            self.next_proximity_s = max(self.next_proximity_s + 1.0 / self.proximity_hz, t_s)
            rows = [i for i in range(self.n) if self.peers[i] is not None and airborne[i]]
            if rows:
                obs, rad = self.world.obstacles(0)
                r = proximity_ranges_near(pos_ned_m[rows, :2], obs, rad, self.proximity_range_m)
                max_cm = int(round(self.proximity_range_m * 100))
                cm = np.clip(np.where(np.isfinite(r), np.round(r * 100), max_cm + 1), 0, max_cm + 1).astype(int)
                for k, i in enumerate(rows):
                    self._send(i, [self._pack(i, mavlink.MAVLink_obstacle_distance_message(
                        int(t_s * 1e6), mavlink.MAV_DISTANCE_SENSOR_LASER, cm[k].tolist(), PROXIMITY_SECTOR_DEG,
                        10, max_cm, float(PROXIMITY_SECTOR_DEG), 0.0, mavlink.MAV_FRAME_LOCAL_NED))])
                    self.proximity_frames += 1
        ci = self.camera_vehicle
        if 0 <= ci < self.n and self.camera_hz > 0 and t_s + 1e-9 >= self.next_camera_s and self.peers[ci]:
            self.next_camera_s = max(self.next_camera_s + 1.0 / self.camera_hz, t_s)
            p = pos_ned_m[ci]
            if -p[2] < 0.5:
                return  # on the ground the nadir camera sees nothing useful
            pose = CameraPose(float(p[0]), float(p[1]), float(p[2]), float(yaw_rad[ci]))
            others = np.delete(pos_ned_m[:, :2], ci, axis=0)
            obs, rad = self.world.obstacles(0)
            img = render_camera(self.camera, pose, obs, rad, uav_ne_m=others, arena=self.scenario,
                                texture_seed=self.seed, rng=self.rng)
            self._send(ci, self._image_frames(ci, png_with_pose(img, pose, t_s), img.shape[1], img.shape[0]))
            self.camera_frames += 1

    def _image_frames(self, i: int, png: bytes, w: int, h: int) -> list[bytes]:
        n = (len(png) + ENCAPSULATED_DATA_BYTES - 1) // ENCAPSULATED_DATA_BYTES
        out = [self._pack(i, mavlink.MAVLink_data_transmission_handshake_message(
            mavlink.MAVLINK_DATA_STREAM_IMG_PNG, len(png), w, h, n, ENCAPSULATED_DATA_BYTES, 100))]
        for k in range(n):
            chunk = png[k * ENCAPSULATED_DATA_BYTES:(k + 1) * ENCAPSULATED_DATA_BYTES]
            out.append(self._pack(i, mavlink.MAVLink_encapsulated_data_message(
                k, chunk.ljust(ENCAPSULATED_DATA_BYTES, b"\0"))))
        return out
