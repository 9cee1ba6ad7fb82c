"""Detections in pixels -> obstacles on the ground, through the one sitl camera model.

Owns the conversion of detector output ``(u_px, v_px, r_px, score)`` into world positions
(north, east, metres) and radii using the leader's pose carried with each image, the
measurement covariance of such an observation given the detector's pixel error, and the
footprint test (is a ground point well inside the image?) that tells the obstacle map which
tracks a frame should have seen.

The camera looks straight down, so pixel -> ground is an exact affine map for a given pose
(``sitl.camera.pixel_to_world``); pixel errors scale by metres-per-pixel and rotate with
yaw. Position errors are isotropic in pixels, so their covariance is yaw independent.
"""

from __future__ import annotations

import numpy as np

from sitl.camera import CameraModel, CameraPose, pixel_to_world, world_to_pixel

__all__ = [
    "localise",
    "measurement_cov",
    "points_in_footprint",
    "points_in_view",
]


def localise(dets: np.ndarray, cam: CameraModel, pose: CameraPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detections [m, 4] (u_px, v_px, r_px, score) -> (ne_m [m, 2], radius_m [m], score [m])."""
    d = np.asarray(dets, np.float64)
    if d.size == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    if d.ndim != 2 or d.shape[1] < 4:
        raise ValueError(f"detections must be [m, 4] (u_px, v_px, r_px, score), got shape {d.shape}")
    ne = pixel_to_world(cam, pose, d[:, :2])
    radius_m = d[:, 2] * cam.metres_per_pixel(pose.height_m)
    return ne, radius_m, d[:, 3].copy()


def measurement_cov(cam: CameraModel, pose: CameraPose, *, centre_std_px: float, radius_std_px: float) -> np.ndarray:
    """Covariance [3, 3] of one observation z = (north_m, east_m, radius_m).

    ``centre_std_px`` is the detector's per-axis centre error and ``radius_std_px`` its
    radius error (``Detector.pixel_error_std``, measured on validation renders).
    """
    if not (centre_std_px > 0 and radius_std_px > 0):
        raise ValueError(f"pixel error stds must be positive, got {centre_std_px}, {radius_std_px}")
    mpp = cam.metres_per_pixel(pose.height_m)
    return np.diag([(centre_std_px * mpp) ** 2, (centre_std_px * mpp) ** 2, (radius_std_px * mpp) ** 2])


def points_in_view(cam: CameraModel, pose: CameraPose, ne_m: np.ndarray, *, margin_px: float = 0.0) -> np.ndarray:
    """bool [k]: ground points whose pixel lies inside the image shrunk by ``margin_px``."""
    uv = world_to_pixel(cam, pose, np.asarray(ne_m, np.float64).reshape(-1, 2))
    return ((uv[:, 0] >= margin_px) & (uv[:, 0] < cam.width_px - margin_px)
            & (uv[:, 1] >= margin_px) & (uv[:, 1] < cam.height_px - margin_px))


def points_in_footprint(ne_m: np.ndarray, corners_ne_m: np.ndarray, *, margin_m: float = 0.0) -> np.ndarray:
    """bool [k]: ground points inside the convex footprint [4, 2] and >= ``margin_m`` from its edges.

    Works from the footprint corners alone (what the payload header carries), in either
    winding order: a point is inside when its signed distance to every edge has the sign of
    the polygon's orientation and magnitude >= margin.
    """
    p = np.asarray(ne_m, np.float64).reshape(-1, 2)
    c = np.asarray(corners_ne_m, np.float64).reshape(-1, 2)
    if len(c) < 3:
        raise ValueError(f"footprint needs >= 3 corners, got {len(c)}")
    a, b = c, np.roll(c, -1, axis=0)
    edge = b - a
    length = np.hypot(edge[:, 0], edge[:, 1])
    area2 = np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])  # twice the signed area: orientation
    rel = p[:, None, :] - a[None, :, :]
    signed = (edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]) / length[None, :]
    return np.all(np.sign(area2) * signed >= margin_m, axis=1)
