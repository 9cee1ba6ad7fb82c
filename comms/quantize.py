"""Uniform scalar quantisation of real channel values for transport in MAVLink payloads.

The semantic encoder emits real channel values (two per complex channel use). Over the
wire each value travels as an unsigned code of ``bits`` bits from a mid-rise quantiser
over [-scale, scale]; values outside are clipped. Mid-rise (no code at exactly 0) keeps the
quantiser symmetric, so it adds no bias to zero-mean symbols.
"""

from __future__ import annotations

import numpy as np

__all__ = ["quantize", "dequantize", "quantization_noise_power", "MAX_BITS"]

MAX_BITS = 16


def _check(bits: int, scale: float) -> None:
    if not isinstance(bits, (int, np.integer)) or not 1 <= int(bits) <= MAX_BITS:
        raise ValueError(f"bits must be an integer in 1..{MAX_BITS}, got {bits!r}")
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be a finite positive number, got {scale!r}")


def quantize(x: np.ndarray, bits: int, scale: float) -> np.ndarray:
    """Map real values to uint16 codes 0 .. 2**bits - 1 (clipped at +-scale).

    NaN is refused: a NaN symbol is a bug upstream, and silently sending code 0 would hide it.
    """
    _check(bits, scale)
    x = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise ValueError("quantize: input contains NaN or infinite values")
    levels = 1 << int(bits)
    step = 2.0 * scale / levels
    codes = np.floor((x + scale) / step)
    return np.clip(codes, 0, levels - 1).astype(np.uint16)


def dequantize(codes: np.ndarray, bits: int, scale: float) -> np.ndarray:
    """Inverse of :func:`quantize`: each code maps to the centre of its cell (float32)."""
    _check(bits, scale)
    codes = np.asarray(codes)
    levels = 1 << int(bits)
    if codes.size and (codes.min() < 0 or codes.max() >= levels):
        raise ValueError(f"dequantize: codes outside 0..{levels - 1}")
    step = 2.0 * scale / levels
    return ((codes.astype(np.float64) + 0.5) * step - scale).astype(np.float32)


def quantization_noise_power(bits: int, scale: float) -> float:
    """Variance of the granular error of the quantiser, step**2 / 12 (no clipping)."""
    _check(bits, scale)
    step = 2.0 * scale / (1 << int(bits))
    return step * step / 12.0
