"""The simulated sensors :class:`sitl.server.SimServer` delivers over MAVLink (a mixin): the
360-degree proximity sensor (ray cast, OBSTACLE_DISTANCE to each airborne vehicle's link) and the
leader's nadir camera (PNG frames as DATA_TRANSMISSION_HANDSHAKE + ENCAPSULATED_DATA)."""

from __future__ import annotations

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .camera import CameraPose, png_with_pose, render_camera
from .telemetry_batch import obstacle_distance_frames
from .vehicle import MavVehicle

__all__ = ["SensorsMixin", "proximity_ranges", "proximity_ranges_near",
           "PROXIMITY_SECTOR_DEG", "PROXIMITY_SECTORS", "ENCAPSULATED_DATA_BYTES"]

ENCAPSULATED_DATA_BYTES = 253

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


_RAYS = np.stack((np.cos(np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG)),
                  np.sin(np.deg2rad(np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_DEG))), axis=-1)  # [S, 2]


def proximity_ranges_near(pos_ne_m: np.ndarray, obstacle_ne_m: np.ndarray, obstacle_radius_m: np.ndarray,
                          max_range_m: float) -> np.ndarray:
    """:func:`proximity_ranges`, the same values, with rays cast only against the discs that come
    within ``max_range_m`` of a vehicle (a farther disc's every hit is beyond the range: inf)."""
    n = len(pos_ne_m)
    out = np.full((n, PROXIMITY_SECTORS), np.inf)
    if len(obstacle_ne_m) == 0 or n == 0:
        return out
    rel = obstacle_ne_m[None, :, :] - pos_ne_m[:, None, :]                  # [N, K, 2]
    gap = np.sqrt((rel ** 2).sum(-1)) - obstacle_radius_m[None, :]          # to the disc's edge
    vi, ki = np.nonzero(gap <= max_range_m + 1e-6)  # margin: rounding never drops a hit in range
    if len(vi) == 0:
        return out
    relp = rel[vi, ki][:, None, :]                                          # [P, 1, 2]: the same sums as
    proj = np.einsum("nkc,sc->nks", relp, _RAYS)                            # proximity_ranges' own
    perp2 = (relp ** 2).sum(-1)[..., None] - proj ** 2
    r2 = obstacle_radius_m[ki][:, None, None] ** 2
    half = np.sqrt(np.maximum(r2 - perp2, 0.0))
    t = np.where(perp2 <= r2, proj - half, np.inf)
    t = np.where(t < 0, np.where(proj + half > 0, 0.0, np.inf), t)[:, 0]  # [P, S]
    np.minimum.at(out, vi, t)
    return np.where(out <= max_range_m, out, np.inf)


class SensorsMixin:
    """Proximity and camera output of :class:`sitl.server.SimServer`, whose state it uses."""

    def _proximity(self, outs: list[list[bytes]]) -> None:
        """Append each due, airborne, connected vehicle's OBSTACLE_DISTANCE to its ``outs`` row
        (sent with the rest of that tick's telemetry, in one datagram)."""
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
        r = proximity_ranges_near(self.state.pos_ned_m[0, rows, :2], obs, rad, self.cfg.proximity_range_m)
        max_cm = int(round(self.cfg.proximity_range_m * 100))
        cm = np.clip(np.where(np.isfinite(r), np.round(r * 100), max_cm + 1), 0, max_cm + 1).astype(np.int64)
        frames = obstacle_distance_frames([self.vehicles[i] for i in rows], self.t_sim_s, cm,
                                          sensor_type=mavlink.MAV_DISTANCE_SENSOR_LASER,
                                          increment_deg=PROXIMITY_SECTOR_DEG, min_cm=10, max_cm=max_cm,
                                          increment_f_deg=float(PROXIMITY_SECTOR_DEG), angle_offset_deg=0.0,
                                          frame=mavlink.MAV_FRAME_LOCAL_NED)
        for i, f in zip(rows, frames):
            outs[i].append(f)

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
        # one frame per datagram: 2 images a second to one vehicle, not worth packing
        self._send(ci, self.image_messages(self.vehicles[ci], png_with_pose(img, pose, self.t_sim_s)), now_wall_s,
                   pack=False)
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
