"""The follower's obstacle detector: config, network, decoding + NMS, matching, and the loader.

Owns the one-stage YOLO-style detector that runs on each decoded leader image (64x64 RGB):
a small conv backbone to a stride-4 grid (16x16 cells at 64x64), and per cell one
prediction: objectness logit, centre offset inside the cell (u, v) and log-radius. The
obstacles are discs seen from above, so a detection is a circle ``(u_px, v_px, r_px, score)``
rather than a box; NMS runs on the circles' bounding squares through ``cv2.dnn.NMSBoxes``.

Also owns :func:`match_detections` (Hungarian matching of detections to ground-truth
circles, used by the trainer, the evaluation and the tests alike) and :func:`load_detector`,
the one loader for ``models/detector.pt`` (verified by ``comms.codec.weights``). Training lives in
``autonomy/perception/train.py`` (+ ``train_data.py``, ``train_targets.py``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import torch
from torch import nn

from comms.dataclass_config import dataclass_from_mapping
from comms.codec.weights import WeightsError, load_weights

from .matching import match_to_truth

__all__ = [
    "DETECTOR_KIND",
    "DetectorConfig",
    "DetectorNet",
    "Detector",
    "MatchResult",
    "decode_grid",
    "nms_circles",
    "images_to_input",
    "match_detections",
    "split_ground_truth",
    "load_detector",
    "DEFAULT_DETECTOR_PATH",
]

DETECTOR_KIND = "detector"
DEFAULT_DETECTOR_PATH = Path(__file__).resolve().parents[2] / "models" / "detector.pt"
# Centre offsets are sigmoid * (1 + 2 * slack) - slack, so a target at a cell edge is reachable
# without saturating the sigmoid (YOLOv5's trick, smaller).
_OFFSET_SLACK = 0.1


@dataclass(frozen=True)
class DetectorConfig:
    """Shape and decoding of the detector (everything the loader needs to rebuild it)."""

    image_size_px: int = 64
    """Square input side; the sitl camera's default frame."""
    widths: tuple[int, int, int] = (16, 32, 64)
    """Channels of the stride-2, stride-2 and stride-4 stages; ~90 k parameters at the default."""
    stride_px: int = 4
    """Grid cell side. 4 px = 0.64 m at 5 m altitude: two obstacle centres (>= 1.4 m apart)
    never share a cell, and 16x16 cells keep the head cheap."""
    radius_prior_px: float = 4.0
    """Radius predicted at zero log-radius output; the obstacles are 3-6 px at 5 m."""
    score_threshold: float = 0.5
    """Objectness above which a cell becomes a detection (chosen on the validation set)."""
    nms_iou: float = 0.3
    """IoU of bounding squares above which the weaker of two detections is dropped."""
    max_detections: int = 32

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if len(self.widths) != 3 or min(self.widths) < 1:
            raise ValueError(f"widths needs three positive channel counts, got {self.widths}")
        if self.stride_px != 4:
            raise ValueError(f"stride_px must be 4 (the backbone downsamples twice), got {self.stride_px}")
        if self.image_size_px % self.stride_px or self.image_size_px < 16:
            raise ValueError(f"image_size_px must be a multiple of {self.stride_px} and >= 16, got {self.image_size_px}")
        if not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must be in (0, 1), got {self.score_threshold}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {self.nms_iou}")
        if not self.radius_prior_px > 0:
            raise ValueError(f"radius_prior_px must be positive, got {self.radius_prior_px}")
        if self.max_detections < 1:
            raise ValueError(f"max_detections must be >= 1, got {self.max_detections}")

    @property
    def grid_size(self) -> int:
        return self.image_size_px // self.stride_px

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DetectorConfig":
        return dataclass_from_mapping(cls, d, "detector config")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(c_out), nn.SiLU(inplace=True))


