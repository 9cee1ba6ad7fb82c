"""The leader views the semantic codec is trained and evaluated on, and the ``codec-train`` /
``codec-eval`` entry points that hand them to ``comms.codec`` (which imports no simulator).

It wires ``sitl`` and ``comms`` together, so it lives above both (ARCHITECTURE.md), here.

``render_views`` is ``comms.codec.evaluate.ViewSource``: ``n`` renders of
:func:`sitl.camera.sample_training_views` from random seeded scenarios, at the codec's image size.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sitl.camera import CameraModel, sample_training_views

__all__ = ["render_views", "train_main", "eval_main"]


def render_views(n: int, rng: np.random.Generator, *, width_px: int = 64, height_px: int = 64,
                 scenario_names: Sequence[str] = ("sparse", "dense", "corridor", "empty")) -> np.ndarray:
    """``n`` leader views ``uint8 [n, height_px, width_px, 3]`` drawn from ``rng``."""
    cam = CameraModel(width_px=width_px, height_px=height_px)
    return sample_training_views(cam, n, rng, scenario_names=tuple(scenario_names))[0]


def train_main(argv: list[str] | None = None) -> int:
    """``codec-train``: ``comms.codec.train.main`` on the simulator's views."""
    from comms.codec.train import main

    return main(argv, views=render_views)


def eval_main(argv: list[str] | None = None) -> int:
    """``codec-eval``: ``comms.codec.evaluate.main`` on the simulator's views."""
    from comms.codec.evaluate import main

    return main(argv, views=render_views)
