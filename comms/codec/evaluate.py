"""Evaluation of the semantic codecs against the digital baseline: metrics, sweeps, table, plots.

Owns the image-quality metrics (PSNR, SSIM), the fixed seeded evaluation set, the semantic
path as it flies (encode -> quantise to ``bits_per_value`` -> dequantise -> channel ->
decode) and the ``codec-eval`` CLI that sweeps AWGN and Rayleigh, SNR -5..20 dB, for every
(bandwidth ratio, scheme) pair and writes ``results.json``, ``results.csv`` and PNG plots.

The views are handed in (``views``, a :data:`ViewSource`): comms imports no simulator. The
``codec-eval`` console script is ``experiments.codec_views.eval_main``, which hands in the sitl camera's.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..channel import apply_channel_np, complex_to_real, real_to_complex
from .semantic import CodecConfig, SemanticCodec, SnrRangeWarning, load_codec

__all__ = [
    "EVAL_SEED",
    "ViewSource",
    "psnr_db",
    "ssim",
    "render_eval_images",
    "evaluate_semantic",
    "semantic_transmit",
    "fallback_image",
    "sweep",
    "write_table",
    "plot",
    "main",
]

EVAL_SEED = 20251010
"""Seed of the fixed evaluation views and of the evaluation channel noise (never trained on:
training chunks are seeded ``[train_seed, 0|1, round]``)."""

ViewSource = Callable[..., np.ndarray]
"""``views(n, rng, *, width_px, height_px, scenario_names) -> uint8 [n, height_px, width_px, 3]``:
``n`` leader views drawn from ``rng`` (a ``np.random.Generator``), the caller's renderer
(``experiments.codec_views.render_views`` for the CLIs and the shipped codecs)."""


_PSNR_CAP_MSE = 1e-12
"""Identical images: PSNR is capped at ``peak**2 / 1e-12`` (about 168 dB at peak 255) rather than inf."""


def _as_images(ref: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    ref, test = np.asarray(ref), np.asarray(test)
    return ref, test, 255.0 if ref.dtype == np.uint8 else 1.0


def psnr_db(ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Per-image PSNR (dB) of uint8 (or [0,1] float) images [B,H,W,3]; peak 255 (or 1).
    scikit-image's ``peak_signal_noise_ratio`` per image, capped for identical images."""
    from skimage.metrics import peak_signal_noise_ratio

    ref, test, peak = _as_images(ref, test)
    with np.errstate(divide="ignore"):
        out = np.array([peak_signal_noise_ratio(r.astype(np.float64), t.astype(np.float64), data_range=peak)
                        for r, t in zip(ref, test)], dtype=np.float64)
    return np.minimum(out, 10.0 * np.log10(peak ** 2 / _PSNR_CAP_MSE))


def ssim(ref: np.ndarray, test: np.ndarray) -> np.ndarray:
    """Per-image SSIM (Wang et al. 2004): 11x11 Gaussian window, sigma 1.5, K1 0.01, K2 0.03,
    population covariances, per RGB channel over the 'valid' region (skimage crops the
    window's half-width) and averaged. scikit-image's ``structural_similarity`` per image.
    uint8 or [0,1] float."""
    from skimage.metrics import structural_similarity

    ref, test, peak = _as_images(ref, test)
    return np.array([structural_similarity(r.astype(np.float64), t.astype(np.float64), data_range=peak,
                                           channel_axis=-1, gaussian_weights=True, sigma=1.5,
                                           use_sample_covariance=False, K1=0.01, K2=0.03)
                     for r, t in zip(ref, test)], dtype=np.float64)


def render_eval_images(cfg: CodecConfig, n: int, *, views: ViewSource, seed: int = EVAL_SEED,
                       scenario_names: Sequence[str] = ("sparse", "dense", "corridor", "empty")) -> np.ndarray:
    """The fixed evaluation views: ``n`` renders by ``views`` from ``default_rng(seed)``."""
    return views(n, np.random.default_rng(seed), width_px=cfg.image_width_px, height_px=cfg.image_height_px,
                 scenario_names=tuple(scenario_names))


