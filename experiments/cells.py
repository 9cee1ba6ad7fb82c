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

CELL_VERSION = {"codec": 2, "codec_pair": 2, "digital": 1, "perception": 2, "formation": 2, "flight": 1, "curve": 1}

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
    if kind == "codec_pair":
        return [*p["a"], *p["b"]]
    if kind == "curve":
        from .curves import curve_sources
        return curve_sources(p["model"])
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


def _link_args(p: dict) -> dict:
    """'ideal' (issue 3's path: float symbols quantised once, then the channel) or 'radio'
    (comms.codec.link: the shim requantises after the channel; fragments lost at ``fragment_loss``)."""
    return {"link": p.get("link", "ideal"), "fragment_loss": float(p.get("fragment_loss", 0.0))}


def _codec(p: dict) -> dict:
    from comms.codec.evaluate import psnr_db, render_eval_images, semantic_transmit, ssim
    from comms.codec.semantic import load_codec
    from experiments.codec_views import render_views

    codec = load_codec(p["codec"])
    images = render_eval_images(codec.config, int(p["images"]), views=render_views, seed=int(p["seed"]))
    rng = np.random.default_rng([int(p["seed"]), int(round(float(p["snr_db"]) * 100)) + 10_000])
    out = semantic_transmit(codec, images, channel=p["channel"], snr_db=float(p["snr_db"]), rng=rng,
                            **_link_args(p))
    ps, ss = psnr_db(images, out), ssim(images, out)
    return {"psnr_db": float(ps.mean()), "psnr_ci95": _ci95(ps), "ssim": float(ss.mean()), "ssim_ci95": _ci95(ss),
            "images": len(images), "channel_uses": int(codec.config.n_real // 2)}


def _codec_pair(p: dict) -> dict:
    """Codecs ``a`` against codecs ``b`` (each a list: training seeds of one recipe), paired:
    every codec sees the same views and the same channel draws, so the per-view difference of
    the two recipes' seed-mean PSNR carries no view-to-view or noise-to-noise spread."""
    from comms.codec.evaluate import psnr_db, render_eval_images, semantic_transmit
    from comms.codec.semantic import load_codec
    from experiments.codec_views import render_views

    codecs = {path: load_codec(path) for path in dict.fromkeys([*p["a"], *p["b"]])}
    if len({c.config.n_real for c in codecs.values()}) != 1:
        raise ValueError(f"codec_pair: {sorted(codecs)} do not send the same number of symbols")
    first = next(iter(codecs.values()))
    images = render_eval_images(first.config, int(p["images"]), views=render_views, seed=int(p["seed"]))
    psnr = {}
    for path, codec in codecs.items():
        rng = np.random.default_rng([int(p["seed"]), int(round(float(p["snr_db"]) * 100)) + 30_000])
        psnr[path] = psnr_db(images, semantic_transmit(codec, images, channel=p["channel"],
                                                       snr_db=float(p["snr_db"]), rng=rng, **_link_args(p)))
    a = np.mean([psnr[m] for m in p["a"]], axis=0)
    b = np.mean([psnr[m] for m in p["b"]], axis=0)
    d = a - b
    return {"psnr_a_db": float(a.mean()), "psnr_a_ci95": _ci95(a), "psnr_b_db": float(b.mean()),
            "psnr_b_ci95": _ci95(b), "diff_db": float(d.mean()), "diff_ci95": _ci95(d),
            "seed_means_a_db": [round(float(psnr[m].mean()), 3) for m in p["a"]],
            "seed_means_b_db": [round(float(psnr[m].mean()), 3) for m in p["b"]],
            "images": len(images), "channel_uses": int(first.config.n_real // 2)}


def _curve(p: dict) -> dict:
    from .curves import curve_series

    series = curve_series(p["model"], p["metric"])
    last = [s["y"][-1] for s in series]
    return {"series": series, "runs": len(series), "points": sum(len(s["x"]) for s in series),
            "first": float(np.mean([s["y"][0] for s in series])), "last": float(np.mean(last)),
            "best": float(max(max(s["y"]) for s in series))}


def _digital_images(images: np.ndarray, p: dict, rng: np.random.Generator):
    """The digital baseline's reconstructions of ``images`` (HEVC + LDPC + QAM in
    ``channel_uses``), the receiver's mean-view fallback where it has nothing."""
    from comms.codec.digital import digital_transmit
    from comms.codec.evaluate import fallback_image
    from comms.codec.semantic import CodecConfig
    from experiments.codec_views import render_views

    cfg = CodecConfig(image_height_px=images.shape[1], image_width_px=images.shape[2])
    return digital_transmit(images, scheme=p["digital_scheme"] if "digital_scheme" in p and p["digital_scheme"]
                            else p["scheme"], channel_uses=int(p["channel_uses"]), channel=p["channel"],
                            snr_db=float(p["snr_db"]), rng=rng, fallback=fallback_image(cfg, views=render_views))


def _digital(p: dict) -> dict:
    from comms.codec.evaluate import psnr_db, render_eval_images, ssim
    from comms.codec.semantic import CodecConfig
    from experiments.codec_views import render_views

    images = render_eval_images(CodecConfig(), int(p["images"]), views=render_views, seed=int(p["seed"]))
    rng = np.random.default_rng([int(p["seed"]), int(round(float(p["snr_db"]) * 100)) + 20_000])
    res = _digital_images(images, p, rng)
    ps, ss = psnr_db(images, res.images), ssim(images, res.images)
    return {"psnr_db": float(ps.mean()), "psnr_ci95": _ci95(ps), "ssim": float(ss.mean()), "ssim_ci95": _ci95(ss),
            "images": len(images), "channel_uses": int(p["channel_uses"]),
            "payload_bytes": float(res.payload_bytes.mean()), "n_fallback": int(res.n_fallback),
            "n_link_failures": int(res.n_link_failures)}


class _DigitalCondition:
    """A follower's image through the digital baseline, for ``map_flight``'s frames."""

    def __init__(self, p: dict):
        self.p = p

    def apply(self, images: np.ndarray, rng: np.random.Generator, codecs, gen) -> np.ndarray:
        return _digital_images(images, self.p, rng).images


def _perception(p: dict) -> dict:
    import torch

    from autonomy.perception.detector import load_detector
    from autonomy.perception.evaluate import Condition, raw_metrics, run_map_flights
    from autonomy.perception.train_data import CodecChannel
    from sitl.camera import CameraModel, sample_training_views

    det = load_detector(p["detector"])
    cam = CameraModel()
    images, meta = sample_training_views(cam, int(p["views"]), np.random.default_rng(int(p["seed"])))
    codecs: dict = {}
    if p["digital_scheme"]:
        cond = _DigitalCondition(p)
        cam_images = cond.apply(images, np.random.default_rng(int(p["seed"]) + 10), codecs, None)
    else:
        if p["codec"]:
            kind = Path(p["codec"]).stem
            cond = Condition(kind, channel=p["channel"], snr_db=float(p["snr_db"]))
            codecs = {kind: CodecChannel(p["codec"])}
        else:
            cond = Condition("clean")
        cam_images = cond.apply(images, np.random.default_rng(int(p["seed"]) + 10), codecs,
                                torch.Generator().manual_seed(int(p["seed"])))
    m = raw_metrics(det, cam, cam_images, meta)
    if int(p["map_flights"]):  # perception-eval's seeded map flights
        _, summary = run_map_flights(det, cam, cond, codecs, m, flights=int(p["map_flights"]), seed=int(p["seed"]),
                                     loss_prob=float(p["loss_prob"]))
        summary.pop("measurement_std_px"), summary.pop("loss_prob")
        m.update({f"map_{k}" if not k.startswith(("map_", "raw_")) else k: v for k, v in summary.items()})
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
                           base_port=free_port_block(int(p["n_uavs"])), out_dir=d, rerun=False,
                           # one companion computer per UAV, the layout these flights were recorded with
                           agents_per_process=1)
        s = launch(cfg, progress=False)
    keep = ("result", "success", "time_to_target_s", "t_sim_s", "wall_s", "collisions", "collisions_by_kind",
            "min_separation_m", "closest_to_target_m", "formation_error_final_m", "map_error_mean_m",
            "map_recall_min", "payloads_sent", "payloads_received", "missed_step_fraction", "rss_mb_per_uav")
    return {k: s.get(k) for k in keep}


def run_cell(kind: str, p: dict) -> dict:
    import torch
    torch.set_num_threads(1)  # one thread per task: the tasks share the cores
    return {"codec": _codec, "codec_pair": _codec_pair, "curve": _curve, "digital": _digital,
            "perception": _perception, "formation": _formation, "flight": _flight}[kind](p)
