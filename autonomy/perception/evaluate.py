"""Evaluation of perception (``perception-eval``): raw detections against SNR, and the EKF map over time.

Owns the measured perception error that the rest of the team builds on:

- **Raw detections** on seeded sitl views, clean, with the synthetic codec-like degradation,
  and (with ``--codec``) reconstructed through the shipped codec over AWGN and Rayleigh at
  an SNR grid: precision, recall, and position / radius error in metres (mean, 95th
  percentile, per-axis RMS) after localisation through the camera model.
- **The obstacle map over time**: seeded leader flights over the scenarios, frames at a
  fixed rate, a share of payloads lost; per frame the map's precision / recall against the
  obstacles seen so far and its position error, next to the raw detections' error.
- Writes ``models/perception_error.json`` (the policy's perception error model), PNG plots
  under ``docs/img/`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from sitl.camera import (CameraModel, CameraPose, footprint_corners_ne, project_obstacles, render_camera,
                         sample_training_views)
from sitl.world import SCENARIOS, generate_worlds

from .detector import DEFAULT_DETECTOR_PATH, Detector, load_detector, match_detections, split_ground_truth
from .localise import localise, measurement_cov, points_in_footprint
from .matching import match_to_truth
from .obstacle_map import ObstacleMap, ObstacleMapConfig
from .train_data import CodecChannel, degrade, render_edge_views

__all__ = [
    "Condition",
    "ground_truth_in_image",
    "raw_metrics",
    "map_flight",
    "run_map_flights",
    "summarise_map",
    "MAP_SCENES",
    "evaluate",
    "main",
]


class Condition:
    """How a follower's image is produced from the leader's render: clean, degraded or codec."""

    def __init__(self, name: str, *, channel: str | None = None, snr_db: float | None = None):
        """``name`` is 'clean', 'degraded' or a codec kind ('codec_ppo', 'codec_mse')."""
        self.name, self.channel, self.snr_db = name, channel, snr_db

    @property
    def label(self) -> str:
        return self.name if self.channel is None else f"{self.name} {self.channel} {self.snr_db:g} dB"

    def apply(self, images: np.ndarray, rng: np.random.Generator, codecs: dict[str, CodecChannel],
              gen: torch.Generator) -> np.ndarray:
        if self.name == "clean":
            return images
        if self.name == "degraded":
            return np.stack([degrade(im, rng) for im in images])
        return codecs[self.name].reconstruct(images, channel=self.channel, snr_db=np.full(len(images), self.snr_db),
                                             generator=gen)

    def to_dict(self) -> dict:
        return {"name": self.name, "channel": self.channel, "snr_db": self.snr_db}



def _repo_relative(path) -> str:
    """A path as the repository names it (no machine paths in shipped files)."""
    from pathlib import Path
    p = Path(path)
    root = Path(__file__).resolve().parents[2]
    try:
        return str(p.resolve().relative_to(root))
    except ValueError:
        return str(path)

def ground_truth_in_image(cam: CameraModel, pose: CameraPose, obs_ne_m: np.ndarray, obs_r_m: np.ndarray):
    """(circles with centre in the image [g,3], their ne [g,2] and radius [g], border-cut circles [c,3])."""
    circles = project_obstacles(cam, pose, obs_ne_m, obs_r_m)
    u, v, r = circles[:, 0], circles[:, 1], circles[:, 2]
    in_view = (u + r > 0) & (u - r < cam.width_px) & (v + r > 0) & (v - r < cam.height_px)
    inside = in_view & (u >= 0) & (u < cam.width_px) & (v >= 0) & (v < cam.height_px)
    return circles[inside], np.asarray(obs_ne_m)[inside], np.asarray(obs_r_m)[inside], circles[in_view & ~inside]


def raw_metrics(detector: Detector, cam: CameraModel, images: np.ndarray, meta: list[dict]) -> dict:
    """Precision, recall and metric errors of raw detections on ``images`` (poses in ``meta``)."""
    dets = detector.detect_batch(images)
    tp = fp = n_gt = 0
    dne, dr = [], []
    for d, m in zip(dets, meta):
        circ, ne, rad, cut = ground_truth_in_image(cam, m["pose"], m["obstacle_ne_m"], m["obstacle_radius_m"])
        res = match_detections(d, circ, cut)
        tp, fp, n_gt = tp + res.n_tp, fp + len(res.false_positive), n_gt + len(circ)
        if res.n_tp:
            est_ne, est_r, _ = localise(d[res.pairs[:, 0]], cam, m["pose"])
            dne.append(est_ne - ne[res.pairs[:, 1]])
            dr.append(est_r - rad[res.pairs[:, 1]])
    e = np.concatenate(dne) if dne else np.zeros((0, 2))
    er = np.concatenate(dr) if dr else np.zeros(0)
    dist = np.hypot(e[:, 0], e[:, 1])
    n_det = tp + fp
    return {
        "n_images": len(images), "n_ground_truth": int(n_gt), "n_detections": int(n_det),
        "precision": tp / max(n_det, 1), "recall": tp / max(n_gt, 1),
        "miss_rate": 1.0 - tp / max(n_gt, 1),
        "false_positive_rate": fp / max(n_det, 1),
        "false_positives_per_image": fp / max(len(images), 1),
        "position_error_mean_m": float(dist.mean()) if len(dist) else float("nan"),
        "position_error_p95_m": float(np.percentile(dist, 95)) if len(dist) else float("nan"),
        "position_error_std_m": float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan"),
        "radius_error_std_m": float(np.sqrt(np.mean(er ** 2))) if len(er) else float("nan"),
        "radius_bias_m": float(er.mean()) if len(er) else float("nan"),
    }


def map_flight(detector: Detector, cam: CameraModel, scenario: str, seed: int, cond: Condition,
               codecs: dict[str, CodecChannel], *, frame_rate_hz: float = 2.0, speed_m_s: float = 1.0,
               loss_prob: float = 0.2, map_config: ObstacleMapConfig | None = None,
               pixel_std: tuple[float, float] | None = None) -> list[dict]:
    """One seeded leader flight from start to target; per-frame map and raw-detection metrics.

    The leader weaves east-west (amplitude 2 m) so that obstacles enter and leave the
    footprint; each frame is lost with ``loss_prob`` (the map only predicts then).
    """
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    cfg = SCENARIOS[scenario]
    world = generate_worlds(cfg, 1, rng)
    obs, rad = world.obstacles(0)
    start, target = np.asarray(cfg.start_ne_m, float), world.target_ne_m[0]
    n_frames = int(np.linalg.norm(target - start) / speed_m_s * frame_rate_hz)
    texture = int(rng.integers(1 << 31))
    cmap = ObstacleMap(map_config or ObstacleMapConfig())
    sigma_c, sigma_r = pixel_std or detector.pixel_error_std
    seen = np.zeros(len(obs), bool)
    rows = []
    for k in range(n_frames):
        t = k / frame_rate_hz
        p = start + (target - start) * (k / max(n_frames - 1, 1)) + np.array([0.0, 2.0 * np.sin(0.35 * t)])
        pose = CameraPose(float(p[0]), float(p[1]), -cfg.altitude_m, 0.0)
        corners = footprint_corners_ne(cam, pose)
        img = render_camera(cam, pose, obs, rad, arena=cfg, texture_seed=texture, rng=rng)
        lost = rng.random() < loss_prob
        if not lost and len(obs):
            # the map can know an obstacle once a received frame held its centre
            seen |= points_in_footprint(obs, corners)
        raw_err = []
        if lost:
            cmap.predict(t)
        else:
            img = cond.apply(img[None], rng, codecs, gen)[0]
            dets = detector.detect(img)
            ne, r_m, score = localise(dets, cam, pose)
            cmap.update((ne, r_m, score), t, measurement_cov(cam, pose, centre_std_px=sigma_c, radius_std_px=sigma_r),
                        footprint_ne_m=corners)
            circ, gt_ne, _, cut = ground_truth_in_image(cam, pose, obs, rad)
            res = match_detections(dets, circ, cut)
            if res.n_tp:
                raw_err = list(np.hypot(*(ne[res.pairs[:, 0]] - gt_ne[res.pairs[:, 1]]).T))
        tracks = cmap.tracks()
        tne = np.array([tr.ne_m for tr in tracks]).reshape(-1, 2)
        pairs = match_to_truth(tne, obs[seen], rad[seen])  # the track's centre inside the true disc
        err = np.hypot(*(tne[pairs[:, 0]] - obs[seen][pairs[:, 1]]).T) if len(pairs) else np.zeros(0)
        rows.append({"t_s": t, "lost": bool(lost), "n_tracks": len(tracks), "n_seen": int(seen.sum()),
                     "n_matched": int(len(pairs)), "map_errors_m": err.tolist(), "raw_errors_m": raw_err})
    return rows


MAP_SCENES = ("sparse", "dense", "corridor")
"""The scenes of the seeded map flights, in turn."""


def run_map_flights(detector: Detector, cam: CameraModel, cond, codecs: dict[str, CodecChannel], raw: dict, *,
                flights: int, seed: int, loss_prob: float) -> tuple[list[list[dict]], dict]:
    """``flights`` seeded map flights under ``cond`` (anything with Condition's ``apply``), the
    map's measurement noise taken from the condition's measured raw error ``raw`` (as the
    follower would); returns the runs and their summary (``summarise_map`` plus the noise)."""
    mpp = cam.metres_per_pixel(5.0)
    # no matched detections (nan) -> a wide 2 px: the map then leans on nothing it cannot trust
    pix = tuple(float(np.clip(np.nan_to_num(raw[k] / mpp, nan=2.0), 0.2, None))
                for k in ("position_error_std_m", "radius_error_std_m"))
    runs = [map_flight(detector, cam, MAP_SCENES[i % len(MAP_SCENES)], seed + 100 + i, cond, codecs,
                       loss_prob=loss_prob, pixel_std=pix) for i in range(flights)]
    return runs, {**summarise_map(runs), "measurement_std_px": list(pix), "loss_prob": loss_prob}


def summarise_map(runs: list[list[dict]]) -> dict:
    rows = [r for run in runs for r in run]
    last = [run[-1] for run in runs]
    map_err = np.array([e for r in rows for e in r["map_errors_m"]])
    raw_err = np.array([e for r in rows for e in r["raw_errors_m"]])
    final_err = np.array([e for r in last for e in r["map_errors_m"]])
    tracks = sum(r["n_tracks"] for r in last)
    return {
        "flights": len(runs), "frames": len(rows), "lost_frames": int(sum(r["lost"] for r in rows)),
        "final_precision": sum(r["n_matched"] for r in last) / max(tracks, 1),
        "final_recall": sum(r["n_matched"] for r in last) / max(sum(r["n_seen"] for r in last), 1),
        "final_position_error_mean_m": float(final_err.mean()) if len(final_err) else float("nan"),
        "final_position_error_p95_m": float(np.percentile(final_err, 95)) if len(final_err) else float("nan"),
        "map_position_error_mean_m": float(map_err.mean()) if len(map_err) else float("nan"),
        "map_position_error_p95_m": float(np.percentile(map_err, 95)) if len(map_err) else float("nan"),
        "raw_position_error_mean_m": float(raw_err.mean()) if len(raw_err) else float("nan"),
        "raw_position_error_p95_m": float(np.percentile(raw_err, 95)) if len(raw_err) else float("nan"),
    }


def _plots(raw: list[dict], map_runs: dict[str, list[list[dict]]], img_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img_dir.mkdir(parents=True, exist_ok=True)
    written = []
    codec_rows = [r for r in raw if r["condition"]["channel"]]
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    kinds = sorted({r["condition"]["name"] for r in codec_rows})
    for kind in kinds:
        for ch, style in (("awgn", "-o"), ("rayleigh", "--s")):
            rows = sorted((r for r in codec_rows if r["condition"]["channel"] == ch and r["condition"]["name"] == kind),
                          key=lambda r: r["condition"]["snr_db"])
            if not rows:
                continue
            snr = [r["condition"]["snr_db"] for r in rows]
            lab = f"{kind.replace('codec_', '')} {ch}"
            line, = axes[0].plot(snr, [r["recall"] for r in rows], style, label=f"recall {lab}")
            axes[0].plot(snr, [r["precision"] for r in rows], style, color=line.get_color(), alpha=0.45,
                         label=f"precision {lab}")
            axes[1].plot(snr, [r["position_error_mean_m"] for r in rows], style, color=line.get_color(), label=f"mean {lab}")
            axes[2].plot(snr, [r["position_error_p95_m"] for r in rows], style, color=line.get_color(), label=f"p95 {lab}")
    for r in raw:
        if r["condition"]["channel"] is None:
            ls = ":" if r["condition"]["name"] == "clean" else "-."
            axes[0].axhline(r["recall"], color="grey", ls=ls, lw=1, label=f"recall {r['condition']['name']}")
            axes[1].axhline(r["position_error_mean_m"], color="grey", ls=ls, lw=1, label=f"mean {r['condition']['name']}")
            axes[2].axhline(r["position_error_p95_m"], color="grey", ls=ls, lw=1, label=f"p95 {r['condition']['name']}")
    axes[0].set(xlabel="SNR Es/N0 [dB]", ylabel="rate", title="raw detections: recall (precision faint)", ylim=(0, 1.02))
    axes[1].set(xlabel="SNR Es/N0 [dB]", ylabel="position error [m]", title="raw detections: mean position error")
    axes[2].set(xlabel="SNR Es/N0 [dB]", ylabel="position error [m]", title="raw detections: p95 position error")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    p = img_dir / "perception_vs_snr.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, runs in map_runs.items():
        n = min(len(r) for r in runs)
        t = np.array([r["t_s"] for r in runs[0][:n]])
        mean_err = [np.mean([e for run in runs for e in run[k]["map_errors_m"]] or [np.nan]) for k in range(n)]
        raw_err = [np.mean([e for run in runs for e in run[k]["raw_errors_m"]] or [np.nan]) for k in range(n)]
        recall = [sum(run[k]["n_matched"] for run in runs) / max(sum(run[k]["n_seen"] for run in runs), 1) for k in range(n)]
        line, = axes[0].plot(t, mean_err, label=f"map {name}")
        axes[0].plot(t, raw_err, ".", color=line.get_color(), alpha=0.5, label=f"raw detections {name}")
        axes[1].plot(t, recall, color=line.get_color(), label=name)
    axes[0].set(xlabel="time [s]", ylabel="mean position error [m]", title="obstacle map vs raw detections")
    axes[1].set(xlabel="time [s]", ylabel="recall of obstacles seen so far", title="obstacle map recall", ylim=(0, 1.02))
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    p = img_dir / "obstacle_map_over_time.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))
    return written


def _example_figure(detector: Detector, images: np.ndarray, conds: list[Condition], codecs, img_dir: Path) -> str:
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(images), len(conds), figsize=(2.2 * len(conds), 2.3 * len(images)), squeeze=False)
    for j, cond in enumerate(conds):
        out = cond.apply(images, np.random.default_rng(j), codecs, torch.Generator().manual_seed(j))
        for i, im in enumerate(out):
            big = cv2.resize(im, (256, 256), interpolation=cv2.INTER_NEAREST)
            for u, v, r, s in detector.detect(im):
                cv2.circle(big, (int(u * 4), int(v * 4)), int(r * 4), (255, 255, 0), 2)
            axes[i, j].imshow(big)
            axes[i, j].set_axis_off()
            if i == 0:
                axes[i, j].set_title(cond.label.replace("codec_", ""), fontsize=8)
    fig.tight_layout()
    p = img_dir / "detections_examples.png"
    fig.savefig(p, dpi=60)
    plt.close(fig)
    return str(p)


def evaluate(detector: Detector, codecs: dict[str, CodecChannel], *, views: int, seed: int, snrs: list[float],
             map_flights: int, loss_prob: float, img_dir: Path | None) -> dict:
    cam = CameraModel()
    images, meta = sample_training_views(cam, views, np.random.default_rng(seed))
    conds = [Condition("clean"), Condition("degraded")]
    for kind in codecs:
        conds += [Condition(kind, channel=ch, snr_db=float(s)) for ch in ("awgn", "rayleigh") for s in snrs]
    raw = []
    for i, c in enumerate(conds):
        imgs = c.apply(images, np.random.default_rng(seed + 10 + i), codecs, torch.Generator().manual_seed(seed + i))
        m = raw_metrics(detector, cam, imgs, meta)
        m["condition"] = c.to_dict()
        raw.append(m)
        print(f"raw {c.label:26s} "
              f"P {m['precision']:.3f} R {m['recall']:.3f} err mean {m['position_error_mean_m']:.3f} m "
              f"p95 {m['position_error_p95_m']:.3f} m", flush=True)

    # views over the arena edge and outside (off the start-target track the sitl views keep to)
    edge_img, _, edge_meta = render_edge_views(cam, max(views // 2, 1), seed + 1, None)
    edge_conds = [Condition("clean")] + [Condition(k, channel=ch, snr_db=s) for k in codecs
                                         for ch, s in (("awgn", 10.0), ("awgn", 0.0))]
    raw_edge = []
    for i, c in enumerate(edge_conds):
        imgs = c.apply(edge_img, np.random.default_rng(seed + 50 + i), codecs, torch.Generator().manual_seed(seed + 50 + i))
        m = raw_metrics(detector, cam, imgs, edge_meta)
        m["condition"] = c.to_dict()
        raw_edge.append(m)
        print(f"raw arena-edge {c.label:26s} P {m['precision']:.3f} R {m['recall']:.3f} "
              f"FP/image {m['false_positives_per_image']:.3f}", flush=True)

    map_conds = [Condition("clean"), Condition("degraded")]
    if codecs:
        main_kind = next(iter(codecs))  # the first --codec is the one the follower flies with
        map_conds = [Condition("clean")] + [Condition(main_kind, channel=ch, snr_db=s) for ch, s in
                                            (("awgn", 0.0), ("awgn", 10.0), ("rayleigh", 0.0), ("rayleigh", 10.0))]
    map_runs, map_summary = {}, {}
    for c in map_conds:
        label = c.label
        r = next(x for x in raw if x["condition"] == c.to_dict()) if any(x["condition"] == c.to_dict() for x in raw) else raw[0]
        map_runs[label], map_summary[label] = run_map_flights(detector, cam, c, codecs, r, flights=map_flights,
                                                              seed=seed, loss_prob=loss_prob)
        s = map_summary[label]
        print(f"map {label:26s} final P {s['final_precision']:.3f} R {s['final_recall']:.3f} "
              f"err mean {s['map_position_error_mean_m']:.3f} m p95 {s['map_position_error_p95_m']:.3f} m "
              f"(raw mean {s['raw_position_error_mean_m']:.3f} m)", flush=True)
    figures = []
    if img_dir is not None:
        figures = _plots(raw, map_runs, img_dir)
        ex_conds = [Condition("clean"), Condition("degraded")]
        for kind in codecs:
            ex_conds += [Condition(kind, channel="awgn", snr_db=10.0), Condition(kind, channel="awgn", snr_db=0.0),
                         Condition(kind, channel="rayleigh", snr_db=0.0)]
        pick = [i for i, m in enumerate(meta) if len(m["circles_px"]) >= 2][:3]
        figures.append(_example_figure(detector, images[pick], ex_conds, codecs, img_dir))
    return {"raw": raw, "raw_arena_edge": raw_edge, "map": map_summary, "figures": figures,
            "metres_per_pixel_at_5m": cam.metres_per_pixel(5.0)}


def _nan_to_none(x):
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="perception-eval", description=__doc__.split("\n")[0])
    ap.add_argument("--detector", default=str(DEFAULT_DETECTOR_PATH))
    ap.add_argument("--codec", action="append", default=[],
                    help="shipped codec, e.g. models/codec_ppo.pt; repeat for several, the first is the one the "
                         "map flights use (omit: clean/degraded only)")
    ap.add_argument("--views", type=int, default=600, help="seeded test views per condition")
    ap.add_argument("--seed", type=int, default=3003, help="test seed (disjoint from training 1001 / validation 2002)")
    ap.add_argument("--snr", type=float, nargs="+", default=[-5.0, 0.0, 5.0, 10.0, 15.0, 20.0])
    ap.add_argument("--map-flights", type=int, default=6)
    ap.add_argument("--loss-prob", type=float, default=0.2, help="share of payloads lost in the map flights")
    ap.add_argument("--out-json", default="models/perception_error.json")
    ap.add_argument("--img-dir", default="docs/img", help="where the PNGs go ('' = no plots)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    detector = load_detector(args.detector)
    codecs: dict[str, CodecChannel] = {}
    for path in args.codec:
        c = CodecChannel(path)
        codecs[str(c.manifest.get("kind", Path(path).stem))] = c
    res = evaluate(detector, codecs, views=args.views, seed=args.seed, snrs=args.snr, map_flights=args.map_flights,
                   loss_prob=args.loss_prob, img_dir=Path(args.img_dir) if args.img_dir else None)
    out = {
        "what": "measured perception error of the shipped detector (+ codec), for the policy's perception model",
        "command": shlex.join(["perception-eval", *(sys.argv[1:] if argv is None else argv)]),
        "detector": {"path": _repo_relative(args.detector), "sha256": detector.manifest.get("sha256")},
        "codecs": [{"path": _repo_relative(c.path), "kind": k, "sha256": c.manifest.get("sha256")}
                   for k, c in codecs.items()],
        "altitude_m": 5.0,
        "notes": ("position_error_std_m is the per-axis RMS of matched detections (metres at 5 m altitude; "
                  "scales with altitude); miss_rate = 1 - recall over obstacles whose centre is in the image; "
                  "false_positive_rate = unmatched detections / detections."),
        **res,
    }
    if args.out_json:
        Path(args.out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out_json).write_text(json.dumps(_nan_to_none(out), indent=1) + "\n")
    print("| condition | channel | SNR dB | precision | recall | pos err mean m | p95 m | std m |")
    print("|---|---|---|---|---|---|---|---|")
    for r in res["raw"]:
        c = r["condition"]
        snr = "-" if c["snr_db"] is None else f"{c['snr_db']:g}"
        print(f"| {c['name']} | {c['channel'] or '-'} | {snr} | "
              f"{r['precision']:.3f} | {r['recall']:.3f} | {r['position_error_mean_m']:.3f} | "
              f"{r['position_error_p95_m']:.3f} | {r['position_error_std_m']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
