"""Channel models on complex baseband symbols: power normalisation, AWGN, Rayleigh block fading.

One set of numbers, two implementations: numpy (the radio shim, evaluation) and torch
(training, differentiable in the transmitted symbols). Conventions shared by both:

- A complex channel use is carried as two consecutive real values ``(re, im)``; the real
  layout is ``[re0, im0, re1, im1, ...]`` on the last axis.
- Symbols are normalised to unit average power per image (row), so ``snr_db`` is Es/N0.
- AWGN adds circular complex Gaussian noise of variance ``N0 = 10**(-snr_db/10)``
  (``N0/2`` per real dimension).
- Rayleigh block fading draws one fade ``h ~ CN(0, 1)`` per image and receiver and gives
  ``y = h x + n``. With ``csi=True`` the receiver knows ``h`` and equalises (zero forcing,
  ``y / h``); with ``csi=False`` it gets ``y`` as it is and the decoder must cope.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CHANNEL_KINDS",
    "real_to_complex",
    "complex_to_real",
    "normalize_power_np",
    "apply_channel_np",
    "normalize_power_torch",
    "apply_channel_torch",
    "noise_variance",
]

CHANNEL_KINDS = ("awgn", "rayleigh")

# Below this fade magnitude zero-forcing would amplify noise without bound; clamp it.
_MIN_FADE = 1e-3


def _check_kind(kind: str) -> None:
    if kind not in CHANNEL_KINDS:
        raise ValueError(f"unknown channel kind {kind!r}; choose one of {CHANNEL_KINDS}")


def noise_variance(snr_db):
    """N0 for unit-power symbols at Es/N0 = snr_db (works on floats, arrays and tensors)."""
    return 10.0 ** (-snr_db / 10.0)


def real_to_complex(x: np.ndarray) -> np.ndarray:
    """``[..., 2k]`` real (re, im interleaved) to ``[..., k]`` complex64."""
    x = np.asarray(x)
    if x.shape[-1] % 2:
        raise ValueError(f"real layout needs an even last axis, got {x.shape[-1]}")
    return (x[..., 0::2] + 1j * x[..., 1::2]).astype(np.complex64)


def complex_to_real(z: np.ndarray) -> np.ndarray:
    """``[..., k]`` complex to ``[..., 2k]`` float32 (re, im interleaved)."""
    z = np.asarray(z)
    out = np.empty(z.shape[:-1] + (2 * z.shape[-1],), dtype=np.float32)
    out[..., 0::2] = z.real
    out[..., 1::2] = z.imag
    return out


def normalize_power_np(z: np.ndarray) -> np.ndarray:
    """Scale each row (last axis) to unit mean |z|^2."""
    z = np.asarray(z)
    p = np.mean(np.abs(z) ** 2, axis=-1, keepdims=True)
    return (z / np.sqrt(np.maximum(p, 1e-12))).astype(np.complex64)


def apply_channel_np(z: np.ndarray, *, kind: str, snr_db: float, rng: np.random.Generator,
                     csi: bool = True) -> tuple[np.ndarray, complex]:
    """Send one image's unit-power symbols ``z`` (shape ``[k]``) over one link.

    Returns ``(received, h)``: the received symbols (equalised when ``csi``) and the fade
    (``1`` for AWGN). One call is one image to one receiver, so one Rayleigh fade.
    """
    _check_kind(kind)
    if not np.isfinite(snr_db):
        raise ValueError(f"snr_db must be finite, got {snr_db!r}")
    z = np.asarray(z, dtype=np.complex64)
    n0 = noise_variance(float(snr_db))
    noise = (rng.standard_normal(z.shape) + 1j * rng.standard_normal(z.shape)) * np.sqrt(n0 / 2)
    if kind == "awgn":
        return (z + noise).astype(np.complex64), complex(1.0)
    h = complex((rng.standard_normal() + 1j * rng.standard_normal()) / np.sqrt(2.0))
    y = h * z + noise
    if csi:
        h_eq = h if abs(h) >= _MIN_FADE else _MIN_FADE * h / max(abs(h), 1e-30)
        y = y / h_eq
    return y.astype(np.complex64), h


def normalize_power_torch(x: "torch.Tensor") -> "torch.Tensor":
    """Real layout ``[B, 2k]``: scale each row to unit mean power per complex symbol."""
    import torch  # torch is imported lazily: the radio shim uses only the numpy side

    p = x.pow(2).sum(dim=-1, keepdim=True) / (x.shape[-1] // 2)
    return x / torch.sqrt(p.clamp_min(1e-12))


def apply_channel_torch(x: "torch.Tensor", *, kind: str, snr_db, generator: "torch.Generator | None" = None,
                        csi: bool = True) -> "torch.Tensor":
    """Batched channel in real layout ``[B, 2k]``; ``snr_db`` is a float or a ``[B]`` tensor.

    Differentiable in ``x`` (the MSE-trained codec backpropagates through it); one Rayleigh
    fade per row.
    """
    import torch

    _check_kind(kind)
    b = x.shape[0]
    snr = torch.as_tensor(snr_db, dtype=x.dtype, device=x.device)
    if snr.ndim == 0:
        snr = snr.expand(b)
    std = torch.sqrt(noise_variance(snr) / 2.0).unsqueeze(-1)
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device) * std
    if kind == "awgn":
        return x + noise
    h = torch.randn((b, 2), generator=generator, dtype=x.dtype, device=x.device) / np.sqrt(2.0)
    hr, hi = h[:, :1], h[:, 1:]
    xr, xi = x[:, 0::2], x[:, 1::2]
    yr = hr * xr - hi * xi + noise[:, 0::2]
    yi = hr * xi + hi * xr + noise[:, 1::2]
    if csi:
        mag2 = (hr * hr + hi * hi).clamp_min(_MIN_FADE ** 2)
        yr, yi = (yr * hr + yi * hi) / mag2, (yi * hr - yr * hi) / mag2
    return torch.stack((yr, yi), dim=-1).reshape(x.shape)