def semantic_transmit(codec: SemanticCodec, images: np.ndarray, *, channel: str, snr_db: float,
                      rng: np.random.Generator, receiver: int | str | None = None,
                      csi: bool = True, link: str = "ideal", fragment_loss: float = 0.0) -> np.ndarray:
    """The flying path for a batch: encode, quantise for transport, channel per image, decode.

    ``receiver`` defaults to the first decoder trained for ``channel``. ``link='radio'`` is the
    link as the radio carries it (``comms.codec.link.radio_link_np``: the shim requantises
    after the channel, and each data fragment is lost with probability ``fragment_loss``).
    """
    cfg = codec.config
    if receiver is None:
        matches = [i for i, r in enumerate(cfg.receivers) if r.channel == channel]
        if not matches:
            raise ValueError(f"codec has no decoder for channel {channel!r}")
        receiver = matches[0]
    if link == "radio":
        from .link import radio_link_np

        rx, mask = radio_link_np(codec.encode(images), kind=channel, snr_db=snr_db, csi=csi,
                                 bits=cfg.bits_per_value, scale=cfg.quant_scale, fragment_loss=fragment_loss, rng=rng)
        return codec.decode(rx, receiver=receiver, erasure_mask=mask)
    if link != "ideal" or fragment_loss:
        raise ValueError(f"link must be 'ideal' or 'radio' (fragment_loss needs 'radio'), got {link!r}")
    sym = codec.dequantize_payload(codec.quantize_payload(codec.encode(images)))
    rx = np.empty_like(sym)
    for i in range(sym.shape[0]):
        # the shim re-normalises nothing: the dequantised symbols are sent as they are
        y, _ = apply_channel_np(real_to_complex(sym[i]), kind=channel, snr_db=snr_db, rng=rng, csi=csi)
        rx[i] = complex_to_real(y)
    return codec.decode(rx, receiver=receiver)


def evaluate_semantic(codec: SemanticCodec, images: np.ndarray, *, snrs_db: Sequence[float],
                      seed: int = EVAL_SEED, link: str = "ideal", fragment_loss: float = 0.0) -> list[dict]:
    """PSNR and SSIM of every receiver at every SNR (its own channel), seeded, no warnings
    for SNRs outside training ranges (the sweep asks for them on purpose)."""
    rows = []
    for ri, r in enumerate(codec.config.receivers):
        for snr in snrs_db:
            rng = np.random.default_rng([seed, ri, int(round(snr * 100)) + 10_000])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SnrRangeWarning)
                out = semantic_transmit(codec, images, channel=r.channel, snr_db=float(snr), rng=rng,
                                        receiver=ri, csi=r.csi, link=link, fragment_loss=fragment_loss)
            rows.append({"receiver": r.name, "channel": r.channel, "snr_db": float(snr),
                         "psnr_db": float(np.mean(psnr_db(images, out))),
                         "ssim": float(np.mean(ssim(images, out)))})
    return rows


def fallback_image(cfg: CodecConfig, n: int = 256, seed: int = EVAL_SEED + 1, *, views: ViewSource) -> np.ndarray:
    """What a digital receiver shows when it has nothing: the mean view (per pixel) of
    ``n`` renders disjoint from the evaluation set, the best guess without information."""
    return np.rint(render_eval_images(cfg, n, views=views, seed=seed).mean(axis=0)).astype(np.uint8)


