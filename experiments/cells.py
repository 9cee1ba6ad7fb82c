"""One cell of an experiment: a call into the package that owns the measurement, one row back.

Each cell kind is a pure function of its parameters and the model files it names (their
sha256 enters the cache key), seeded, at one torch thread (a Ray task shares the CPU with
the others). ``CELL_VERSION`` is part of every key: bump a kind's number when its code
changes what it measures, so cached rows of the old code are not reused.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["CELL_VERSION", "cell_models", "run_cell", "sha256_file"]

CELL_VERSION = {"codec": 1, "digital": 1, "perception": 1, "formation": 2, "flight": 1}

_FLIGHT_POLICY = {"none": "models/policy_decaf.pt"}


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cell_models(kind: str, p: dict) -> list[str]:
    """The model (and measured-table) files a cell's result depends on."""
    if kind == "codec":
        return [p["codec"]]
    if kind == "digital":
        return []  # HEVC + LDPC + QAM: no learned weights (its code is under CELL_VERSION)
    if kind == "perception":
        return [p["detector"]] + ([p["codec"]] if p["codec"] else [])
    if kind == "formation":
        # the footprint source draws its errors from the tables; a manifest's fallback policy flies too
        man = Path(p["policy"]).with_suffix(".manifest.json")
        fb = json.loads(man.read_text()).get("fallback_policy") if man.exists() else None
        return [p["policy"], "models/perception_error.json", "models/digital_link.json"] + \
            ([str(Path(p["policy"]).parent / fb)] if fb else [])
    if kind == "flight":
        policy = _FLIGHT_POLICY.get(p["scheme"], "models/policy_semanticbc.pt")
        return [policy, "models/detector.pt"] + (["models/codec_ppo.pt"] if p["scheme"] == "semantic" else [])
    raise ValueError(f"unknown cell kind {kind!r}")


def _ci95(x: np.ndarray) -> list[float]:
    h = 1.96 * float(np.std(x, ddof=1)) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return [float(np.mean(x)) - h, float(np.mean(x)) + h]


def _codec(p: dict) -> dict:
    from comms.codec.evaluate import psnr_db, render_eval_images, semantic_transmit, ssim
    from comms.codec.semantic import load_codec
    from sitl.codec_views import render_views

    codec = load_codec(p["codec"])
    images = render_eval_images(codec.config, int(p["images"]), views=render_views, seed=int(p["seed"]))
    rng = np.random.default_rng([int(p["seed"]), int(round(float(p["snr_db"]) * 100)) + 10_000])
    out = semantic_transmit(codec, images, channel=p["channel"], snr_db=float(p["snr_db"]), rng=rng)
    ps, ss = psnr_db(images, out), ssim(images, out)
    return {"psnr_db": float(ps.mean()), "psnr_ci95": _ci95(ps), "ssim": float(ss.mean()), "ssim_ci95": _ci95(ss),
            "images": len(images), "channel_uses": int(codec.config.n_real // 2)}


def _digital_images(images: np.ndarray, p: dict, rng: np.random.Generator):
    """The digital baseline's reconstructions of ``images`` (HEVC + LDPC + QAM in
    ``channel_uses``), the receiver's mean-view fallback where it has nothing."""
    from comms.codec.digital import digital_transmit
    from comms.codec.evaluate import fallback_image
    from comms.codec.semantic import CodecConfig
    from sitl.codec_views import render_views

    cfg = CodecConfig(image_height_px=images.shape[1], image_width_px=images.shape[2])
    return digital_transmit(images, scheme=p["digital_scheme"] if "digital_scheme" in p and p["digital_scheme"]
                            else p["scheme"], channel_uses=int(p["channel_uses"]), channel=p["channel"],
                            snr_db=float(p["snr_db"]), rng=rng, fallback=fallback_image(cfg, views=render_views))


def _digital(p: dict) -> dict:
    from comms.codec.evaluate import psnr_db, render_eval_images, ssim
    from comms.codec.semantic import CodecConfig
    from sitl.codec_views import render_views

    images = render_eval_images(CodecConfig(), int(p["images"]), views=render_views, seed=int(p["seed"]))
    rng = np.random.default_rng([int(p["seed"]), int(round(float(p["snr_db"]) * 100)) + 20_000])
    res = _digital_images(images, p, rng)
    ps, ss = psnr_db(images, res.images), ssim(images, res.images)
    return {"psnr_db": float(ps.mean()), "psnr_ci95": _ci95(ps), "ssim": float(ss.mean()), "ssim_ci95": _ci95(ss),
            "images": len(images), "channel_uses": int(p["channel_uses"]),
            "payload_bytes": float(res.payload_bytes.mean()), "n_fallback": int(res.n_fallback),
            "n_link_failures": int(res.n_link_failures)}


def _perception(p: dict) -> dict:
    import torch

    from autonomy.perception.detector import load_detector
    from autonomy.perception.evaluate import Condition, raw_metrics
    from autonomy.perception.train_data import CodecChannel
    from sitl.camera import CameraModel, sample_training_views

    det = load_detector(p["detector"])
    cam = CameraModel()
    images, meta = sample_training_views(cam, int(p["views"]), np.random.default_rng(int(p["seed"])))
    if p["digital_scheme"]:
        cam_images = _digital_images(images, p, np.random.default_rng(int(p["seed"]) + 10)).images
        m = raw_metrics(det, cam, cam_images, meta)
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in m.items()}
    if p["codec"]:
        kind = Path(p["codec"]).stem
        cond = Condition(kind, channel=p["channel"], snr_db=float(p["snr_db"]))
        codecs = {kind: CodecChannel(p["codec"])}
    else:
        cond, codecs = Condition("clean"), {}
    imgs = cond.apply(images, np.random.default_rng(int(p["seed"]) + 10), codecs, torch.Generator().manual_seed(int(p["seed"])))
    m = raw_metrics(det, cam, imgs, meta)
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in m.items()}


