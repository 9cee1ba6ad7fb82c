"""Semantic codec: config validation, symbol contract, bad input, transport, the loader."""

import json
import warnings

import numpy as np
import pytest
import torch

from comms.codec.semantic import (CodecConfig, Decoder, Encoder, ReceiverConfig, SemanticCodec, SnrRangeWarning,
                         load_codec)
from comms.codec.evaluate import psnr_db, semantic_transmit, ssim
from comms.codec.weights import WeightsError, manifest_path, save_weights


def _codec(seed=0, **over):
    torch.manual_seed(seed)
    return SemanticCodec(CodecConfig(**over))


def _images(n=3, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)


def test_default_config_is_the_documented_one():
    cfg = CodecConfig()
    assert (cfg.channel_uses, cfg.n_real, cfg.latent_channels, cfg.payload_bytes) == (512, 1024, 16, 1024)
    assert [r.channel for r in cfg.receivers] == ["awgn", "rayleigh"]
    r12 = CodecConfig(bandwidth_ratio=1 / 12)
    assert (r12.channel_uses, r12.payload_bytes) == (1024, 2048)
    assert CodecConfig(bits_per_value=6).payload_bytes == 768


def test_config_round_trips_and_rejects_bad_values():
    cfg = CodecConfig(bandwidth_ratio=1 / 12, bits_per_value=6)
    assert CodecConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown keys .*'widht'"):
        CodecConfig.from_dict({"widht": 3})
    with pytest.raises(ValueError, match="integer k"):
        CodecConfig(bandwidth_ratio=0.01)
    with pytest.raises(ValueError, match="channel must be one of"):
        ReceiverConfig("x", "rician")
    with pytest.raises(ValueError, match="unique"):
        CodecConfig(receivers=(ReceiverConfig("a"), ReceiverConfig("a")))
    with pytest.raises(ValueError, match="multiple of 8"):
        CodecConfig(image_height_px=60)


def test_encode_gives_unit_power_deterministic_symbols():
    c = _codec()
    img = _images(4)
    s1, s2 = c.encode(img), c.encode(img)
    assert s1.shape == (4, 1024) and s1.dtype == np.float32
    np.testing.assert_array_equal(s1, s2)
    # unit mean power per complex channel use
    np.testing.assert_allclose((s1 ** 2).sum(1) / 512, 1.0, rtol=1e-5)
    np.testing.assert_allclose(c.encode(img.astype(np.float32) / 255), s1, atol=1e-6)


def test_decode_shapes_and_range():
    c = _codec()
    out = c.decode(c.encode(_images(2)), receiver="rayleigh")
    assert out.shape == (2, 64, 64, 3) and out.dtype == np.uint8
    f = c.decode(c.encode(_images(2)), as_float=True)
    assert f.min() >= 0 and f.max() <= 1


@pytest.mark.parametrize("bad, match", [
    (np.zeros((2, 64, 64), np.uint8), "must be \\[B, 64, 64, 3\\]"),
    (np.zeros((2, 3, 64, 64), np.uint8), "channels last"),
    (np.zeros((2, 64, 64, 3), np.int32), "dtype int32"),
    (np.full((1, 64, 64, 3), 2.0, np.float32), "must lie in \\[0, 1\\]"),
    (np.full((1, 64, 64, 3), np.nan, np.float32), "NaN"),
])
def test_encode_rejects_bad_images(bad, match):
    with pytest.raises(ValueError, match=match):
        _codec().encode(bad)


def test_decode_rejects_bad_symbols_and_accepts_erasures():
    c = _codec()
    s = c.encode(_images(2))
    for v in (np.nan, np.inf):
        bad = s.copy()
        bad[1, 7] = v
        with pytest.raises(ValueError, match="NaN or infinite"):
            c.decode(bad)
    with pytest.raises(ValueError, match=r"\[B, 1024\]"):
        c.decode(s[:, :1000])
    with pytest.raises(ValueError, match="no receiver named"):
        c.decode(s, receiver="lidar")
    # lost fragments: NaN in erased slots is fine, the rest decodes
    lost = s.copy()
    mask = np.zeros_like(s, bool)
    mask[:, 512:] = True
    lost[mask] = np.nan
    out = c.decode(lost, erasure_mask=mask)
    np.testing.assert_array_equal(out, c.decode(np.where(mask, 0, s)))
    with pytest.raises(ValueError, match="erasure_mask must have"):
        c.decode(s, erasure_mask=mask[:, :10])