def sweep(codecs: dict[str, SemanticCodec], *, views: ViewSource, n_images: int, snrs_db: Sequence[float],
          channels: Sequence[str] = ("awgn", "rayleigh"), digital: bool = True,
          schemes: Sequence[str] | None = None, digital_uses: Sequence[int] | None = None,
          progress: bool = True, link: str = "ideal") -> list[dict]:
    """Rows of the evaluation table for every codec (named) and, per bandwidth ratio present
    (or per entry of ``digital_uses``), every digital scheme with the same channel uses."""
    from tqdm import tqdm

    rows: list[dict] = []
    ratios: dict[int, CodecConfig] = {}
    for c in codecs.values():
        ratios.setdefault(c.config.channel_uses, c.config)
    if digital_uses:
        ratios = {int(u): ratios.get(int(u)) or CodecConfig(bandwidth_ratio=int(u) / (64 * 64 * 3))
                  for u in digital_uses}
    jobs = [("sem", name, ch) for name in codecs for ch in channels]
    if digital:
        from .digital import DIGITAL_SCHEMES, HevcIntra

        schemes = list(schemes or DIGITAL_SCHEMES)
        jobs += [("dig", (uses, s), ch) for uses in ratios for s in schemes for ch in channels]
    images_by_cfg: dict[tuple, np.ndarray] = {}
    fallback_by_cfg: dict[tuple, np.ndarray] = {}
    hevc_cache: dict = {}
    hevc = None
    bar = tqdm(total=len(jobs) * len(snrs_db), desc="codec-eval", disable=not progress, dynamic_ncols=True)
    for kind, what, ch in jobs:
        cfg = codecs[what].config if kind == "sem" else ratios[what[0]]
        key = (cfg.image_height_px, cfg.image_width_px)
        if key not in images_by_cfg:
            images_by_cfg[key] = render_eval_images(cfg, n_images, views=views)
        images = images_by_cfg[key]
        for snr in snrs_db:
            rng = np.random.default_rng([EVAL_SEED, CHANNEL_SEED[ch], int(round(snr * 100)) + 10_000])
            base = {"channel": ch, "snr_db": float(snr), "bandwidth_ratio": cfg.channel_uses / (key[0] * key[1] * 3),
                    "channel_uses": cfg.channel_uses, "n_images": int(images.shape[0])}
            if kind == "sem":
                codec = codecs[what]
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SnrRangeWarning)
                    out = semantic_transmit(codec, images, channel=ch, snr_db=float(snr), rng=rng, link=link)
                row = {**base, "scheme": what, "link": link, "family": codec.manifest.get("kind", "codec"),
                       "payload_bytes": float(codec.config.payload_bytes), "n_fallback": 0}
            else:
                from .digital import digital_transmit

                uses, s = what
                if key not in fallback_by_cfg:
                    fallback_by_cfg[key] = fallback_image(cfg, views=views)
                hevc = hevc or HevcIntra(*key)
                res = digital_transmit(images, scheme=s, channel_uses=uses, channel=ch, snr_db=float(snr), rng=rng,
                                       fallback=fallback_by_cfg[key], hevc=hevc, source_cache=hevc_cache)
                out = res.images
                row = {**base, "scheme": s, "family": "digital", "payload_bytes": float(res.payload_bytes.mean()),
                       "n_fallback": res.n_fallback, "n_link_failures": res.n_link_failures,
                       "n_undecodable": res.n_undecodable, "n_no_fit": res.n_no_fit,
                       "mean_quality": float(res.quality[res.quality >= 0].mean()) if np.any(res.quality >= 0) else -1.0}
            row["psnr_db"] = float(np.mean(psnr_db(images, out)))
            row["ssim"] = float(np.mean(ssim(images, out)))
            rows.append(row)
            bar.update()
    bar.close()
    return rows


CHANNEL_SEED = {"awgn": 1, "rayleigh": 2}


def write_table(rows: list[dict], out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    keys = ["channel_uses", "bandwidth_ratio", "channel", "snr_db", "scheme", "family", "psnr_db", "ssim",
            "payload_bytes", "n_fallback", "n_link_failures", "n_undecodable", "n_no_fit", "mean_quality", "n_images"]
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})


