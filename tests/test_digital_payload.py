"""The digital baseline as flown: image -> QAM symbols -> channel -> image, with a real CRC."""

import numpy as np
import pytest

from comms.channel import apply_channel_np
from comms.codec.digital_payload import DigitalImageLink, estimate_noise_variance
from sitl.camera import CameraModel, sample_training_views


@pytest.fixture(scope="module")
def image():
    imgs, _ = sample_training_views(CameraModel(), 1, np.random.default_rng(0), scenario_names=("dense",))
    return imgs[0]


@pytest.mark.parametrize("bits", [2, 4])
def test_blind_noise_estimate_tracks_the_snr(bits):
    from comms.codec.digital_payload import _constellation
    rng = np.random.default_rng(1)
    pts = _constellation(bits)
    x = pts[rng.integers(0, len(pts), 4000)]
    # decisions go wrong near 16-QAM's cliff and bias the estimate low (documented): check above it
    for snr_db in ((10.0, 15.0, 20.0) if bits == 2 else (15.0, 20.0)):
        y, _ = apply_channel_np(x, kind="awgn", snr_db=snr_db, rng=rng)
        assert estimate_noise_variance(y, bits) == pytest.approx(10 ** (-snr_db / 10), rel=0.25)


def test_round_trip_above_and_failure_below_the_cliff(image):
    link = DigitalImageLink("ldpc23_16qam", 512)
    x, quality = link.encode(image, np.random.default_rng(2))
    assert x.shape == (link.plan.channel_uses_used,) and quality > 0
    ok = link.decode(apply_channel_np(x, kind="awgn", snr_db=20.0, rng=np.random.default_rng(3))[0])
    assert ok is not None and ok.shape == image.shape
    # an HEVC picture of a few hundred bytes, clearly better than the mean image (no information).
    # Measured: HEVC 31.37 dB, the mean image 24.79 dB on this view
    from comms.codec.evaluate import fallback_image, psnr_db
    from comms.codec.semantic import CodecConfig
    from experiments.codec_views import render_views

    psnr = psnr_db(image[None], ok[None])[0]
    mean_psnr = psnr_db(image[None], fallback_image(CodecConfig(), views=render_views)[None])[0]
    assert 24.0 < mean_psnr < 26.0 and psnr > mean_psnr + 4.0, (psnr, mean_psnr)
    bad = [link.decode(apply_channel_np(x, kind="awgn", snr_db=0.0, rng=np.random.default_rng(s))[0])
           for s in range(3)]
    assert bad == [None, None, None]  # below the cliff: CRC catches it, no garbage image


def test_refuses_unknown_scheme_and_wrong_length(image):
    with pytest.raises(ValueError, match="choose one of"):
        DigitalImageLink("turbo", 512)
    link = DigitalImageLink("ldpc13_4qam", 512)
    assert link.decode(np.zeros(10, np.complex64)) is None
