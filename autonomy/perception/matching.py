"""The one matcher of predictions (detections, map tracks) to the truth, one to one.

Owns :func:`match_to_truth`: a prediction may match a true obstacle only inside a gate (the
obstacle's own radius in the image, or a fixed distance on the map), and among the pairs the
gate allows the assignment minimises the total centre distance (Hungarian). The detector's
scoring (:func:`autonomy.perception.detector.match_detections`), ``perception-eval``'s map
metrics and the launcher's per-follower map recall all call it.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["match_to_truth"]


def match_to_truth(pred_xy: np.ndarray, true_xy: np.ndarray, gate: float | np.ndarray) -> np.ndarray:
    """Pairs ``[P, 2]`` (prediction index, truth index), one to one.

    ``pred_xy [m, >=2]`` and ``true_xy [g, >=2]`` (the first two columns are the centre);
    ``gate`` a distance, or one per truth ``[g]``: a pair is allowed only if the centres are
    nearer than it."""
    p, t = np.asarray(pred_xy, np.float64), np.asarray(true_xy, np.float64)
    if not len(p) or not len(t):
        return np.zeros((0, 2), np.int64)
    p, t = p.reshape(len(p), -1), t.reshape(len(t), -1)
    d = np.hypot(p[:, None, 0] - t[None, :, 0], p[:, None, 1] - t[None, :, 1])
    ok = d < np.broadcast_to(np.asarray(gate, np.float64), (len(t),))[None, :]
    rows, cols = linear_sum_assignment(np.where(ok, d, 1e6))
    keep = ok[rows, cols]
    return np.stack((rows[keep], cols[keep]), axis=1).astype(np.int64)
