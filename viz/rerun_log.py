"""Every Rerun call of the project: one :class:`RunLogger` per process, one recording id per run.

Domain code never logs; entry points build a RunLogger and hand plain arrays to it.
Entity paths (ARCHITECTURE.md): ``world/obstacles``, ``world/target``, ``world/uav/<i>``
(+ ``/trail``, ``/velocity``), ``world/formation``, ``leader/camera``, ``uav/<i>/decoded``
(+ ``/detections``), ``uav/<i>/obstacle_map`` (tracks with 2-sigma covariance ellipses),
``comms/<name>``, ``policy/<i>/<name>``, ``summary/<name>``. Timeline: ``sim_time``
(seconds). The world frame is NED (x north, y east, z down), as MAVLink.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

__all__ = ["APPLICATION_ID", "RunLogger", "blueprint", "covariance_ellipse"]

APPLICATION_ID = "semanticbc_swarm"
_TRAIL_POINTS = 400


def blueprint(n_uavs: int) -> rrb.Blueprint:
    """The default layout: 3-D world, leader camera, followers' decoded images and maps, plots."""
    followers = [f"uav/{i}" for i in range(1, n_uavs)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # the obstacle maps live under uav/<i>/ (one per follower) but are drawn in the world
                rrb.Spatial3DView(name="world", origin="/", contents=["+ world/**", "+ uav/*/obstacle_map/**"]),
                rrb.TimeSeriesView(name="formation & safety", origin="summary"),
                row_shares=[3, 1]),
            rrb.Vertical(
                rrb.Spatial2DView(name="leader camera", origin="leader/camera"),
                rrb.Tabs(*[rrb.Spatial2DView(name=f"{p} decoded", origin=f"{p}/decoded") for p in followers[:8]])
                if followers else rrb.Spatial2DView(name="decoded", origin="uav"),
                rrb.Tabs(rrb.TimeSeriesView(name="comms", origin="comms"),
                         rrb.TimeSeriesView(name="policy", origin="policy")),
            ),
            column_shares=[3, 2]),
        collapse_panels=True)


def covariance_ellipse(centre_ne: np.ndarray, cov_ne: np.ndarray, *, sigma: float = 2.0, n: int = 32) -> np.ndarray:
    """Points [n+1, 2] of the ``sigma`` ellipse of a 2-D covariance (closed)."""
    vals, vecs = np.linalg.eigh(0.5 * (cov_ne + cov_ne.T))
    vals = np.maximum(vals, 0.0)
    t = np.linspace(0, 2 * np.pi, n + 1)
    circle = np.stack((np.cos(t), np.sin(t)), axis=-1)
    return centre_ne + sigma * (circle * np.sqrt(vals)) @ vecs.T


