"""Training of the obstacle detector (``detector-train``): data, degradations, targets, loss, loop.

Owns the recipe that produced ``models/detector.pt``: :class:`TrainConfig` and its TOML file,
the loop over batches of augmented images (clean, degraded, or reconstructed through a shipped
codec and channel with ``--codec models/codec_ppo.pt``), the score threshold chosen on
validation, the metrics and the quality floor recorded in the manifest, and the CLI. The
default :class:`TrainConfig` is the shipped one, so the manifest's command reproduces the file.
The images come from :mod:`autonomy.perception.train_data`; targets, loss and metrics from
:mod:`autonomy.perception.train_targets`. ``render_edge_views`` and ``degrade`` are also
importable here because the shipped manifests' data recipes name them as
``autonomy.perception.train.*``.

Read top to bottom: config -> threshold choice -> ``train`` -> CLI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from comms.dataclass_config import dataclass_from_mapping
from comms.codec.weights import save_weights
from sitl.camera import CameraModel

from .detector import DETECTOR_KIND, Detector, DetectorConfig, DetectorNet, decode_grid
from .train_data import CodecChannel, _degraded_copy, degrade, dihedral, render_edge_views, render_views, views_sha256
from .train_targets import build_targets, detection_loss, evaluate_detections

__all__ = [
    "TrainConfig",
    "load_config",
    "train",
    "main",
    # re-exported: the shipped manifests' recipes name autonomy.perception.train.{render_edge_views,degrade}
    "render_edge_views",
    "degrade",
]

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[1] / "configs" / "detector.toml"


# --------------------------------------------------------------------------------------
# config
@dataclass(frozen=True)
class TrainConfig:
    """How the shipped detector is trained. Defaults are the shipped run."""

    seed: int = 0
    """Seeds the network init, batch order, augmentation and degradations."""
    train_views: int = 16000
    """Rendered training views (~5 ms each; cached). 16 k x 8 dihedral copies is plenty for ~0.1 M parameters."""
    train_seed: int = 1001
    """Seed of the training renders (disjoint from the validation and test seeds)."""
    edge_views: int = 4000
    """Extra training views anywhere over the arena, its darkened outside included (the
    sitl views stay on the start-target track, and codec reconstructions of the arena
    edge made false obstacles along it in flight)."""
    edge_seed: int = 1004
    val_views: int = 2000
    val_seed: int = 2002
    floor_views: int = 200
    """Size of the fixed set the shipped-detector test re-measures against the manifest's floor."""
    floor_seed: int = 777
    floor_margin: float = 0.03
    """Floor = measured - margin: room for float differences across machines, not for regressions."""
    epochs: int = 10
    batch_size: int = 64
    lr: float = 3e-3
    """AdamW peak learning rate (one-cycle: warm-up then cosine)."""
    weight_decay: float = 1e-4
    clean_fraction: float = 0.3
    """Share of training images left clean; the rest are degraded (or reconstructed by the codec)."""
    codec_fraction: float = 0.7
    """With a codec: share of the degraded images that are real codec reconstructions instead."""
    codec_paths: tuple[str, ...] = ("models/codec_ppo.pt", "models/codec_mse.pt")
    """Shipped codecs (``models/codec_ppo.pt``, ...) to reconstruct through, one drawn per
    image; empty = synthetic degradations only."""
    snr_db: tuple[float, float] = (-5.0, 20.0)
    """Codec training SNR range (Es/N0, uniform per image), both channels."""
    channels: tuple[str, ...] = ("awgn", "rayleigh")
    init_from: str = ""
    """Start from these detector weights (fine-tuning); empty = random init."""
    box_weight: float = 5.0
    """Weight of the centre/radius regression against the objectness loss."""
    cache_dir: str = "runs/det_cache"
    out: str = "models/detector.pt"
    threads: int = 1
    """torch threads; the CPUs are shared, so one. Part of the recipe: another count sums the
    convolutions' partial products in another order, and the weights differ in the last bits."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "snr_db", tuple(float(s) for s in self.snr_db))
        object.__setattr__(self, "channels", tuple(self.channels))
        if isinstance(self.codec_paths, str):
            raise ValueError(f"train config: codec_paths must be a list of paths, got the string {self.codec_paths!r}; "
                             "use --codec PATH (repeatable) or codec_paths = [\"models/codec_ppo.pt\"] in TOML")
        object.__setattr__(self, "codec_paths", tuple(str(p) for p in self.codec_paths))
        if self.edge_views < 0:
            raise ValueError(f"train config: edge_views must be >= 0, got {self.edge_views!r}")
        for name in ("train_views", "val_views", "floor_views", "epochs", "batch_size", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"train config: {name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("clean_fraction", "codec_fraction", "floor_margin"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"train config: {name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.lr > 0:
            raise ValueError(f"train config: lr must be positive, got {self.lr}")
        if len(self.snr_db) != 2 or self.snr_db[0] > self.snr_db[1]:
            raise ValueError(f"train config: snr_db must be [min, max] in dB, got {self.snr_db}")
        bad = [c for c in self.channels if c not in ("awgn", "rayleigh")]
        if bad or not self.channels:
            raise ValueError(f"train config: channels must be a non-empty subset of ['awgn', 'rayleigh'], got {self.channels}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        return dataclass_from_mapping(cls, d, "train config")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class _ConfigFile:
    """What a detector config file holds: a [detector] and a [train] table."""

    detector: DetectorConfig = dataclasses.field(default_factory=DetectorConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


def load_config(path: str | Path | None) -> tuple[DetectorConfig, TrainConfig]:
    """Read a TOML file with ``[detector]`` and ``[train]`` tables; missing tables = defaults."""
    if path is None:
        return DetectorConfig(), TrainConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as e:
        raise SystemExit(f"cannot read detector config {p}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise SystemExit(f"detector config {p} is not valid TOML: {e}") from None
    f = dataclass_from_mapping(_ConfigFile, data, f"detector config {p}")
    return f.detector, f.train


# --------------------------------------------------------------------------------------
# threshold choice
def _candidates(net: DetectorNet, images: np.ndarray, cfg: DetectorConfig, batch: int = 256) -> np.ndarray:
    from .detector import images_to_input

    out = []
    net.eval()
    with torch.inference_mode():
        for i in range(0, len(images), batch):
            out.append(decode_grid(net(images_to_input(images[i:i + batch], cfg.image_size_px)), cfg).numpy())
    return np.concatenate(out)


def _pick_threshold(cands: np.ndarray, circles: list[np.ndarray], cfg: DetectorConfig) -> tuple[float, float]:
    """Score threshold maximising F1 on the validation candidates (clean + degraded)."""
    from .detector import nms_circles

    best = (0.0, cfg.score_threshold)
    for thr in np.round(np.arange(0.25, 0.81, 0.05), 2):
        c = dataclasses.replace(cfg, score_threshold=float(thr))
        m = evaluate_detections([nms_circles(x, c) for x in cands], circles, cfg.image_size_px)
        f1 = 2 * m["precision"] * m["recall"] / max(m["precision"] + m["recall"], 1e-9)
        if f1 > best[0] + 1e-9:
            best = (f1, float(thr))
    return best[1], best[0]


# --------------------------------------------------------------------------------------
# training
def _batch(images, circles, idx, tcfg, rng, codecs, tgen):
    """Augmented, degraded / reconstructed uint8 batch and its circles."""
    imgs, circ = [], []
    for i in idx:
        im, c = dihedral(images[i], circles[i], int(rng.integers(8)))
        imgs.append(im)
        circ.append(c)
    imgs = np.stack(imgs)
    kind = rng.random(len(idx))  # < clean: clean; else codec or synthetic
    use_codec = np.zeros(len(idx), bool)
    if codecs:
        use_codec = kind >= tcfg.clean_fraction + (1 - tcfg.clean_fraction) * (1 - tcfg.codec_fraction)
    for j in np.flatnonzero((kind >= tcfg.clean_fraction) & ~use_codec):
        imgs[j] = degrade(imgs[j], rng)
    if use_codec.any():
        sel = np.flatnonzero(use_codec)
        chans = rng.choice(np.array(tcfg.channels), len(sel))
        which = rng.integers(len(codecs), size=len(sel))
        snr = rng.uniform(*tcfg.snr_db, len(sel))
        for c in range(len(codecs)):
            for ch in tcfg.channels:
                m = (chans == ch) & (which == c)
                if m.any():
                    imgs[sel[m]] = codecs[c].reconstruct(imgs[sel[m]], channel=ch, snr_db=snr[m], generator=tgen)
    return imgs, circ


def train(dcfg: DetectorConfig, tcfg: TrainConfig, *, command: str, log=print) -> dict:
    """Train, pick the score threshold, measure, and write ``tcfg.out`` + manifest. Returns the manifest.

    Bit-reproducible on one machine and software stack: every draw is seeded (network init,
    batch order, augmentation, degradations, channel noise), torch runs ``tcfg.threads``
    threads with deterministic algorithms only, OpenCV one thread, and the views cache is
    checked against a fresh render. The manifest records the stack and the sha256 of the
    training and validation views, so a rerun that differs can tell data from arithmetic.
    """
    import cv2

    was_deterministic = torch.are_deterministic_algorithms_enabled()
    cv_threads = cv2.getNumThreads()
    torch.set_num_threads(tcfg.threads)
    torch.use_deterministic_algorithms(True)
    cv2.setNumThreads(1)
    try:
        return _train(dcfg, tcfg, command=command, log=log)
    finally:
        torch.use_deterministic_algorithms(was_deterministic)
        cv2.setNumThreads(cv_threads)


def _train(dcfg: DetectorConfig, tcfg: TrainConfig, *, command: str, log) -> dict:
    t0 = time.time()
    cam = CameraModel()
    if cam.width_px != dcfg.image_size_px or cam.height_px != dcfg.image_size_px:
        raise ValueError(f"detector input {dcfg.image_size_px} px differs from the camera's "
                         f"{cam.width_px}x{cam.height_px}; set [detector] image_size_px")
    tr_img, tr_circ, _ = render_views(cam, tcfg.train_views, tcfg.train_seed, tcfg.cache_dir)
    data_sha = {"train": views_sha256(tr_img, tr_circ)}
    if tcfg.edge_views:
        ed_img, ed_circ, _ = render_edge_views(cam, tcfg.edge_views, tcfg.edge_seed, tcfg.cache_dir)
        data_sha["arena_edge"] = views_sha256(ed_img, ed_circ)
        tr_img, tr_circ = np.concatenate((tr_img, ed_img)), tr_circ + ed_circ
    va_img, va_circ, _ = render_views(cam, tcfg.val_views, tcfg.val_seed, tcfg.cache_dir)
    data_sha["validation"] = views_sha256(va_img, va_circ)
    log(f"data: {len(tr_img)} train / {len(va_img)} val views ready after {time.time() - t0:.0f} s")
    codecs = [CodecChannel(p) for p in tcfg.codec_paths]

    torch.manual_seed(tcfg.seed)  # module init draws from the default generator; seed it here
    net = DetectorNet(dcfg)
    if tcfg.init_from:
        init = load_detector_net(tcfg.init_from, dcfg)
        net.load_state_dict(init.state_dict())
    rng = np.random.default_rng(tcfg.seed)
    tgen = torch.Generator().manual_seed(tcfg.seed)
    steps_per_epoch = max(1, len(tr_img) // tcfg.batch_size)
    total = steps_per_epoch * tcfg.epochs
    opt = torch.optim.AdamW(net.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tcfg.lr, total_steps=total, pct_start=0.15)
    from .detector import images_to_input

    step = 0
    history: list[dict] = []  # per epoch: the training losses (the manifest's curve)
    for epoch in range(tcfg.epochs):
        net.train()
        order = rng.permutation(len(tr_img))
        sums = {"obj": 0.0, "box": 0.0}
        for k in range(steps_per_epoch):
            idx = order[k * tcfg.batch_size:(k + 1) * tcfg.batch_size]
            imgs, circ = _batch(tr_img, tr_circ, idx, tcfg, rng, codecs, tgen)
            obj, w, box = build_targets(circ, dcfg)
            loss, parts = detection_loss(net(images_to_input(imgs, dcfg.image_size_px)), obj, w, box, dcfg,
                                         tcfg.box_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            for key in sums:
                sums[key] += parts[key]
        history.append({"epoch": epoch + 1, "obj_loss": round(sums["obj"] / steps_per_epoch, 5),
                        "box_loss": round(sums["box"] / steps_per_epoch, 6), "wall_s": round(time.time() - t0, 1)})
        log(f"epoch {epoch + 1}/{tcfg.epochs}: obj {sums['obj'] / steps_per_epoch:.3f} "
            f"box {sums['box'] / steps_per_epoch:.4f} ({time.time() - t0:.0f} s)")

    # threshold on clean + synthetic-degraded (+ codec-reconstructed, random channel and SNR)
    # validation views, so it suits the images the detector will see; then measure
    va_deg = _degraded_copy(va_img, tcfg.val_seed + 1)
    cand_list, cand_circ = [_candidates(net, va_img, dcfg), _candidates(net, va_deg, dcfg)], va_circ + va_circ
    vrng, vgen = np.random.default_rng(tcfg.val_seed + 2), torch.Generator().manual_seed(tcfg.val_seed + 2)
    for codec in codecs:
        n = min(1000, len(va_img))
        chans = vrng.choice(np.array(tcfg.channels), n)
        snr = vrng.uniform(*tcfg.snr_db, n)
        rec = va_img[:n].copy()
        for ch in tcfg.channels:
            m = chans == ch
            if m.any():
                rec[m] = codec.reconstruct(va_img[:n][m], channel=ch, snr_db=snr[m], generator=vgen)
        cand_list.append(_candidates(net, rec, dcfg))
        cand_circ = cand_circ + va_circ[:n]
    thr, f1 = _pick_threshold(np.concatenate(cand_list), cand_circ, dcfg)
    dcfg = dataclasses.replace(dcfg, score_threshold=thr)
    det = Detector(dcfg, net)
    metrics: dict[str, Any] = {"score_threshold_f1": f1}
    metrics["validation"] = evaluate_detections(det.detect_batch(va_img), va_circ, dcfg.image_size_px)
    metrics["validation_degraded"] = evaluate_detections(det.detect_batch(va_deg), va_circ, dcfg.image_size_px)
    for codec in codecs:
        g = torch.Generator().manual_seed(tcfg.val_seed)
        name = codec.manifest.get("kind", Path(codec.path).stem)
        for ch in tcfg.channels:
            for snr in (-5.0, 0.0, 5.0, 10.0, 20.0):  # the grid Detector.pixel_error_std_for interpolates
                n = min(500, len(va_img))
                rec = codec.reconstruct(va_img[:n], channel=ch, snr_db=np.full(n, snr), generator=g)
                m = evaluate_detections(det.detect_batch(rec), va_circ[:n], dcfg.image_size_px)
                metrics[f"validation_{name}_{ch}_{snr:g}dB"] = m
                log(f"validation {name} {ch} {snr:g} dB: precision {m['precision']:.3f} recall {m['recall']:.3f} "
                    f"centre err mean {m['centre_error_mean_px']:.2f} px")
    fl_img, fl_circ, _ = render_views(cam, tcfg.floor_views, tcfg.floor_seed, None)
    floor_m = evaluate_detections(det.detect_batch(fl_img), fl_circ, dcfg.image_size_px)
    metrics["quality_floor"] = {
        "views": tcfg.floor_views, "seed": tcfg.floor_seed,
        "measured_precision": floor_m["precision"], "measured_recall": floor_m["recall"],
        "measured_centre_error_mean_px": floor_m["centre_error_mean_px"],
        "precision": floor_m["precision"] - tcfg.floor_margin,
        "recall": floor_m["recall"] - tcfg.floor_margin,
        "centre_error_mean_px": floor_m["centre_error_mean_px"] + 0.25,
    }
    # the same floor through each codec (AWGN 10 dB, seeded), so a test can hold the detector
    # to what it did on the reconstructions it was tuned for
    floor_codecs = []
    for codec in codecs:
        rec = codec.reconstruct(fl_img, channel="awgn", snr_db=np.full(len(fl_img), 10.0),
                                generator=torch.Generator().manual_seed(tcfg.floor_seed))
        fm = evaluate_detections(det.detect_batch(rec), fl_circ, dcfg.image_size_px)
        floor_codecs.append({"path": codec.path, "kind": codec.manifest.get("kind"),
                             "sha256": codec.manifest.get("sha256"), "channel": "awgn", "snr_db": 10.0,
                             "generator_seed": tcfg.floor_seed,
                             "measured_precision": fm["precision"], "measured_recall": fm["recall"],
                             "precision": fm["precision"] - tcfg.floor_margin,
                             "recall": fm["recall"] - tcfg.floor_margin})
    metrics["quality_floor"]["codecs"] = floor_codecs
    metrics["n_parameters"] = det.n_parameters
    metrics["train_wall_s"] = round(time.time() - t0, 1)
    for key in ("validation", "validation_degraded"):
        m = metrics[key]
        log(f"{key}: precision {m['precision']:.3f} recall {m['recall']:.3f} "
            f"centre err mean {m['centre_error_mean_px']:.2f} px p95 {m['centre_error_p95_px']:.2f} px")

    recipe = {
        "renderer": "sitl.camera.sample_training_views(CameraModel(), n, np.random.default_rng(seed))",
        "scenarios": ["sparse", "dense", "corridor", "empty"],
        "train": {"views": tcfg.train_views, "seed": tcfg.train_seed},
        "arena_edge_views": (None if not tcfg.edge_views else {
            "views": tcfg.edge_views, "seed": tcfg.edge_seed,
            "renderer": "autonomy.perception.train.render_edge_views (leader anywhere over the arena +- 3 m)"}),
        "validation": {"views": tcfg.val_views, "seed": tcfg.val_seed},
        "augmentation": "random dihedral (8 flips/rotations) per image",
        "degradation": (f"{tcfg.clean_fraction:.0%} clean; the rest autonomy.perception.train.degrade "
                        "(Gaussian blur, 2x/4x down-up sampling, desaturation, colour gain/offset, "
                        "contrast loss, Gaussian noise, JPEG q8-60, each at random)"),
        "codecs": [{"path": c.path, "kind": c.manifest.get("kind"), "sha256": c.manifest.get("sha256")} for c in codecs],
        "codec_use": (None if not codecs else {
            "share_of_degraded": tcfg.codec_fraction, "snr_db": list(tcfg.snr_db), "channels": list(tcfg.channels),
            "one_codec_per_image": "uniform over codecs",
            "path_through": "encode -> 8-bit quantise -> dequantise -> channel (CSI equalised) -> decode"}),
        "init_from": (None if not tcfg.init_from else {
            "path": tcfg.init_from, "sha256": json.loads(Path(tcfg.init_from).with_name(
                Path(tcfg.init_from).stem + ".manifest.json").read_text()).get("sha256")}),
        "views_sha256": data_sha,
    }
    import cv2

    repro = {"torch_threads": tcfg.threads, "torch_deterministic_algorithms": True, "opencv_threads": 1,
             "torch": torch.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
             "python": sys.version.split()[0],
             "note": "bit-identical weights need the same stack and thread count; the views' sha256 "
                     "(data_recipe.views_sha256) separates a data change from an arithmetic one"}
    return save_weights(tcfg.out, kind=DETECTOR_KIND, config={"detector": dcfg.to_dict()},
                        state_dicts=det.state_dicts(), metrics=metrics,
                        extra_manifest={"seed": tcfg.seed, "command": command, "data_recipe": recipe,
                                        "train_config": tcfg.to_dict(), "train_history": history,
                                        "reproducibility": repro})


def load_detector_net(path: str, dcfg: DetectorConfig) -> DetectorNet:
    from .detector import load_detector

    det = load_detector(path, expect={"widths": dcfg.widths, "image_size_px": dcfg.image_size_px})
    return det.net


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="detector-train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=None, help="TOML with [detector] and [train] tables (default: built-in defaults = shipped run)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a [train] field, e.g. --set epochs=1 --set train_views=64 (JSON values)")
    ap.add_argument("--codec", action="append", default=None,
                    help="shipped codec to reconstruct through, e.g. models/codec_ppo.pt (repeat for several)")
    ap.add_argument("--init", default=None, help="fine-tune from these detector weights")
    ap.add_argument("--out", default=None, help="where to write the weights (default models/detector.pt)")
    args = ap.parse_args(argv)
    dcfg, tcfg = load_config(args.config)
    over: dict[str, Any] = {}
    for item in args.set:
        if "=" not in item:
            ap.error(f"--set wants KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            over[k] = json.loads(v)
        except json.JSONDecodeError:
            over[k] = v
    if args.codec is not None:
        over["codec_paths"] = args.codec
    if args.init is not None:
        over["init_from"] = args.init
    if args.out is not None:
        over["out"] = args.out
    try:
        tcfg = TrainConfig.from_dict({**tcfg.to_dict(), **over})
    except (ValueError, TypeError) as e:
        ap.error(str(e))
    command = shlex.join(["detector-train", *(sys.argv[1:] if argv is None else argv)])  # pastes back into a shell
    man = train(dcfg, tcfg, command=command.strip())
    print(json.dumps({"out": tcfg.out, "sha256": man["sha256"], "validation": man["metrics"]["validation"]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
