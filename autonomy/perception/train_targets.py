"""What the detector is trained towards and scored by: grid targets from the circles in view,
the objectness + box loss, and the precision / recall / centre-error metrics of detections
against the truth (validation, the manifest's quality floor, the shipped-detector test).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .detector import DetectorConfig, match_detections, split_ground_truth

__all__ = ["build_targets", "detection_loss", "evaluate_detections"]


def build_targets(circles: list[np.ndarray], cfg: DetectorConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-image circles -> (objectness [B,G,G], weight [B,G,G], box targets [B,3,G,G]).

    The cell holding a centre is the positive (offsets in cell units, log of r / prior);
    if two centres share a cell the larger disc wins. An obstacle whose centre is outside
    the image (cut by the border) gets weight 0 at its nearest in-image cell: whether to
    fire there is ambiguous, so neither answer is penalised.
    """
    g, s = cfg.grid_size, cfg.stride_px
    b = len(circles)
    obj = np.zeros((b, g, g), np.float32)
    weight = np.ones((b, g, g), np.float32)
    box = np.zeros((b, 3, g, g), np.float32)
    best_r = np.zeros((b, g, g), np.float32)
    for i, c in enumerate(circles):
        inside, cut = split_ground_truth(c, cfg.image_size_px)
        for u, v, r in cut:
            gx, gy = int(np.clip(u // s, 0, g - 1)), int(np.clip(v // s, 0, g - 1))
            weight[i, gy, gx] = 0.0
        for u, v, r in inside:
            gx, gy = int(u // s), int(v // s)
            if r <= best_r[i, gy, gx]:
                continue
            best_r[i, gy, gx] = r
            obj[i, gy, gx], weight[i, gy, gx] = 1.0, 1.0
            box[i, :, gy, gx] = (u / s - gx, v / s - gy, math.log(r / cfg.radius_prior_px))
    return torch.from_numpy(obj), torch.from_numpy(weight), torch.from_numpy(box)


def detection_loss(raw: torch.Tensor, obj: torch.Tensor, weight: torch.Tensor, box: torch.Tensor,
                   cfg: DetectorConfig, box_weight: float) -> tuple[torch.Tensor, dict]:
    """Objectness BCE over all weighted cells + smooth-L1 on offsets and log-radius at positives.

    Both terms are summed per image and averaged over the batch, so a crowded image weighs
    more than an empty one (it has more to get right).
    """
    b = raw.shape[0]
    l_obj = (F.binary_cross_entropy_with_logits(raw[:, 0], obj, reduction="none") * weight).sum() / b
    pos = obj > 0.5
    if pos.any():
        scale = 1.0 + 2.0 * 0.1
        off = torch.sigmoid(raw[:, 1:3]) * scale - 0.1  # same mapping as decode_grid
        pred = torch.cat((off, raw[:, 3:4]), dim=1).permute(0, 2, 3, 1)[pos]
        tgt = box.permute(0, 2, 3, 1)[pos]
        l_box = F.smooth_l1_loss(pred, tgt, beta=0.1, reduction="sum") / b
    else:
        l_box = raw.sum() * 0.0
    return l_obj + box_weight * l_box, {"obj": float(l_obj.detach()), "box": float(l_box.detach())}


def evaluate_detections(dets: list[np.ndarray], circles: list[np.ndarray], size_px: int) -> dict:
    """Precision, recall and centre/radius errors (pixels) of detections against in-view circles."""
    tp = fp = n_gt = 0
    du, dr = [], []
    for d, c in zip(dets, circles):
        inside, cut = split_ground_truth(c, size_px)
        res = match_detections(d, inside, cut)
        tp, fp, n_gt = tp + res.n_tp, fp + len(res.false_positive), n_gt + len(inside)
        if res.n_tp:
            di, gi = res.pairs[:, 0], res.pairs[:, 1]
            du.append(d[di, :2] - inside[gi, :2])
            dr.append(d[di, 2] - inside[gi, 2])
    du_a = np.concatenate(du) if du else np.zeros((0, 2))
    dr_a = np.concatenate(dr) if dr else np.zeros(0)
    dist = np.hypot(du_a[:, 0], du_a[:, 1])
    return {
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(n_gt, 1),
        "n_ground_truth": int(n_gt),
        "n_true_positive": int(tp),
        "n_false_positive": int(fp),
        "centre_error_mean_px": float(dist.mean()) if len(dist) else 0.0,
        "centre_error_p95_px": float(np.percentile(dist, 95)) if len(dist) else 0.0,
        "centre_error_std_px": float(np.sqrt(np.mean(du_a ** 2))) if len(du_a) else 0.0,
        "centre_bias_px": [float(x) for x in du_a.mean(axis=0)] if len(du_a) else [0.0, 0.0],
        "radius_error_std_px": float(np.sqrt(np.mean(dr_a ** 2))) if len(dr_a) else 0.0,
        "radius_bias_px": float(dr_a.mean()) if len(dr_a) else 0.0,
    }
