"""Issue 29: the SNR-adaptive codec (blind SNR estimate, FiLM, erasure mask), growing it from a
plain codec, the link as the radio sends it (comms.codec.link) and training through it."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from comms.codec.link import fake_quantize, fragment_ranges, radio_link_np, radio_link_torch
from comms.codec.semantic import (CodecConfig, SemanticCodec, build_decoder, build_encoder, estimate_snr_db,
                                  grow_state_dicts, load_codec)
from comms.channel import apply_channel_torch, normalize_power_torch
from comms.quantize import dequantize, quantize
from comms.radio.framing import data_fragment_count, fragment_symbol_range
from experiments.codec_views import render_views, train_main

SMALL = {"conv_channels": (8, 8, 8)}


def _plain_and_grown(**cfg_over):
    torch.manual_seed(0)
    plain = SemanticCodec(CodecConfig(**SMALL))
    cfg = dataclasses.replace(CodecConfig(**SMALL), arch="adaptive", **cfg_over)
    enc, decs = build_encoder(cfg), [build_decoder(cfg) for _ in cfg.receivers]
    # the grown parts start as the identity: randomise the old parts only
    grow_state_dicts(plain, cfg, enc, decs)
    return plain, SemanticCodec(cfg, enc, decs)


def test_grown_codec_computes_what_the_plain_one_does():
    plain, grown = _plain_and_grown()
    images = render_views(4, np.random.default_rng(5))
    sym = plain.encode(images)
    assert np.array_equal(sym, grown.encode(images))
    for r in range(2):
        assert np.array_equal(plain.decode(sym, receiver=r), grown.decode(sym, receiver=r))


def test_grown_codec_with_more_channel_uses_keeps_the_old_latents():
    plain, grown = _plain_and_grown(bandwidth_ratio=1152 / 12288)
    assert grown.config.channel_uses == 1152 and grown.config.latent_channels == 36
    w0 = plain.encoder.linear.linear.weight
    assert torch.equal(grown.encoder.linear.linear.weight[:16], w0)
    with pytest.raises(ValueError, match="plain codec into an adaptive"):
        grow_state_dicts(grown, grown.config, grown.encoder, grown.decoders)


@pytest.mark.parametrize("snr,spread", [(-5.0, 1.0), (5.0, 1.5), (15.0, 5.0)])
def test_blind_snr_estimate_tracks_the_snr(snr, spread):
    g = torch.Generator().manual_seed(3)
    x = normalize_power_torch(torch.randn(64, 1024, generator=g))
    y = apply_channel_torch(x, kind="awgn", snr_db=snr, generator=g)
    est = estimate_snr_db(y)
    # 512 complex samples per image: unbiased, and its spread grows with the SNR (the
    # signal-noise cross term dominates a small N0); the decoder barely changes up there
    assert abs(float(est.median()) - snr) < 0.5 and float((est - snr).abs().max()) < spread
    # erased values (zeros) are left out of the estimate when the mask says so
    mask = torch.zeros_like(y)
    mask[:, :300] = 1.0
    est_m = estimate_snr_db(y * (1 - mask), mask)
    assert abs(float(est_m.median()) - snr) < 0.7
    assert float(estimate_snr_db(y * (1 - mask)).median()) > snr + 0.5 or snr < 0  # unmasked: biased


def test_fake_quantize_is_the_radio_quantiser_with_a_straight_through_gradient():
    x = torch.linspace(-4.0, 4.0, 1001, requires_grad=True)
    q = fake_quantize(x, 8, 3.0, ste=True)
    ref = dequantize(quantize(x.detach().numpy(), 8, 3.0), 8, 3.0)
    assert np.allclose(q.detach().numpy(), ref, atol=1e-6)
    q.sum().backward()
    inside = (x.detach().abs() <= 3.0).numpy()
    assert np.all(x.grad.numpy()[inside] == 1.0) and np.all(x.grad.numpy()[~inside] == 0.0)


def test_fragments_are_the_radios():
    got = fragment_ranges(1024, 8)
    assert got == [fragment_symbol_range(i, 1024, 8) for i in range(data_fragment_count(1024, 8))]
    assert len(got) == 5 and got[0] == (0, 244) and got[-1] == (976, 1024)


def test_radio_link_erases_whole_fragments_and_requantises():
    sym = normalize_power_torch(torch.randn(200, 1024, generator=torch.Generator().manual_seed(1)))
    y, m = radio_link_torch(sym, kind="awgn", snr_db=30.0, csi=True, bits=8, scale=3.0, fragment_loss=0.3,
                            gen=torch.Generator().manual_seed(2), ste=False)
    ranges = fragment_ranges(1024, 8)
    for a, e in ranges:  # a fragment is lost whole or not at all
        assert torch.all(m[:, a:e] == m[:, a:a + 1])
    lost = m[:, [a for a, _ in ranges]].mean()
    assert 0.2 < float(lost) < 0.4
    assert torch.all(y[m.bool()] == 0)
    kept = y[~m.bool()].numpy()
    step = 6.0 / 256
    assert np.allclose(((kept + 3.0) / step - 0.5) % 1.0, 0.0, atol=1e-3)  # cell centres: requantised
    yn, mn = radio_link_np(sym.numpy(), kind="rayleigh", snr_db=0.0, csi=True, bits=8, scale=3.0,
                           fragment_loss=0.3, rng=np.random.default_rng(0))
    assert mn.dtype == bool and np.all(yn[mn] == 0) and np.abs(yn).max() <= 3.0


def test_adaptive_decoder_uses_the_mask():
    _, grown = _plain_and_grown()
    d = grown.decoders[0]
    with torch.no_grad():
        d.linear.linear.weight.normal_()  # the mask's weights start at zero; make them count
    sym = grown.encode(render_views(2, np.random.default_rng(6)))
    mask = np.zeros(sym.shape, bool)
    mask[:, :244] = True
    a = grown.decode(sym, receiver=0, erasure_mask=mask, as_float=True)
    b = grown.decode(np.where(mask, 0.0, sym), receiver=0, as_float=True)
    assert not np.allclose(a, b)


def _tiny(tmp_path, algo, **over):
    train = {"algo": algo, "rounds": 2, "batch_size": 4, "pool_size": 16, "pool_refresh": 4,
             "eval_images": 2, "eval_snrs_db": [0.0, 10.0], "eval_every": 1, "ckpt_every": 1,
             "finetune_updates": 1, "samples_per_image": 2, "local_updates": 1, "ppo_epochs": 2, "init_from": "",
             "run_dir": str(tmp_path / f"run_{algo}"), "out": str(tmp_path / f"codec_{algo}.pt"),
             "link": "radio", "fragment_loss_max": 0.2, "lr_decay": "cosine", **over}
    p = tmp_path / f"{algo}.json"
    p.write_text(json.dumps({"codec": {"conv_channels": [8, 8, 8], "arch": "adaptive"}, "train": train}))
    return p


@pytest.mark.parametrize("algo", ["ppo", "mse"])
def test_smoke_training_through_the_radio_link(tmp_path, algo):
    assert train_main(["--config", str(_tiny(tmp_path, algo)), "--no-progress"]) == 0
    codec = load_codec(tmp_path / f"codec_{algo}.pt")
    assert codec.config.arch == "adaptive" and "requantised" in codec.manifest["eval_recipe"]


def test_resume_through_the_radio_link_is_exact(tmp_path):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    a = _tiny(tmp_path / "a", "mse", rounds=3)
    train_main(["--config", str(a), "--no-progress"])
    b = _tiny(tmp_path / "b", "mse", rounds=3)
    train_main(["--config", str(b), "--no-progress", "--rounds", "1"])
    train_main(["--config", str(b), "--no-progress", "--resume"])
    sa = load_codec(tmp_path / "a" / "codec_mse.pt").state_dicts()
    sb = load_codec(tmp_path / "b" / "codec_mse.pt").state_dicts()
    for net in sa:
        for k in sa[net]:
            assert torch.equal(sa[net][k], sb[net][k]), (net, k)


def test_bad_link_settings_fail_loudly():
    from comms.codec.train_config import TrainConfig

    with pytest.raises(ValueError, match="link must be"):
        TrainConfig(link="wifi")
    with pytest.raises(ValueError, match="needs link = 'radio'"):
        TrainConfig(fragment_loss_max=0.1)
    with pytest.raises(ValueError, match="arch must be"):
        CodecConfig(arch="big")


def test_shipped_adaptive_codec_shrugs_off_a_lost_fragment():
    """Quality: the shipped SNR-adaptive MSE codec, trained with fragment erasures and told the
    mask, loses under 0.8 dB when a whole data fragment (244 of 1024 values) is lost, and at
    least 0.3 dB less than the plain codec it was grown from. Measured (32 held-out views, no
    channel noise): adaptive 31.21 -> 30.65 dB, plain 31.17 -> 30.00 dB."""
    from comms.codec.evaluate import psnr_db, render_eval_images

    new, old = load_codec("models/codec_mse_adaptive_s1.pt"), load_codec("models/codec_mse_eq_s1.pt")
    images = render_eval_images(new.config, 32, views=render_views)
    drop = {}
    for name, c in (("new", new), ("old", old)):
        s = c.encode(images)
        m = np.zeros(s.shape, bool)
        m[:, 244:488] = True
        drop[name] = float(np.mean(psnr_db(images, c.decode(s)))) - float(np.mean(psnr_db(images, c.decode(s, erasure_mask=m))))
    assert drop["new"] < 0.8 and drop["old"] - drop["new"] > 0.3, drop
