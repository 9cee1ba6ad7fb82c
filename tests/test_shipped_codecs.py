"""Every shipped codec loads through the one loader and holds its manifest's quality floor
on the fixed seeded evaluation set (the same views, seeds and path as the trainer's final
evaluation: render_eval_images + quantised transport + seeded channel)."""

from pathlib import Path

import pytest

from comms.codec.semantic import CODEC_KINDS, load_codec
from comms.codec.evaluate import EVAL_SEED, evaluate_semantic, render_eval_images
from sitl.codec_views import render_views

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted(MODELS.glob("codec_*.pt"))


def test_the_default_codecs_are_shipped():
    names = {p.name for p in SHIPPED}
    assert {"codec_ppo.pt", "codec_mse.pt"} <= names, f"missing shipped codecs in {MODELS}: {names}"


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_codec_holds_its_quality_floor(path):
    codec = load_codec(path)
    man = codec.manifest
    assert man["kind"] in CODEC_KINDS and man["size_bytes"] < 1_500_000
    train = man["config"]["train"]
    floors = man["metrics"]["quality_floor_psnr_db"]
    images = render_eval_images(codec.config, train["eval_images"], views=render_views, scenario_names=train["scenario_names"])
    rows = evaluate_semantic(codec, images, snrs_db=train["eval_snrs_db"], seed=EVAL_SEED)
    got = {f"{r['receiver']}@{r['snr_db']:g}": r["psnr_db"] for r in rows}
    assert set(got) == set(floors)
    low = {k: (round(got[k], 2), floors[k]) for k in floors if got[k] < floors[k]}
    assert not low, f"{path.name}: PSNR below the manifest's floor (got, floor): {low}"
    # graceful degradation: the semantic codec never collapses at the bottom of the range
    for r in rows:
        assert r["psnr_db"] > 20.0 and 0.0 < r["ssim"] <= 1.0
