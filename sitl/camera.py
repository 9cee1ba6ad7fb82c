"""The leader's downward camera: pinhole model, pixel <-> ground conversion, and a renderer.

Geometry (one model for the renderer and for perception):

- The camera looks straight down (nadir, gimbal-levelled) from the vehicle at height
  ``h = -down_m`` above the ground plane ``down = 0`` (home level).
- Image "up" is the vehicle's forward direction (``yaw_rad``); image "right" is its right.
  At yaw 0 the image is north-up, east-right, like a map.
- Pixel ``(u, v)`` is measured from the image's top-left corner, in pixels, with pixel
  ``i`` covering ``[i, i + 1)`` (centre at ``i + 0.5``).
- ``fx = fy = (width / 2) / tan(hfov / 2)``; principal point at the image centre.

The renderer draws a procedural ground texture (fixed in world coordinates, so it moves
with the camera like real ground), the obstacles as textured discs in a palette of roof and
canopy colours, optional UAV shadows, and sensor noise, antialiased by supersampling, so
that detection on the images is not a matter of thresholding one colour.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image
from PIL.PngImagePlugin import PngInfo

from .world import SCENARIOS, ScenarioConfig, World, generate_worlds

__all__ = [
    "CameraModel",
    "CameraPose",
    "world_to_pixel",
    "pixel_to_world",
    "footprint_corners_ne",
    "render_camera",
    "project_obstacles",
    "sample_training_views",
    "png_with_pose",
    "read_png_pose",
]

# Obstacle palette (RGB): red/brown roofs, dark canopy, grey concrete. Ground is green/brown.
_OBSTACLE_COLOURS = np.array([[150, 60, 50], [120, 80, 60], [40, 70, 35], [110, 110, 115], [170, 120, 70]], np.float32)
_UAV_SHADOW_RADIUS_M = 0.18


@dataclass(frozen=True)
class CameraModel:
    """Pinhole nadir camera. Defaults give a 10 m x 10 m footprint at 5 m (0.16 m per pixel)."""

    width_px: int = 64
    height_px: int = 64
    hfov_rad: float = float(np.deg2rad(90.0))
    supersample: int = 2
    """Renderer antialiasing: samples per pixel along each axis."""
    noise_std: float = 4.0
    """Sensor noise, standard deviation in 8-bit levels."""

    def __post_init__(self) -> None:
        if self.width_px < 8 or self.height_px < 8:
            raise ValueError(f"camera image must be at least 8x8 pixels, got {self.width_px}x{self.height_px}")
        if not 0.1 < self.hfov_rad < 3.0:
            raise ValueError(f"hfov_rad must be in (0.1, 3.0) rad, got {self.hfov_rad}")
        if self.supersample < 1:
            raise ValueError("supersample must be >= 1")

    @property
    def fx_px(self) -> float:
        return 0.5 * self.width_px / np.tan(0.5 * self.hfov_rad)

    @property
    def fy_px(self) -> float:
        return self.fx_px  # square pixels

    @property
    def cx_px(self) -> float:
        return 0.5 * self.width_px

    @property
    def cy_px(self) -> float:
        return 0.5 * self.height_px

    def metres_per_pixel(self, height_m: float) -> float:
        return height_m / self.fx_px


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is: vehicle position (NED, metres) and yaw (radians)."""

    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float = 0.0

    @property
    def height_m(self) -> float:
        h = -self.down_m
        if not h > 0.05:
            raise ValueError(f"camera must be above the ground (down_m < 0), got down_m={self.down_m}")
        return h


def world_to_pixel(cam: CameraModel, pose: CameraPose, ne_m: np.ndarray) -> np.ndarray:
    """Ground points ``[..., 2]`` (north, east) to pixel coordinates ``[..., 2]`` (u, v)."""
    ne = np.asarray(ne_m, dtype=np.float64)
    dn, de = ne[..., 0] - pose.north_m, ne[..., 1] - pose.east_m
    c, s = np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)
    fwd, right = c * dn + s * de, -s * dn + c * de
    h = pose.height_m
    return np.stack((cam.cx_px + cam.fx_px * right / h, cam.cy_px - cam.fy_px * fwd / h), axis=-1)


