"""Benchmark of the follower's perception step: detect ms per image and obstacle-map update us.

Prints figures only (tests never assert on time). One torch thread, as on the follower:
``.venv/bin/python bench/bench_perception.py [--detector models/detector.pt] [--n 200]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from autonomy.perception.detector import DEFAULT_DETECTOR_PATH, load_detector
from autonomy.perception.localise import localise, measurement_cov
from autonomy.perception.obstacle_map import ObstacleMap
from sitl.camera import CameraModel, CameraPose, footprint_corners_ne, render_camera, sample_training_views
from sitl.world import SCENARIOS, generate_worlds

__all__ = ["main"]


def _percentiles(x_s: list[float], scale: float) -> str:
    a = np.asarray(x_s) * scale
    return f"median {np.median(a):.3f}  p95 {np.percentile(a, 95):.3f}  mean {a.mean():.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", default=str(DEFAULT_DETECTOR_PATH))
    ap.add_argument("--n", type=int, default=200, help="images to time")
    ap.add_argument("--quick", action="store_true", help="smoke run: 12 images, 5 map frames")
    args = ap.parse_args(argv)
    if args.quick:
        args.n = 12
    torch.set_num_threads(1)
    cam = CameraModel()
    det = load_detector(args.detector)
    images, _ = sample_training_views(cam, args.n, np.random.default_rng(4004), scenario_names=("dense", "sparse", "corridor"))
    for im in images[:10]:  # warm-up: first calls allocate
        det.detect(im)
    t_det = []
    for im in images:
        t0 = time.perf_counter()
        det.detect(im)
        t_det.append(time.perf_counter() - t0)
    # the map on one flight over a dense world (2 Hz frames, 1 m/s), as a follower sees it
    rng = np.random.default_rng(5005)
    cfg = SCENARIOS["dense"]
    obs, rad = generate_worlds(cfg, 1, rng).obstacles(0)
    frames = []
    for k in range(5 if args.quick else 40):
        pose = CameraPose(0.5 * k, 2.0 * np.sin(0.2 * k), -cfg.altitude_m, 0.0)
        frames.append((pose, det.detect(render_camera(cam, pose, obs, rad, arena=cfg, rng=rng))))
    omap = ObstacleMap()
    sigma_c, sigma_r = det.pixel_error_std
    t_loc, t_map, n_obs = [], [], []
    for k, (pose, dets) in enumerate(frames):
        t1 = time.perf_counter()
        o = localise(dets, cam, pose)
        R = measurement_cov(cam, pose, centre_std_px=sigma_c, radius_std_px=sigma_r)
        t2 = time.perf_counter()
        omap.update(o, 0.5 * k, R, footprint_ne_m=footprint_corners_ne(cam, pose))
        t3 = time.perf_counter()
        t_loc.append(t2 - t1)
        t_map.append(t3 - t2)
        n_obs.append(len(dets))
    print(f"detector: {det.n_parameters} parameters, torch threads {torch.get_num_threads()}")
    print(f"detect      [ms]: {_percentiles(t_det, 1e3)}")
    print(f"localise    [us]: {_percentiles(t_loc, 1e6)}")
    print(f"map.update  [us]: {_percentiles(t_map, 1e6)}  (mean {np.mean(n_obs):.1f} detections/frame, "
          f"{len(omap)} tracks at the end)")
    t = []
    for k in range(200):
        t0 = time.perf_counter()
        omap.predict(20.0 + 0.5 * k)
        t.append(time.perf_counter() - t0)
    print(f"map.predict [us]: {_percentiles(t, 1e6)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