class DetectorNet(nn.Module):
    """[B, 3, S, S] in [0, 1] -> raw grid [B, 4, S/4, S/4]: (objectness logit, tx, ty, tr)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        w0, w1, w2 = cfg.widths
        self.body = nn.Sequential(
            _conv(3, w0, 2),            # 32x32
            _conv(w0, w1),
            _conv(w1, w2, 2),           # 16x16, stride 4
            _conv(w2, w2),
            _conv(w2, w2, dilation=2),  # receptive field ~35 px: a whole disc plus context
        )
        self.head = nn.Conv2d(w2, 4, 1)
        with torch.no_grad():
            # start at the positive rate (~3 of 256 cells) so early training is not swamped
            self.head.bias.copy_(torch.tensor([-4.5, 0.0, 0.0, 0.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(x - 0.5))


def images_to_input(images: np.ndarray | torch.Tensor, size_px: int = 64) -> torch.Tensor:
    """uint8 [B,H,W,3] / [H,W,3] (or float in [0,1]) -> float32 [B,3,H,W] in [0,1], checked."""
    if isinstance(images, torch.Tensor):
        images = images.detach().cpu().numpy()
    a = np.asarray(images)
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4 or a.shape[1:] != (size_px, size_px, 3):
        raise ValueError(f"images must be [B, {size_px}, {size_px}, 3] or [{size_px}, {size_px}, 3] RGB, "
                         f"channels last; got {a.shape}")
    if a.dtype == np.uint8:
        x = a.astype(np.float32) * (1.0 / 255.0)
    elif np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError("images contain NaN or infinite values")
        if a.size and (a.min() < -1e-6 or a.max() > 1.0 + 1e-6):
            raise ValueError(f"float images must lie in [0, 1] (got {a.min():.3g}..{a.max():.3g}); "
                             "pass uint8 0..255 or divide by 255")
        x = a.astype(np.float32)
    else:
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {a.dtype}")
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def decode_grid(raw: torch.Tensor, cfg: DetectorConfig) -> torch.Tensor:
    """Raw grid [B, 4, G, G] -> circles [B, G*G, 4] (u_px, v_px, r_px, score), every cell."""
    b, _, g, _ = raw.shape
    gy, gx = torch.meshgrid(torch.arange(g, dtype=raw.dtype), torch.arange(g, dtype=raw.dtype), indexing="ij")
    scale = 1.0 + 2.0 * _OFFSET_SLACK
    u = (gx + torch.sigmoid(raw[:, 1]) * scale - _OFFSET_SLACK) * cfg.stride_px
    v = (gy + torch.sigmoid(raw[:, 2]) * scale - _OFFSET_SLACK) * cfg.stride_px
    r = cfg.radius_prior_px * torch.exp(raw[:, 3].clamp(-3.0, 3.0))
    score = torch.sigmoid(raw[:, 0])
    return torch.stack((u, v, r, score), dim=-1).reshape(b, g * g, 4)


def nms_circles(circles: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Candidate circles [n, 4] (u, v, r, score) -> kept [m, 4], best score first."""
    keep = circles[circles[:, 3] >= cfg.score_threshold]
    if len(keep) == 0:
        return np.zeros((0, 4), np.float32)
    boxes = [[float(u - r), float(v - r), float(2 * r), float(2 * r)] for u, v, r, _ in keep]
    idx = cv2.dnn.NMSBoxes(boxes, keep[:, 3].astype(float).tolist(), cfg.score_threshold, cfg.nms_iou,
                           top_k=cfg.max_detections)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    out = keep[idx]
    return out[np.argsort(-out[:, 3], kind="stable")].astype(np.float32)