def pixel_to_world(cam: CameraModel, pose: CameraPose, uv_px: np.ndarray) -> np.ndarray:
    """Pixel coordinates ``[..., 2]`` (u, v) to ground points ``[..., 2]`` (north, east)."""
    uv = np.asarray(uv_px, dtype=np.float64)
    h = pose.height_m
    right = (uv[..., 0] - cam.cx_px) * h / cam.fx_px
    fwd = -(uv[..., 1] - cam.cy_px) * h / cam.fy_px
    c, s = np.cos(pose.yaw_rad), np.sin(pose.yaw_rad)
    return np.stack((pose.north_m + c * fwd - s * right, pose.east_m + s * fwd + c * right), axis=-1)


def footprint_corners_ne(cam: CameraModel, pose: CameraPose) -> np.ndarray:
    """Ground corners [4, 2] of the image (top-left, top-right, bottom-right, bottom-left)."""
    w, h = cam.width_px, cam.height_px
    return pixel_to_world(cam, pose, np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64))


def _ground_texture(ne: np.ndarray, texture_seed: int) -> np.ndarray:
    """Procedural ground colour at points [..., 2]: fields of grass and soil, fine grain.

    A fixed sum of sinusoids per seed, so the same ground point always has the same colour.
    """
    r = np.random.default_rng(texture_seed)
    n, e = ne[..., 0], ne[..., 1]
    field_ = np.zeros(n.shape)
    for scale_m in (9.0, 4.0, 1.7):
        k = 2 * np.pi / scale_m
        th = r.uniform(0, np.pi)
        field_ += np.sin(k * (np.cos(th) * n + np.sin(th) * e) + r.uniform(0, 2 * np.pi))
    grain = np.sin(9.0 * n + 3.1) * np.sin(7.0 * e + 1.7)  # ~0.8 m tufts: no aliasing at 0.16 m/px
    t = np.clip(0.5 + 0.22 * field_, 0, 1)[..., None]
    grass, soil = np.array([70, 115, 55], np.float32), np.array([135, 115, 80], np.float32)
    return (1 - t) * grass + t * soil + 8.0 * grain[..., None]