def test_snr_outside_trained_range_warns():
    c = _codec()
    s = c.encode(_images(1))
    with pytest.warns(SnrRangeWarning, match="outside receiver 'awgn'"):
        c.decode(s, snr_db=30.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c.decode(s, snr_db=10.0)


def test_transport_quantisation_round_trip():
    c = _codec()
    s = c.encode(_images(3))
    codes = c.quantize_payload(s)
    assert codes.max() < 256 and codes.shape == s.shape
    step = 2 * c.config.quant_scale / 256
    back = c.dequantize_payload(codes)
    inside = np.abs(s) < c.config.quant_scale
    assert np.max(np.abs(back - s)[inside]) <= step / 2 + 1e-6


@pytest.fixture(scope="module")
def shipped_ppo_and_views():
    """The shipped codec_ppo, 8 of its evaluation views, and the mean image's PSNR on each."""
    from pathlib import Path

    from comms.codec.evaluate import fallback_image, render_eval_images
    from experiments.codec_views import render_views

    torch.set_num_threads(1)
    codec = load_codec(Path(__file__).resolve().parents[1] / "models" / "codec_ppo.pt")
    images = render_eval_images(codec.config, 8, views=render_views,
                                scenario_names=codec.manifest["config"]["train"]["scenario_names"])
    mean = np.broadcast_to(fallback_image(codec.config, views=render_views), images.shape)
    return codec, images, psnr_db(images, mean)


@pytest.mark.parametrize("channel", ["awgn", "rayleigh"])
def test_flying_path_over_each_channel(channel, shipped_ppo_and_views):
    # the path as it flies (encode, 8-bit transport, channel, the channel's decoder) with the
    # shipped codec: it must beat the mean image (no information) by a margin at 10 dB.
    # Measured on these 8 views: mean image 24.63 dB; codec_ppo 30.57 (AWGN), 30.34 (Rayleigh),
    # at least 5.1 dB better than the mean image on every view
    c, img, mean_psnr = shipped_ppo_and_views
    out = semantic_transmit(c, img, channel=channel, snr_db=10.0, rng=np.random.default_rng(0))
    assert out.shape == img.shape and out.dtype == np.uint8
    gain = psnr_db(img, out) - mean_psnr
    assert np.mean(gain) > 4.0 and np.all(gain > 3.0), np.round(gain, 2)  # every view, not just on average
    assert 0.65 < np.mean(ssim(img, out)) <= 1.0  # measured 0.71 (AWGN) / 0.70 (Rayleigh); mean image 0.50


def _save(codec, path, kind="codec_ppo", config=None):
    return save_weights(path, kind=kind, config=config or {"codec": codec.config.to_dict(), "train": {}},
                        state_dicts=codec.state_dicts(), metrics={}, storage_dtype="float16",
                        extra_manifest={"seed": 0, "command": "test", "data_recipe": "random"})


def test_loader_round_trip_and_refusals(tmp_path):
    c = _codec(3)
    p = tmp_path / "codec_ppo.pt"
    _save(c, p)
    loaded = load_codec(p)
    img = _images(2)
    # float16 storage: symbols agree closely, decoded images within a level or two
    np.testing.assert_allclose(loaded.encode(img), c.encode(img), atol=2e-2)
    assert np.abs(loaded.decode(c.encode(img)).astype(int) - c.decode(c.encode(img))).max() <= 3
    with pytest.raises(WeightsError, match="'codec_ppo' model, but a 'codec_mse'"):
        load_codec(p, kind="codec_mse")
    with pytest.raises(WeightsError, match="payload_bytes is 1024, expected 512"):
        load_codec(p, expect={"payload_bytes": 512})
    data = p.read_bytes()
    p.write_bytes(data[:-100])
    with pytest.raises(WeightsError, match="truncated"):
        load_codec(p)


def test_loader_refuses_config_that_does_not_fit_tensors(tmp_path):
    c = _codec()
    p = tmp_path / "c.pt"
    cfg = c.config.to_dict()
    cfg["bandwidth_ratio"] = 1 / 12  # manifest says 1024 uses, tensors are for 512
    _save(c, p, config={"codec": cfg, "train": {}})
    with pytest.raises(WeightsError, match="do not fit"):
        load_codec(p)
    cfg["nonsense"] = 1
    _save(c, p, config={"codec": cfg, "train": {}})
    with pytest.raises(WeightsError, match="unknown keys"):
        load_codec(p)


def test_loader_refuses_non_codec_kind(tmp_path):
    c = _codec()
    p = tmp_path / "d.pt"
    _save(c, p, kind="detector")
    with pytest.raises(WeightsError, match="not a codec"):
        load_codec(p)
    manifest_path(p).unlink()
    with pytest.raises(WeightsError, match="missing"):
        load_codec(p)


def test_networks_have_the_paper_layers():
    cfg = CodecConfig()
    enc, dec = Encoder(cfg), Decoder(cfg)
    kinds = [type(m).__name__ for m in enc.modules()]
    assert "Conv2d" in kinds and "ReLU" in kinds and "Linear" in kinds
    assert isinstance(list(dec.body)[-1], torch.nn.Sigmoid)
    assert isinstance(enc.distribution(torch.zeros(1, 3, 64, 64)), torch.distributions.Normal)


def test_ssim_matches_an_independent_scipy_oracle():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(5)
    a = _images(2, 1)
    b = np.clip(a.astype(int) + rng.integers(-40, 40, a.shape), 0, 255).astype(np.uint8)

    def oracle(x, y):
        x, y = x.astype(float) / 255, y.astype(float) / 255
        vals = []
        for ch in range(3):
            f = lambda z: gaussian_filter(z, 1.5, truncate=3.5)[5:-5, 5:-5]  # 11 taps, valid region
            mx, my = f(x[..., ch]), f(y[..., ch])
            sxx, syy, sxy = f(x[..., ch] ** 2) - mx ** 2, f(y[..., ch] ** 2) - my ** 2, f(x[..., ch] * y[..., ch]) - mx * my
            c1, c2 = 0.01 ** 2, 0.03 ** 2
            vals.append(np.mean((2 * mx * my + c1) * (2 * sxy + c2) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2))))
        return np.mean(vals)

    got = ssim(a, b)
    np.testing.assert_allclose(got, [oracle(a[i], b[i]) for i in range(2)], rtol=2e-5)
    np.testing.assert_allclose(ssim(a, a), 1.0, rtol=1e-5)
    assert psnr_db(a, a)[0] > 100


def test_eval_cli_smoke_writes_table_and_plots(tmp_path):
    from experiments.codec_views import eval_main

    c = _codec(1)
    p = tmp_path / "codec_mse.pt"
    _save(c, p, kind="codec_mse")
    rc = eval_main(["--codecs", str(p), "--images", "2", "--snr-min", "-5", "--snr-max", "20", "--snr-step", "25",
                    "--schemes", "ldpc13_4qam", "--channels", "awgn", "--out", str(tmp_path / "ev"),
                    "--img-dir", str(tmp_path / "img"), "--no-progress"])
    assert rc == 0
    rows = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert {r["scheme"] for r in rows} == {"codec_mse", "ldpc13_4qam"} and len(rows) == 4
    dig = [r for r in rows if r["family"] == "digital"]
    assert dig[0]["snr_db"] == -5 and dig[0]["n_fallback"] == 2  # below the 4-QAM r1/3 threshold
    assert dig[1]["n_fallback"] == 0 and 0 < dig[1]["payload_bytes"] <= 40
    assert (tmp_path / "ev" / "results.csv").exists() and (tmp_path / "img" / "codec_psnr_k512.png").exists()