class Detector:
    """Inference wrapper: ``detect(image) -> [m, 4]`` of (u_px, v_px, r_px, score).

    Call ``torch.set_num_threads(1)`` in the process entry point: a 64x64 image is too small
    for threads to pay off, and the follower shares its CPU with the policy.
    """

    def __init__(self, cfg: DetectorConfig, net: DetectorNet | None = None, manifest: dict | None = None):
        self.config = cfg
        self.net = (net or DetectorNet(cfg)).eval()
        self.manifest = manifest or {}

    @torch.inference_mode()
    def detect_batch(self, images: np.ndarray | torch.Tensor) -> list[np.ndarray]:
        """Images [B,H,W,3] -> one [m_b, 4] array per image."""
        x = images_to_input(images, self.config.image_size_px)
        cand = decode_grid(self.net(x), self.config).numpy()
        return [nms_circles(c, self.config) for c in cand]

    def detect(self, image: np.ndarray | torch.Tensor) -> np.ndarray:
        """One image [H,W,3] uint8 (or float in [0,1]) -> detections [m, 4] float32."""
        a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
        if a.ndim != 3:
            raise ValueError(f"detect takes one image [H, W, 3]; got shape {a.shape} (use detect_batch for many)")
        return self.detect_batch(a)[0]

    def _codec_errors(self, channel: str, codec_kind: str | None) -> list[tuple[float, float, float]]:
        """(snr_db, centre std px, radius std px) measured on validation reconstructions."""
        rows = []
        for key, m in self.manifest.get("metrics", {}).items():
            parts = key.split("_")
            # keys look like validation_codec_mse_awgn_10dB
            if not (key.startswith("validation_codec_") and len(parts) == 5 and parts[-1].endswith("dB")):
                continue
            kind, ch, snr = "_".join(parts[1:3]), parts[3], float(parts[4][:-2])
            if ch == channel and (codec_kind is None or kind == codec_kind):
                rows.append((snr, float(m["centre_error_std_px"]), float(m["radius_error_std_px"])))
        if codec_kind is None and rows:
            # several codecs: keep the worse error per SNR (the follower may fly with either)
            best: dict[float, tuple[float, float, float]] = {}
            for r in rows:
                if r[0] not in best or r[1] > best[r[0]][1]:
                    best[r[0]] = r
            rows = list(best.values())
        return sorted(rows)

    def pixel_error_std_for(self, channel: str | None = None, snr_db: float | None = None, *,
                            codec_kind: str | None = None) -> tuple[float, float]:
        """Measured (centre error std per axis, radius error std) in pixels for images that
        crossed ``channel`` at ``snr_db`` through the codec (interpolated over the SNRs the
        manifest measured, clamped at its ends); ``channel=None`` = clean renders."""
        metrics = self.manifest.get("metrics", {})
        if channel is not None:
            rows = self._codec_errors(channel, codec_kind)
            if rows:
                snr = np.array([r[0] for r in rows])
                x = float(np.median(snr)) if snr_db is None else float(snr_db)
                return (float(np.interp(x, snr, [r[1] for r in rows])),
                        float(np.interp(x, snr, [r[2] for r in rows])))
        m = metrics.get("validation", {})
        return float(m.get("centre_error_std_px", 0.5)), float(m.get("radius_error_std_px", 0.5))

    @property
    def pixel_error_std(self) -> tuple[float, float]:
        """Measured (centre error std per axis, radius error std), pixels: the obstacle map's
        measurement noise. With codec metrics in the manifest it is the error on codec
        reconstructions at 10 dB, the worse of AWGN and Rayleigh (what a follower sees);
        otherwise the clean-render error. Prefer :meth:`pixel_error_std_for` when the link's
        channel and SNR are known."""
        per_channel = [self.pixel_error_std_for(ch, 10.0) for ch in ("awgn", "rayleigh")
                       if self._codec_errors(ch, None)]
        if per_channel:
            return max(c for c, _ in per_channel), max(r for _, r in per_channel)
        return self.pixel_error_std_for(None)

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def state_dicts(self) -> dict[str, dict]:
        return {"net": self.net.state_dict()}


