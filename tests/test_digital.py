"""Digital baseline: link plans, HEVC bit counting and round trip, LDPC + QAM over the channels,
failures counted and answered with the fallback image."""

import numpy as np
import pytest

from comms.codec.digital import (DIGITAL_SCHEMES, LENGTH_FIELD_BITS, DigitalScheme, HevcIntra, digital_transmit,
                           link_plan)


def _smooth_images(n, seed=0):
    """Camera-like test images: smooth colour fields plus a few discs and mild noise."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:64, 0:64] / 64.0
    out = np.empty((n, 64, 64, 3), np.uint8)
    for i in range(n):
        f = 0.5 + 0.25 * np.sin(2 * np.pi * (rng.uniform(0.5, 2) * u + rng.uniform(0.5, 2) * v) + rng.uniform(0, 6))
        img = np.stack([f * 120 + 40, f * 90 + 60, f * 60 + 40], -1)
        for _ in range(3):
            cu, cv, r = rng.uniform(8, 56, 2).tolist() + [rng.uniform(4, 9)]
            img[(u * 64 - cu) ** 2 + (v * 64 - cv) ** 2 < r * r] = rng.uniform(40, 180, 3)
        out[i] = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return out


def _psnr(a, b):
    return 10 * np.log10(255 ** 2 / np.mean((a.astype(float) - b.astype(float)) ** 2))


@pytest.fixture(scope="module")
def hevc():
    return HevcIntra(64, 64)


@pytest.fixture(scope="module")
def cache():
    """HEVC fits shared across tests: source coding does not depend on the channel."""
    return {}


def test_link_plan_reproduces_the_paper_codewords():
    p = link_plan(DIGITAL_SCHEMES["ldpc13_4qam"], 2304)
    assert (p.n_blocks, p.n, p.k) == (1, 4608, 1536)
    p = link_plan(DIGITAL_SCHEMES["ldpc23_16qam"], 1152)
    assert (p.n_blocks, p.n, p.k) == (1, 4608, 3072)
    p = link_plan(DIGITAL_SCHEMES["ldpc23_16qam"], 4096)  # 16384 coded bits -> 4 blocks of 4096
    assert (p.n_blocks, p.n, p.k) == (4, 4096, 2730)
    for s in DIGITAL_SCHEMES.values():
        for uses in (512, 1024, 777):
            p = link_plan(s, uses)
            assert p.channel_uses_used <= uses and p.n <= s.max_codeword_bits
            assert p.k / p.n == pytest.approx(s.rate, abs=1e-3)
            assert p.payload_bytes == (p.info_bits - LENGTH_FIELD_BITS) // 8
    with pytest.raises(ValueError, match="code rate"):
        DigitalScheme("x", 3, 2, 2)


def test_parameter_sets_are_constant_so_only_slices_are_counted(hevc):
    imgs = _smooth_images(3)
    heads = set()
    for q in (0, 40, 90):
        for im in imgs:
            data = hevc._heif(im, q)
            heads.add(data[:hevc._mdat(data)[0]].replace(data[hevc._len_field[0]:hevc._len_field[0] + hevc._len_field[1]], b""))
    # everything before mdat is the same up to the item's length field: nothing else to send
    assert len({h[:hevc._len_field[0]] for h in heads}) == 1


def test_hevc_round_trip_and_budget_fit(hevc):
    im = _smooth_images(1, seed=4)[0]
    nal = hevc.encode(im, 60)
    assert hevc.counted_bytes(nal) == len(nal) - 4 + 2
    assert _psnr(hevc.decode(nal), im) > 30
    for budget in (60, 150, 400):
        q, nal = hevc.fit(im, budget)
        assert hevc.counted_bytes(nal) <= budget
        if q < 100:
            assert hevc.counted_bytes(hevc.encode(im, q + 1)) > budget
    assert hevc.fit(im, 5) is None
    assert _psnr(hevc.decode(hevc.fit(im, 400)[1]), im) > _psnr(hevc.decode(hevc.fit(im, 60)[1]), im)
    with pytest.raises(ValueError, match="undecodable"):
        hevc.decode(nal[:4] + bytes(len(nal) - 4))


@pytest.mark.parametrize("scheme", list(DIGITAL_SCHEMES))
@pytest.mark.parametrize("channel", ["awgn", "rayleigh"])
def test_high_snr_is_error_free_and_low_snr_falls_back(hevc, cache, scheme, channel):
    imgs = _smooth_images(2, seed=1)
    fb = np.full((64, 64, 3), 100, np.uint8)
    good = digital_transmit(imgs, scheme=scheme, channel_uses=512, channel=channel, snr_db=40.0,
                            rng=np.random.default_rng(0), fallback=fb, hevc=hevc, source_cache=cache)
    assert good.n_fallback == 0
    for i in range(2):  # what arrives is exactly what HEVC made within the budget
        q, nal = cache[(imgs[i].tobytes().__hash__(), link_plan(DIGITAL_SCHEMES[scheme], 512).payload_bytes)]
        np.testing.assert_array_equal(good.images[i], hevc.decode(nal))
        assert good.payload_bytes[i] == hevc.counted_bytes(nal) and good.quality[i] == q
    bad = digital_transmit(imgs, scheme=scheme, channel_uses=512, channel=channel, snr_db=-8.0,
                           rng=np.random.default_rng(0), fallback=fb, hevc=hevc, source_cache=cache)
    assert bad.n_link_failures == 2
    np.testing.assert_array_equal(bad.images, np.repeat(fb[None], 2, 0))


def test_cliff_between_thresholds(hevc, cache):
    """4-QAM rate 1/3 (threshold ~0 dB) works at 3 dB where 16-QAM rate 2/3 (~10 dB) fails."""
    imgs = _smooth_images(6, seed=2)
    fb = np.full((64, 64, 3), 100, np.uint8)
    kw = dict(channel_uses=1024, channel="awgn", snr_db=3.0, fallback=fb, hevc=hevc, source_cache=cache)
    robust = digital_transmit(imgs, scheme="ldpc13_4qam", rng=np.random.default_rng(1), **kw)
    fast = digital_transmit(imgs, scheme="ldpc23_16qam", rng=np.random.default_rng(1), **kw)
    assert robust.n_link_failures == 0 and fast.n_link_failures == 6
    assert fast.payload_bytes.sum() > 3 * robust.payload_bytes.sum()


def test_bad_input(hevc):
    with pytest.raises(ValueError, match="uint8"):
        digital_transmit(np.zeros((1, 64, 64, 3), np.float32), scheme="ldpc13_4qam", channel_uses=512,
                         channel="awgn", snr_db=0, rng=np.random.default_rng(0),
                         fallback=np.zeros((64, 64, 3), np.uint8), hevc=hevc)
    with pytest.raises(KeyError):
        digital_transmit(_smooth_images(1), scheme="ldpc12_8psk", channel_uses=512, channel="awgn", snr_db=0,
                         rng=np.random.default_rng(0), fallback=np.zeros((64, 64, 3), np.uint8), hevc=hevc)