class RunLogger:
    """Logs one process's view of a run to ``<path>.rrd`` (and/or a viewer via ``connect``)."""

    def __init__(self, *, recording_id: str, process: str, path: str | Path | None = None,
                 n_uavs: int | None = None, connect: str | None = None) -> None:
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.process = process
        self.path = Path(path) if path else None
        bp = blueprint(n_uavs) if n_uavs else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.path), default_blueprint=bp)
        elif connect:
            self.rec.connect_grpc(connect, default_blueprint=bp)
        self.rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)  # NED for world/ and uav/ alike
        self._trails: dict[int, list] = {}

    def time(self, t_s: float) -> None:
        self.rec.set_time("sim_time", duration=float(t_s))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()

    # ---- world --------------------------------------------------------------------------

    def world(self, *, obstacle_ne_m: np.ndarray, obstacle_radius_m: np.ndarray, target_ne_m: np.ndarray,
              altitude_m: float, arena_north_m: tuple[float, float], arena_east_m: tuple[float, float]) -> None:
        z = -altitude_m
        # vertical cylinders from the ground (z = 0) to a bit above the flight altitude
        centres = np.column_stack((obstacle_ne_m, np.full(len(obstacle_ne_m), 0.6 * z)))
        self.rec.log("world/obstacles", rr.Cylinders3D(lengths=np.full(len(centres), 1.2 * altitude_m),
                                                      radii=obstacle_radius_m, centers=centres,
                                                      colors=[150, 70, 50]), static=True)
        self.rec.log("world/target", rr.Points3D([[target_ne_m[0], target_ne_m[1], z]], radii=0.3,
                                                 colors=[40, 200, 60], labels=["target"]), static=True)
        (n0, n1), (e0, e1) = arena_north_m, arena_east_m
        box = [[n0, e0, 0], [n1, e0, 0], [n1, e1, 0], [n0, e1, 0], [n0, e0, 0]]
        self.rec.log("world/arena", rr.LineStrips3D([box], colors=[120, 120, 120]), static=True)

    def vehicles(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray | None = None, *,
                 ids: Iterable[int] | None = None, collided: np.ndarray | None = None) -> None:
        pos = np.asarray(pos_ned_m, np.float64)
        ids = list(range(len(pos))) if ids is None else list(ids)
        for k, i in enumerate(ids):
            colour = [230, 40, 40] if collided is not None and collided[k] else ([240, 200, 40] if i == 0 else [60, 140, 230])
            self.rec.log(f"world/uav/{i}", rr.Points3D([pos[k]], radii=0.12, colors=[colour], labels=[f"uav {i}"]))
            trail = self._trails.setdefault(i, [])
            trail.append(pos[k].tolist())
            del trail[:-_TRAIL_POINTS]
            if len(trail) > 1:
                self.rec.log(f"world/uav/{i}/trail", rr.LineStrips3D([trail], colors=[colour], radii=0.02))
            if vel_ned_m_s is not None:
                self.rec.log(f"world/uav/{i}/velocity", rr.Arrows3D(origins=[pos[k]], vectors=[vel_ned_m_s[k]],
                                                                    colors=[colour]))

    def formation(self, template_ne_m: np.ndarray, centre_ne_m: np.ndarray, altitude_m: float) -> None:
        pts = np.column_stack((template_ne_m + centre_ne_m, np.full(len(template_ne_m), -altitude_m)))
        self.rec.log("world/formation", rr.Points3D(pts, radii=0.06, colors=[200, 200, 200]))

    # ---- perception -----------------------------------------------------------------------

    def camera(self, image_rgb: np.ndarray) -> None:
        self.rec.log("leader/camera", rr.Image(image_rgb))

    def decoded(self, uav: int, image_rgb: np.ndarray, detections_uvrs: np.ndarray | None = None) -> None:
        self.rec.log(f"uav/{uav}/decoded", rr.Image(image_rgb))
        if detections_uvrs is not None:
            d = np.asarray(detections_uvrs).reshape(-1, 4)
            self.rec.log(f"uav/{uav}/decoded/detections",
                         rr.Ellipses2D(centers=d[:, :2], half_sizes=np.repeat(d[:, 2:3], 2, axis=1),
                                       labels=[f"{s:.2f}" for s in d[:, 3]], colors=[255, 60, 255]))

    def obstacle_map(self, uav: int, *, ne_m: np.ndarray, radius_m: np.ndarray, cov_ne: np.ndarray,
                     track_ids: list[int], altitude_m: float, confidence: np.ndarray) -> None:
        z = -altitude_m
        if len(ne_m) == 0:
            self.rec.log(f"uav/{uav}/obstacle_map", rr.Clear(recursive=True))
            return
        pts = np.column_stack((ne_m, np.full(len(ne_m), z)))
        self.rec.log(f"uav/{uav}/obstacle_map", rr.Points3D(pts, radii=np.asarray(radius_m) * 0.3,
                                                           labels=[f"#{t} {c:.2f}" for t, c in zip(track_ids, confidence)],
                                                           colors=[255, 60, 255]))
        ellipses = [np.column_stack((covariance_ellipse(c, P), np.full(33, z))) for c, P in zip(ne_m, cov_ne)]
        self.rec.log(f"uav/{uav}/obstacle_map/covariance", rr.LineStrips3D(ellipses, colors=[255, 60, 255], radii=0.01))

    # ---- numbers --------------------------------------------------------------------------

    def scalars(self, prefix: str, values: dict[str, float]) -> None:
        for k, v in values.items():
            if v is not None and np.isfinite(v):
                self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))

    def text(self, path: str, message: str, *, level: str = "INFO") -> None:
        self.rec.log(path, rr.TextLog(message, level=level))
