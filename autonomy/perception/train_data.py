"""The detector's training images: seeded sitl renders (cached, never committed), views over the
whole arena and its edge, the 8 flips/rotations of the square image, codec-like degradations,
and real reconstructions through a shipped codec and channel (:class:`CodecChannel`, also used
by the perception evaluation and the experiments). The loop that uses them is ``train.py``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from sitl.camera import CameraModel, sample_training_views

__all__ = ["render_views", "render_edge_views", "views_sha256", "dihedral", "degrade", "CodecChannel"]


def _views_cache(cam: CameraModel, cache_dir: str | Path | None, name: str) -> Path | None:
    """Where rendered views are cached (only for the default camera), or None."""
    return Path(cache_dir) / name if cache_dir and cam == CameraModel() else None


def _read_views(cache: Path, n: int) -> tuple[np.ndarray, list[np.ndarray], list[dict]]:
    with np.load(cache, allow_pickle=True) as z:
        images, circles = z["images"], list(z["circles"])
    return images, [np.asarray(c, np.float64).reshape(-1, 3) for c in circles], [{} for _ in range(n)]


_CHECK_VIEWS = 2
"""Views re-rendered to check a cache against today's renderer (the renders draw one view after
another from one seeded generator, so the first k of n are the n = k renders)."""


def _cache_is_current(cached: tuple[np.ndarray, list[np.ndarray], list[dict]], fresh: tuple) -> bool:
    """Whether a cache's first views equal a fresh render of them: the cache is keyed by seed and
    count only, so after a change to the renderer it would silently train on old images."""
    images, circles, _ = cached
    f_images, f_circles, _ = fresh
    k = len(f_images)
    return (len(images) >= k and np.array_equal(images[:k], f_images)
            and all(np.array_equal(np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3))
                    for a, b in zip(circles[:k], f_circles)))


def views_sha256(images: np.ndarray, circles: list[np.ndarray]) -> str:
    """sha256 of a set of views (uint8 images and float64 circles): the manifest records it so a
    rerun that does not reproduce the weights can tell whether the data already differed."""
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(images, np.uint8).tobytes())
    for c in circles:
        h.update(np.ascontiguousarray(np.asarray(c, np.float64).reshape(-1, 3)).tobytes())
    return h.hexdigest()


def _write_views(cache: Path, images: np.ndarray, circles: list[np.ndarray]) -> None:
    cache.parent.mkdir(parents=True, exist_ok=True)
    obj = np.empty(len(circles), dtype=object)
    obj[:] = circles
    tmp = cache.with_name(cache.stem + ".tmp.npz")
    np.savez_compressed(tmp, images=images, circles=obj)
    tmp.replace(cache)  # never a half-written cache under the real name


def render_views(cam: CameraModel, n: int, seed: int, cache_dir: str | Path | None) -> tuple[np.ndarray, list[np.ndarray], list[dict]]:
    """``n`` sitl views from ``sample_training_views(cam, n, default_rng(seed))``.

    Returns images uint8 [n, H, W, 3], per-image in-view circles [k, 3] (u, v, r) in pixels,
    and the per-image meta (pose etc.; empty dicts when read from the cache, which stores
    only what training needs). Cached as ``views_seed{seed}_n{n}.npz`` for the default camera;
    a cache whose first views differ from a fresh render (the renderer changed) is re-rendered.
    """
    cache = _views_cache(cam, cache_dir, f"views_seed{seed}_n{n}.npz")
    if cache is not None and cache.exists():
        cached = _read_views(cache, n)
        if _cache_is_current(cached, render_views(cam, min(_CHECK_VIEWS, n), seed, None)):
            return cached
    images, meta = sample_training_views(cam, n, np.random.default_rng(seed))
    circles = [m["circles_px"] for m in meta]
    if cache is not None:
        _write_views(cache, images, circles)
    return images, circles, meta


def render_edge_views(cam: CameraModel, n: int, seed: int, cache_dir: str | Path | None,
                      margin_m: float = 3.0) -> tuple[np.ndarray, list[np.ndarray], list[dict]]:
    """``n`` views with the leader anywhere over the arena +- ``margin_m`` (random scenario,
    world, yaw 0 +- 0.3 rad, a few UAV shadows), so the arena's edge and outside are seen.

    Same return and cache convention as :func:`render_views` (``edge_seed{seed}_n{n}.npz``).
    """
    from sitl.camera import CameraPose, project_obstacles, render_camera
    from sitl.world import SCENARIOS, generate_worlds

    cache = _views_cache(cam, cache_dir, f"edge_seed{seed}_n{n}.npz")
    if cache is not None and cache.exists():
        cached = _read_views(cache, n)
        if _cache_is_current(cached, render_edge_views(cam, min(_CHECK_VIEWS, n), seed, None, margin_m)):
            return cached
    rng = np.random.default_rng(seed)
    names = ("sparse", "dense", "corridor", "empty")
    images = np.empty((n, cam.height_px, cam.width_px, 3), np.uint8)
    circles, meta = [], []
    for i in range(n):
        cfg = SCENARIOS[names[int(rng.integers(len(names)))]]
        obs, rad = generate_worlds(cfg, 1, rng).obstacles(0)
        c = np.array([rng.uniform(cfg.arena_north_m[0] - margin_m, cfg.arena_north_m[1] + margin_m),
                      rng.uniform(cfg.arena_east_m[0] - margin_m, cfg.arena_east_m[1] + margin_m)])
        pose = CameraPose(float(c[0]), float(c[1]), -cfg.altitude_m * rng.uniform(0.95, 1.05), float(rng.uniform(-0.3, 0.3)))
        shadows = c + rng.normal(0.0, 2.0, (int(rng.integers(0, 6)), 2))
        images[i] = render_camera(cam, pose, obs, rad, uav_ne_m=shadows, arena=cfg,
                                  texture_seed=int(rng.integers(1 << 31)), rng=rng)
        circ = project_obstacles(cam, pose, obs, rad)
        u, v, r = circ[:, 0], circ[:, 1], circ[:, 2]
        keep = (u + r > 0) & (u - r < cam.width_px) & (v + r > 0) & (v - r < cam.height_px)
        circles.append(circ[keep])
        meta.append({"pose": pose, "obstacle_ne_m": obs, "obstacle_radius_m": rad, "circles_px": circ[keep],
                     "scenario": cfg.name})
    if cache is not None:
        _write_views(cache, images, circles)
    return images, circles, meta


def dihedral(image: np.ndarray, circles: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Apply the k-th (0..7) flip/rotation of the square image to it and its circles [m, 3]."""
    s = image.shape[0]
    u, v = circles[:, 0].copy(), circles[:, 1].copy()
    img = image
    if k & 4:  # transpose (swap u and v)
        img = img.transpose(1, 0, 2)
        u, v = v, u
    if k & 1:  # horizontal flip
        img = img[:, ::-1]
        u = s - u
    if k & 2:  # vertical flip
        img = img[::-1]
        v = s - v
    return np.ascontiguousarray(img), np.stack((u, v, circles[:, 2]), axis=1)


