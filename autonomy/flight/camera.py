"""The leader's camera sources: frames over the autopilot link (SITL), a folder of images, or cv2.

Each source has ``feed(msg)`` (every autopilot message passes through it) and ``take()`` (the
newest :class:`Frame`, or None); :func:`make_camera` picks one from ``--camera``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sitl.camera import CameraPose, read_png_pose

from .config import AgentError

__all__ = ["Frame", "MavlinkCamera", "FolderCamera", "VideoCamera", "make_camera"]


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
                if not data or _png_too_large(data):
                    self.dropped += 1  # nothing to decode (cv2 raises), or a size to allocate before reading
                    return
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


MAX_FRAME_PIXELS = 4096 * 4096


def _png_too_large(data: bytes) -> bool:
    """A PNG that asks cv2 to allocate more than it holds: a header declaring more than
    :data:`MAX_FRAME_PIXELS`, or any chunk declaring more bytes than the buffer has left (OpenCV's
    PNG reader allocates a chunk's declared length before reading it: a 970-byte frame whose
    tEXt chunk declared 4 278 190 165 bytes took 4.1 GB; found by tests/fuzz_cov). Anything that
    is not a PNG is left to cv2 (it refuses it)."""
    if len(data) < 8 or data[:8] != b"\x89PNG\r\n\x1a\n":
        return False
    i = 8
    while i + 8 <= len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        kind = data[i + 4:i + 8]
        if n > len(data) - i - 12:
            return True
        if kind == b"IHDR" and n >= 8:
            w, h = int.from_bytes(data[i + 8:i + 12], "big"), int.from_bytes(data[i + 12:i + 16], "big")
            if w * h > MAX_FRAME_PIXELS:
                return True
        if kind == b"IEND":
            break
        i += 12 + n
    return False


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