def render_camera(cam: CameraModel, pose: CameraPose, obstacle_ne_m: np.ndarray, obstacle_radius_m: np.ndarray, *,
                  uav_ne_m: np.ndarray | None = None, arena: ScenarioConfig | None = None,
                  texture_seed: int = 0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Render one RGB uint8 image ``[H, W, 3]`` of the ground under ``pose``.

    ``obstacle_ne_m`` [K, 2] and ``obstacle_radius_m`` [K] are the valid obstacles;
    ``uav_ne_m`` [M, 2] are UAV shadows to draw (the leader's own is not drawn);
    ``arena`` darkens the ground outside its bounds; ``rng`` adds sensor noise.
    """
    s = cam.supersample
    hs, ws = cam.height_px * s, cam.width_px * s
    v, u = np.mgrid[0:hs, 0:ws].astype(np.float64)
    ne = pixel_to_world(cam, pose, np.stack(((u + 0.5) / s, (v + 0.5) / s), axis=-1))
    img = _ground_texture(ne, texture_seed)
    obs = np.asarray(obstacle_ne_m, np.float64).reshape(-1, 2)
    rad = np.asarray(obstacle_radius_m, np.float64).reshape(-1)
    mpp = cam.metres_per_pixel(pose.height_m) / s

    def pixel_box(centre_ne: np.ndarray, radius_m: float):
        """The supersampled pixel box (v0, v1, u0, u1) holding every pixel within ``radius_m``
        of ``centre_ne``; None when it lies outside the image."""
        cu, cv_ = world_to_pixel(cam, pose, centre_ne) * s
        rp = radius_m / mpp + 2
        u0, u1 = int(max(cu - rp, 0)), int(min(cu + rp + 1, ws))
        v0, v1 = int(max(cv_ - rp, 0)), int(min(cv_ + rp + 1, hs))
        return None if u0 >= u1 or v0 >= v1 else (v0, v1, u0, u1)

    for j in range(len(obs)):
        # work only on the disc's bounding box in the supersampled image
        b = pixel_box(obs[j], rad[j])
        if b is None:
            continue
        v0, v1, u0, u1 = b
        box = ne[v0:v1, u0:u1]
        d = np.hypot(box[..., 0] - obs[j, 0], box[..., 1] - obs[j, 1])
        inside = d < rad[j]
        base = _OBSTACLE_COLOURS[int(abs(obs[j, 0] * 7.3 + obs[j, 1] * 3.1)) % len(_OBSTACLE_COLOURS)]
        # a darker rim and a radial shade read as a 3-D roof/canopy, not a flat sticker
        shade = 1.0 - 0.35 * (d / rad[j]) ** 2
        rim = (d > 0.82 * rad[j])[..., None] * 0.25
        col = base[None, None, :] * (shade[..., None] * (1 - rim))
        img[v0:v1, u0:u1] = np.where(inside[..., None], col, img[v0:v1, u0:u1])
    if uav_ne_m is not None:
        for p in np.asarray(uav_ne_m, np.float64).reshape(-1, 2):
            # on the shadow's bounding box only, as for the discs: no pixel outside it is within
            # the shadow's radius (the image is the same as shading the whole frame, 7x cheaper)
            b = pixel_box(p, _UAV_SHADOW_RADIUS_M)
            if b is None:
                continue
            v0, v1, u0, u1 = b
            box = ne[v0:v1, u0:u1]
            dn, de = box[..., 0] - p[0], box[..., 1] - p[1]
            arm = (np.abs(np.abs(dn) - np.abs(de)) < 0.05) & (np.hypot(dn, de) < _UAV_SHADOW_RADIUS_M)
            img[v0:v1, u0:u1] = np.where(arm[..., None], img[v0:v1, u0:u1] * 0.3, img[v0:v1, u0:u1])
    if arena is not None:
        outside = ((ne[..., 0] < arena.arena_north_m[0]) | (ne[..., 0] > arena.arena_north_m[1])
                   | (ne[..., 1] < arena.arena_east_m[0]) | (ne[..., 1] > arena.arena_east_m[1]))
        img = np.where(outside[..., None], img * 0.35, img)
    img = cv2.resize(img.astype(np.float32), (cam.width_px, cam.height_px), interpolation=cv2.INTER_AREA)
    if rng is not None and cam.noise_std > 0:
        img = img + rng.normal(0.0, cam.noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def project_obstacles(cam: CameraModel, pose: CameraPose, obstacle_ne_m: np.ndarray,
                      obstacle_radius_m: np.ndarray) -> np.ndarray:
    """Ground-truth circles in the image: ``[K, 3]`` of (u, v, radius) in pixels, all K
    (callers keep those whose disc overlaps the image)."""
    uv = world_to_pixel(cam, pose, np.asarray(obstacle_ne_m).reshape(-1, 2))
    r_px = np.asarray(obstacle_radius_m).reshape(-1) / cam.metres_per_pixel(pose.height_m)
    return np.concatenate((uv, r_px[:, None]), axis=-1)


def _in_view(circles: np.ndarray, cam: CameraModel) -> np.ndarray:
    u, v, r = circles[:, 0], circles[:, 1], circles[:, 2]
    return (u + r > 0) & (u - r < cam.width_px) & (v + r > 0) & (v - r < cam.height_px)


def sample_training_views(cam: CameraModel, n: int, rng: np.random.Generator, *,
                          scenario_names: tuple[str, ...] = ("sparse", "dense", "corridor", "empty"),
                          yaw_jitter_rad: float = 0.3, n_shadows: int = 7) -> tuple[np.ndarray, list[dict]]:
    """Render ``n`` leader views from random seeded worlds, for codec and detector training.

    Each view: a random scenario from ``scenario_names``, one drawn world, the leader at the
    scenario altitude somewhere between start and target (east jitter +-3 m, yaw jitter),
    a few follower shadows near it, and a random ground texture.
    Returns images ``uint8 [n, H, W, 3]`` and per-image dicts with ``pose`` (CameraPose),
    ``obstacle_ne_m`` [k, 2], ``obstacle_radius_m`` [k], ``circles_px`` [m, 3] (u, v, r)
    of the obstacles in view, and ``scenario``.
    """
    images = np.empty((n, cam.height_px, cam.width_px, 3), np.uint8)
    meta: list[dict] = []
    for i in range(n):
        cfg = SCENARIOS[scenario_names[int(rng.integers(len(scenario_names)))]]
        world: World = generate_worlds(cfg, 1, rng)
        obs, rad = world.obstacles(0)
        t = rng.uniform(0.0, 1.0)
        start, target = np.asarray(cfg.start_ne_m), world.target_ne_m[0]
        centre = start + t * (target - start) + np.array([0.0, rng.uniform(-3.0, 3.0)])
        pose = CameraPose(float(centre[0]), float(centre[1]), -cfg.altitude_m * rng.uniform(0.95, 1.05),
                          float(rng.uniform(-yaw_jitter_rad, yaw_jitter_rad)))
        shadows = centre - rng.uniform(0.5, 3.0, (n_shadows, 2)) * np.array([1.0, 0.0]) + rng.normal(0, 1.0, (n_shadows, 2))
        images[i] = render_camera(cam, pose, obs, rad, uav_ne_m=shadows, arena=cfg,
                                  texture_seed=int(rng.integers(1 << 31)), rng=rng)
        circles = project_obstacles(cam, pose, obs, rad)
        keep = _in_view(circles, cam)
        meta.append({"pose": pose, "obstacle_ne_m": obs, "obstacle_radius_m": rad,
                     "circles_px": circles[keep], "scenario": cfg.name})
    return images, meta


# ---- frames as files: a PNG that carries its capture pose -------------------------------------

def png_with_pose(image_rgb: np.ndarray, pose: CameraPose, t_sim_s: float) -> bytes:
    """PNG of the frame with a ``tEXt`` chunk ``sitl-pose`` (JSON: t_s, north/east/down m, yaw).

    Standard decoders ignore the chunk; our agent reads the capture pose from it, so the
    pose belongs to the exact moment of capture rather than to the nearest telemetry.
    Pillow writes it (``PngInfo``), before the image data as the earlier hand-built writer did.
    """
    text = json.dumps({"t_s": round(t_sim_s, 4), "north_m": pose.north_m, "east_m": pose.east_m,
                       "down_m": pose.down_m, "yaw_rad": pose.yaw_rad})
    info = PngInfo()
    info.add_text("sitl-pose", text)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image_rgb, dtype=np.uint8)).save(buf, format="PNG", pnginfo=info)
    return buf.getvalue()


_POSE_KEYS = ("t_s", "north_m", "east_m", "down_m", "yaw_rad")


def read_png_pose(png: bytes) -> dict | None:
    """The ``sitl-pose`` of a PNG (a ``tEXt`` chunk before the image data): a dict of
    :data:`_POSE_KEYS` as finite floats, or None (no chunk, or one that is not such a pose)."""
    try:
        with Image.open(io.BytesIO(png), formats=("PNG",)) as im:
            text = im.info.get("sitl-pose")  # the chunks before IDAT, parsed without decoding pixels
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
        return None  # not a PNG, a broken chunk (Pillow checks CRCs), or a huge declared size
    if not isinstance(text, str):
        return None
    try:
        pose = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if not isinstance(pose, dict):
        return None
    try:
        out = {k: float(pose[k]) for k in _POSE_KEYS
               if isinstance(pose[k], (int, float)) and not isinstance(pose[k], bool)}
    except (KeyError, OverflowError):
        return None
    return out if len(out) == len(_POSE_KEYS) and all(math.isfinite(v) for v in out.values()) else None