def plot(rows: list[dict], img_dir: Path, prefix: str = "codec") -> list[Path]:
    """One PNG per (bandwidth ratio, metric): AWGN and Rayleigh side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for uses in sorted({r["channel_uses"] for r in rows}):
        sub = [r for r in rows if r["channel_uses"] == uses]
        ratio = sub[0]["bandwidth_ratio"]
        for metric, label in (("psnr_db", "PSNR (dB)"), ("ssim", "SSIM")):
            fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
            for ax, ch in zip(axes, ("awgn", "rayleigh")):
                for scheme in dict.fromkeys(r["scheme"] for r in sub):
                    pts = sorted((r["snr_db"], r[metric]) for r in sub if r["scheme"] == scheme and r["channel"] == ch)
                    if not pts:
                        continue
                    fam = next(r["family"] for r in sub if r["scheme"] == scheme)
                    style = "-o" if fam != "digital" else "--s"
                    ax.plot(*zip(*pts), style, ms=3, lw=1.6 if fam != "digital" else 1.0, label=scheme)
                ax.set_title(f"{ch.upper()}{' (fade known at rx)' if ch == 'rayleigh' else ''}")
                ax.set_xlabel("SNR Es/N0 (dB)")
                ax.grid(alpha=0.3)
            axes[0].set_ylabel(label)
            axes[0].legend(fontsize=8, loc="lower right")
            fig.suptitle(f"64x64 leader views, {uses} channel uses per image (bandwidth ratio 1/{round(1 / ratio)})")
            fig.tight_layout()
            p = img_dir / f"{prefix}_{metric.split('_')[0]}_k{uses}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            paths.append(p)
    return paths


def main(argv: list[str] | None = None, *, views: ViewSource) -> int:
    p = argparse.ArgumentParser(prog="codec-eval", description="Sweep semantic codecs and the digital baseline "
                                "over AWGN and Rayleigh; write results.json/.csv and PNG plots.")
    p.add_argument("--codecs", nargs="*", default=["models/codec_ppo.pt", "models/codec_mse.pt",
                                                   "models/codec_ppo_scratch.pt", "models/codec_ppo_r12.pt",
                                                   "models/codec_mse_r12.pt"],
                   help="shipped codec files; digital schemes are run for each bandwidth ratio among them")
    p.add_argument("--images", type=int, default=32, help="evaluation views (fixed seed)")
    p.add_argument("--snr-min", type=float, default=-5.0)
    p.add_argument("--snr-max", type=float, default=20.0)
    p.add_argument("--snr-step", type=float, default=1.0)
    p.add_argument("--channels", nargs="+", default=["awgn", "rayleigh"])
    p.add_argument("--schemes", nargs="*", help="digital schemes (default: all four)")
    p.add_argument("--no-digital", action="store_true")
    p.add_argument("--digital-uses", nargs="*", type=int,
                   help="channel uses for the digital schemes (default: those of the codecs)")
    p.add_argument("--merge", nargs="*", default=[],
                   help="results.json files of earlier runs whose rows join this table and its plots")
    p.add_argument("--out", default="docs/eval", help="directory for results.json and results.csv")
    p.add_argument("--img-dir", default="docs/img", help="directory for the PNG plots")
    p.add_argument("--link", choices=("ideal", "radio"), default="ideal",
                   help="semantic path: 'radio' adds the shim's requantisation after the channel (comms.codec.link)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.snr_step <= 0 or args.snr_max < args.snr_min:
        print("codec-eval: need snr-step > 0 and snr-max >= snr-min", file=sys.stderr)
        return 2
    codecs = {}
    for path in args.codecs or []:
        c = load_codec(path)
        codecs[Path(path).stem] = c
    snrs = [float(s) for s in np.round(np.arange(args.snr_min, args.snr_max + 1e-9, args.snr_step), 3)]
    t0 = time.time()
    rows = sweep(codecs, views=views, n_images=args.images, snrs_db=snrs, channels=args.channels, digital=not args.no_digital,
                 schemes=args.schemes, digital_uses=args.digital_uses, progress=not args.no_progress, link=args.link)
    for m in args.merge:
        rows += json.loads(Path(m).read_text())
    write_table(rows, Path(args.out))
    paths = plot(rows, Path(args.img_dir))
    print(f"codec-eval: {len(rows)} rows in {time.time() - t0:.0f} s -> {args.out}/results.json, results.csv; "
          f"plots: {', '.join(str(p) for p in paths)}")
    return 0