def degrade(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random codec-like degradation of one uint8 image (each stage applied at random).

    The stages mimic what a low-SNR semantic reconstruction does to a frame: it loses fine
    detail (blur, down/up sampling through the 8x8 latent), gets blocky (JPEG), shifts and
    washes out colour (gain/offset, desaturation, contrast towards the mean) and is noisy.
    """
    x = image.astype(np.float32)
    if rng.random() < 0.6:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.4, 1.6)))
    if rng.random() < 0.3:
        f = int(rng.choice([2, 4]))
        small = cv2.resize(x, (x.shape[1] // f, x.shape[0] // f), interpolation=cv2.INTER_AREA)
        x = cv2.resize(small, (x.shape[1], x.shape[0]), interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        grey = x.mean(axis=2, keepdims=True)
        x = grey + rng.uniform(0.3, 1.0) * (x - grey)
    if rng.random() < 0.6:
        x = x * rng.uniform(0.8, 1.2, 3) + rng.uniform(-20, 20, 3)
    if rng.random() < 0.5:
        m = x.mean()
        x = m + rng.uniform(0.55, 1.0) * (x - m)
    if rng.random() < 0.5:
        x = x + rng.normal(0.0, rng.uniform(2.0, 16.0), x.shape)
    out = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    if rng.random() < 0.4:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(8, 60))])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out


class CodecChannel:
    """Leader encoder -> transport quantisation -> channel -> follower decoder, batched.

    The same path the SITL payload takes (the shim de-quantises, applies the channel at the
    receiver's SNR, and the follower decodes with the decoder of its channel kind).
    """

    def __init__(self, codec_path: str | Path):
        from comms.codec.semantic import load_codec  # the codec is optional for the detector

        self.path = str(codec_path)
        self.codec = load_codec(codec_path)
        self.manifest = self.codec.manifest
        self._receiver = {}
        for kind in ("awgn", "rayleigh"):
            names = [r.name for r in self.codec.config.receivers if r.channel == kind]
            if names:
                self._receiver[kind] = names[0]

    def reconstruct(self, images: np.ndarray, *, channel: str, snr_db: np.ndarray,
                    generator: torch.Generator) -> np.ndarray:
        """uint8 [B,H,W,3] -> reconstructions uint8 [B,H,W,3], one SNR per image."""
        from comms.channel import apply_channel_torch

        if channel not in self._receiver:
            raise ValueError(f"codec {self.path} has no decoder for channel {channel!r}; it has {sorted(self._receiver)}")
        sym = self.codec.encode(images)
        sym = self.codec.dequantize_payload(self.codec.quantize_payload(sym)).astype(np.float32)
        with torch.no_grad():
            y = apply_channel_torch(torch.from_numpy(sym), kind=channel,
                                    snr_db=torch.as_tensor(np.asarray(snr_db, np.float32)), generator=generator)
        return self.codec.decode(y.numpy(), receiver=self._receiver[channel])


def _degraded_copy(images: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([degrade(im, rng) for im in images])
