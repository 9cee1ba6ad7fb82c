"""Every shipped codec loads through the one loader and holds its manifest's quality floor
on the fixed seeded evaluation set (the same views, seeds and path as the trainer's final
evaluation: render_eval_images + quantised transport + seeded channel), and every trained
codec beats the mean image (what a receiver shows with no information) by a margin."""

from pathlib import Path

import numpy as np
import pytest

from comms.codec.semantic import CODEC_KINDS, load_codec
from comms.codec.evaluate import EVAL_SEED, evaluate_semantic, fallback_image, psnr_db, render_eval_images, ssim
from experiments.codec_views import render_views

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted(MODELS.glob("codec_*.pt"))
ABLATIONS = {"codec_ppo_scratch"}
"""Shipped as a measured negative result (docs/codec.md: PPO from random init left the encoder
at its init): it scores the mean image (24.8-25.7 dB vs 24.8), so only its own floor is checked."""

MARGIN_DB = {-5.0: 2.0, 0.0: 2.0}
"""PSNR a trained codec must gain over the mean image, per SNR (4 dB from 5 dB up). Measured
(2026-12, this suite's views): mean image 24.80 dB / SSIM 0.495; the worst trained codec
27.39 dB at -5 dB, 28.30 at 0, 29.37 at 5 (codec_mse, Rayleigh): 0.6 dB of slack or more."""
SSIM_MARGIN = 0.05  # measured: mean image 0.495, worst trained codec 0.599 (codec_mse, Rayleigh, -5 dB)


@pytest.fixture(scope="module")
def mean_image_scores():
    """PSNR and SSIM of the mean view (``fallback_image``: 256 renders disjoint from the evaluation
    set) on each codec's evaluation views, keyed by what those views depend on."""
    cache = {}

    def score(codec, images):
        key = (codec.config.image_height_px, codec.config.image_width_px, images.shape[0])
        if key not in cache:
            fb = np.broadcast_to(fallback_image(codec.config, views=render_views), images.shape).copy()
            cache[key] = (float(np.mean(psnr_db(images, fb))), float(np.mean(ssim(images, fb))))
        return cache[key]

    return score


def test_the_default_codecs_are_shipped():
    names = {p.name for p in SHIPPED}
    assert {"codec_ppo.pt", "codec_mse.pt"} <= names, f"missing shipped codecs in {MODELS}: {names}"


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_codec_holds_its_quality_floor(path, mean_image_scores):
    codec = load_codec(path)
    man = codec.manifest
    assert man["kind"] in CODEC_KINDS and man["size_bytes"] < 1_500_000
    train = man["config"]["train"]
    floors = man["metrics"]["quality_floor_psnr_db"]
    images = render_eval_images(codec.config, train["eval_images"], views=render_views, scenario_names=train["scenario_names"])
    # a codec trained through the radio link (issue 29) is held to its floor on that link
    rows = evaluate_semantic(codec, images, snrs_db=train["eval_snrs_db"], seed=EVAL_SEED,
                             link=train.get("link", "ideal"))
    got = {f"{r['receiver']}@{r['snr_db']:g}": r["psnr_db"] for r in rows}
    assert set(got) == set(floors)
    low = {k: (round(got[k], 2), floors[k]) for k in floors if got[k] < floors[k]}
    assert not low, f"{path.name}: PSNR below the manifest's floor (got, floor): {low}"
    assert all(0.0 < r["ssim"] <= 1.0 for r in rows)
    if path.stem in ABLATIONS:
        return
    # graceful degradation: a trained codec beats the mean image at every SNR, down to -5 dB
    mean_psnr, mean_ssim = mean_image_scores(codec, images)
    assert 24.0 < mean_psnr < 26.0, mean_psnr  # the baseline itself is the one measured
    short = {f"{r['receiver']}@{r['snr_db']:g}": (round(r["psnr_db"], 2), round(r["ssim"], 3)) for r in rows
             if r["psnr_db"] < mean_psnr + MARGIN_DB.get(r["snr_db"], 4.0) or r["ssim"] < mean_ssim + SSIM_MARGIN}
    assert not short, (f"{path.name}: not clearly better than the mean image ({mean_psnr:.2f} dB, SSIM "
                       f"{mean_ssim:.3f}): {short}")