def _formation(p: dict) -> dict:
    from autonomy.policy.evaluate import _scene_offset, evaluate
    from autonomy.policy.model import FormationPolicy

    pol = FormationPolicy.load(p["policy"])
    cond = {k: p[k] for k in ("perception_scheme", "channel") if p[k]}
    if p["snr_db"] is not None:
        cond["snr_db"] = float(p["snr_db"])
    n = int(p["n_uavs"])
    # policy-eval's seeding: every policy of a table faces the same worlds
    seed = int(p["seed"]) + 1000 * n + _scene_offset(p["scene"])
    r = evaluate(pol, scenario=p["scene"], n_uavs=n, episodes=int(p["episodes"]), seed=seed,
                 obstacle_source=p["source"] or None, condition=cond or None, fallback=pol.fallback())
    return {k: v for k, v in r.items() if not k.startswith("_")}


def _flight(p: dict) -> dict:
    from autonomy.flight.launcher import LaunchConfig, launch
    from sitl.ports import free_port_block

    with tempfile.TemporaryDirectory(prefix="swarm-exp-flight-") as d:
        cfg = LaunchConfig(n_uavs=int(p["n_uavs"]), scenario=p["scene"], seed=int(p["seed"]), scheme=p["scheme"],
                           flavour=p["flavour"], shield=bool(p["shield"]), channel=p["channel"],
                           snr_db=float(p["snr_db"]), timeout_s=float(p["timeout_s"]),
                           base_port=free_port_block(int(p["n_uavs"])), out_dir=d, rerun=False)
        s = launch(cfg, progress=False)
    keep = ("result", "success", "time_to_target_s", "t_sim_s", "wall_s", "collisions", "collisions_by_kind",
            "min_separation_m", "closest_to_target_m", "formation_error_final_m", "map_error_mean_m",
            "map_recall_min", "payloads_sent", "payloads_received", "missed_step_fraction", "rss_mb_per_uav")
    return {k: s.get(k) for k in keep}


def run_cell(kind: str, p: dict) -> dict:
    import torch
    torch.set_num_threads(1)  # one thread per task: the tasks share the cores
    return {"codec": _codec, "digital": _digital, "perception": _perception, "formation": _formation,
            "flight": _flight}[kind](p)
