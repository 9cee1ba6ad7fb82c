"""Channel models: measured SNR and fade statistics against configuration, numpy vs torch."""

import numpy as np
import pytest
import torch

from comms.channel import (apply_channel_np, apply_channel_torch, complex_to_real,
                           normalize_power_np, normalize_power_torch, real_to_complex)
from comms.quantize import dequantize, quantization_noise_power, quantize


def _unit_symbols(rng, k):
    return normalize_power_np(rng.standard_normal(k) + 1j * rng.standard_normal(k))


@pytest.mark.parametrize("snr_db", [-5.0, 0.0, 10.0, 20.0])
def test_awgn_numpy_measured_snr(snr_db):
    rng = np.random.default_rng(1)
    z = _unit_symbols(rng, 200_000)
    y, h = apply_channel_np(z, kind="awgn", snr_db=snr_db, rng=rng)
    assert h == 1
    measured = 10 * np.log10(np.mean(np.abs(z) ** 2) / np.mean(np.abs(y - z) ** 2))
    assert measured == pytest.approx(snr_db, abs=0.1)


def test_rayleigh_numpy_fade_statistics_and_equalisation():
    rng = np.random.default_rng(2)
    z = _unit_symbols(rng, 64)
    fades = np.array([apply_channel_np(z, kind="rayleigh", snr_db=60.0, rng=rng)[1] for _ in range(20_000)])
    # CN(0,1): E|h|^2 = 1, |h|^2 is exponential so P(|h|^2 < 1) = 1 - e^-1, phase uniform.
    assert np.mean(np.abs(fades) ** 2) == pytest.approx(1.0, abs=0.03)
    assert np.mean(np.abs(fades) ** 2 < 1.0) == pytest.approx(1 - np.exp(-1), abs=0.015)
    assert abs(np.mean(fades)) < 0.03
    y, _ = apply_channel_np(z, kind="rayleigh", snr_db=60.0, rng=rng, csi=True)
    assert np.max(np.abs(y - z)) < 0.05  # high SNR + known fade: equalised back


def test_rayleigh_without_csi_keeps_the_fade():
    rng = np.random.default_rng(3)
    z = _unit_symbols(rng, 64)
    y, h = apply_channel_np(z, kind="rayleigh", snr_db=80.0, rng=rng, csi=False)
    np.testing.assert_allclose(y, h * z, atol=1e-3)


@pytest.mark.parametrize("kind", ["awgn", "rayleigh"])
def test_torch_matches_numpy_statistics(kind):
    g = torch.Generator().manual_seed(4)
    x = normalize_power_torch(torch.randn(4000, 128, generator=g))
    assert torch.allclose(x.pow(2).sum(-1) / 64, torch.ones(4000), atol=1e-5)
    snr_db = torch.full((4000,), 5.0)
    y = apply_channel_torch(x, kind=kind, snr_db=snr_db, generator=g, csi=False)
    # received power = fade power * 1 + N0; E|h|^2 = 1 for Rayleigh
    n0 = 10 ** -0.5
    rx_power = (y.pow(2).sum(-1) / 64).mean().item()
    assert rx_power == pytest.approx(1 + n0, rel=0.05)
    if kind == "awgn":
        measured = 10 * np.log10(1 / ((y - x).pow(2).sum(-1) / 64).mean().item())
        assert measured == pytest.approx(5.0, abs=0.1)


def test_torch_channel_is_differentiable_and_snr_per_row():
    x = torch.randn(3, 8, requires_grad=True)
    y = apply_channel_torch(normalize_power_torch(x), kind="rayleigh", snr_db=torch.tensor([0.0, 10.0, 20.0]))
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_real_complex_layout_round_trip():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((3, 10)).astype(np.float32)
    np.testing.assert_array_equal(complex_to_real(real_to_complex(x)), x)
    assert real_to_complex(x)[0, 1] == pytest.approx(x[0, 2] + 1j * x[0, 3])


def test_unknown_kind_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="awgn"):
        apply_channel_np(np.ones(4, np.complex64), kind="rician", snr_db=0.0, rng=np.random.default_rng())


@pytest.mark.parametrize("bits", [2, 4, 8, 12])
def test_quantiser_error_matches_theory(bits):
    rng = np.random.default_rng(6)
    x = rng.uniform(-2.0, 2.0, 100_000)
    codes = quantize(x, bits, 2.0)
    assert codes.max() < 2 ** bits
    err = dequantize(codes, bits, 2.0) - x
    assert np.mean(err ** 2) == pytest.approx(quantization_noise_power(bits, 2.0), rel=0.05)
    assert abs(np.mean(err)) < 2.0 / 2 ** bits * 0.05


def test_quantiser_clips_and_refuses_nan():
    assert quantize(np.array([-9.0, 9.0]), 4, 1.0).tolist() == [0, 15]
    with pytest.raises(ValueError, match="NaN"):
        quantize(np.array([np.nan]), 4, 1.0)
    with pytest.raises(ValueError, match="bits"):
        quantize(np.zeros(2), 0, 1.0)