@dataclass(frozen=True)
class MatchResult:
    """Detections matched to ground truth. Indices refer to the arrays given to the matcher."""

    pairs: np.ndarray
    """[t, 2] (detection index, ground-truth index) of the true positives."""
    false_positive: np.ndarray
    """[f] detection indices that match nothing (and do not lie on an ignored disc)."""
    missed: np.ndarray
    """[g - t] ground-truth indices left unmatched."""

    @property
    def n_tp(self) -> int:
        return len(self.pairs)


def match_detections(det_uvr: np.ndarray, gt_uvr: np.ndarray, ignore_uvr: np.ndarray | None = None) -> MatchResult:
    """Match detections [m, >=2] to ground-truth circles [g, 3] (u, v, r), one to one.

    A detection can match a true disc only if its centre lies inside that disc (distance
    < r): a looser gate would count a detection of the neighbour as a hit. Among those, the
    assignment minimises the total centre distance (Hungarian). Unmatched detections whose
    centre lies inside an ``ignore_uvr`` disc (obstacles cut by the image border, whose
    centre is outside the image) count as neither hits nor false positives.
    """
    det = np.asarray(det_uvr, np.float64).reshape(-1, np.shape(det_uvr)[-1] if np.size(det_uvr) else 4)
    gt = np.asarray(gt_uvr, np.float64).reshape(-1, 3)
    m, g = len(det), len(gt)
    pairs = match_to_truth(det, gt, gt[:, 2])
    unmatched_det = np.setdiff1d(np.arange(m), pairs[:, 0])
    if ignore_uvr is not None and len(unmatched_det):
        ign = np.asarray(ignore_uvr, np.float64).reshape(-1, 3)
        if len(ign):
            dd = np.hypot(det[unmatched_det, None, 0] - ign[None, :, 0], det[unmatched_det, None, 1] - ign[None, :, 1])
            unmatched_det = unmatched_det[~np.any(dd < ign[None, :, 2], axis=1)]
    missed = np.setdiff1d(np.arange(g), pairs[:, 1])
    return MatchResult(pairs=pairs, false_positive=unmatched_det.astype(np.int64), missed=missed.astype(np.int64))


def split_ground_truth(circles_px: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Split in-view circles [k, 3] into (centre inside the image, cut by the border)."""
    c = np.asarray(circles_px, np.float64).reshape(-1, 3)
    inside = (c[:, 0] >= 0) & (c[:, 0] < size_px) & (c[:, 1] >= 0) & (c[:, 1] < size_px)
    return c[inside], c[~inside]


def load_detector(path: str | Path = DEFAULT_DETECTOR_PATH, *, expect: Mapping[str, Any] | None = None) -> Detector:
    """Load the shipped detector (``models/detector.pt``), verified by ``comms.codec.weights``.

    ``expect`` maps config fields to required values (e.g. ``{"image_size_px": 64}``).
    Raises :class:`~comms.codec.weights.WeightsError` on a missing, corrupt or mismatched file.
    """
    path = Path(path)
    built: dict[str, DetectorConfig] = {}

    def check(config: dict):
        cfg = DetectorConfig.from_dict(config["detector"])
        for key, want in (expect or {}).items():
            if not hasattr(cfg, key):
                raise ValueError(f"expect names unknown detector field {key!r}")
            got = getattr(cfg, key)
            if (list(got) if isinstance(got, tuple) else got) != (list(want) if isinstance(want, tuple) else want):
                return f"{key} is {got!r}, expected {want!r}"
        built["cfg"] = cfg
        return True

    state, manifest = load_weights(path, kind=DETECTOR_KIND, config_check=check)
    cfg = built["cfg"]
    net = DetectorNet(cfg)
    try:
        net.load_state_dict(state["net"])
    except (KeyError, RuntimeError) as e:
        raise WeightsError(f"{path}: tensors do not fit the detector its config describes ({e}); "
                           "retrain with the manifest's command") from None
    return Detector(cfg, net, manifest)
