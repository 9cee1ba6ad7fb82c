"""The link as the radio sends it, for training and evaluating the semantic codec (issue 29).

What ``comms.radio`` does to one image's payload, step by step (``shim_core._channel_per_receiver``
and ``comms.radio.framing``):

1. the leader quantises each real value to ``bits_per_value`` bits over +-``quant_scale``;
2. the shim dequantises, applies the channel (AWGN or Rayleigh, one fade per image and
   receiver, zero forcing when the fade is known) and **quantises again** with the same
   bits and scale (so a noisy value beyond +-scale is clipped);
3. the values travel in data fragments of ``symbols_per_fragment(bits)`` consecutive values
   (244 at 8 bits: 1024 values = 5 fragments); a lost fragment erases its values, which the
   follower zeroes and marks in the erasure mask.

``radio_link_torch`` is that chain on a batch in torch: the quantisers are straight-through
(``ste=True``: the forward pass is the exact quantiser, the backward pass the identity inside
+-scale and zero where it clips), so MSE training gets relaxed gradients; PPO calls it without
gradients and gets the exact reward. ``radio_link_np`` is the same chain in numpy with the
shim's own functions, for evaluation. Fragment losses are independent per fragment
(the radio's Bernoulli loss model; the header is assumed received: an image whose header is
lost is not decoded at all, by either scheme).
"""

from __future__ import annotations

import numpy as np
import torch

from ..channel import apply_channel_np, apply_channel_torch, complex_to_real, real_to_complex
from ..quantize import dequantize, quantize

__all__ = ["fragment_ranges", "fake_quantize", "radio_link_torch", "radio_link_np", "LINKS"]

LINKS = ("ideal", "radio")
"""'ideal': float symbols through the channel (issue 3's training); 'radio': the chain above."""


def fragment_ranges(n_real: int, bits: int) -> list[tuple[int, int]]:
    """``[start, stop)`` of the values each data fragment carries (``comms.radio.framing``)."""
    from ..radio.framing import data_fragment_count, fragment_symbol_range

    return [fragment_symbol_range(i, n_real, bits) for i in range(data_fragment_count(n_real, bits))]


def fake_quantize(x: torch.Tensor, bits: int, scale: float, *, ste: bool) -> torch.Tensor:
    """``dequantize(quantize(x))`` in torch (mid-rise, clipped at +-scale); straight-through
    gradient when ``ste`` (identity inside the range, zero where clipped)."""
    levels = 1 << int(bits)
    step = 2.0 * scale / levels
    codes = torch.floor((x + scale) / step).clamp(0, levels - 1)
    q = (codes + 0.5) * step - scale
    if not ste:
        return q.detach() if x.requires_grad else q
    xc = x.clamp(-scale, scale)
    return xc + (q - xc).detach()


def _erasure_mask(b: int, n_real: int, bits: int, loss: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    ranges = fragment_ranges(n_real, bits)
    lost = torch.rand((b, len(ranges)), generator=gen) < loss[:, None]
    mask = torch.zeros(b, n_real)
    for j, (a, e) in enumerate(ranges):
        mask[:, a:e] = lost[:, j:j + 1].float()
    return mask


def radio_link_torch(tx: torch.Tensor, *, kind: str, snr_db, csi: bool, bits: int, scale: float,
                     fragment_loss, gen: torch.Generator, ste: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit-power symbols [B, 2k] -> (received values with erased ones zeroed, mask [B, 2k]).

    ``snr_db`` and ``fragment_loss`` are floats or [B] tensors (per image)."""
    b, n = tx.shape
    q = fake_quantize(tx, bits, scale, ste=ste)
    y = apply_channel_torch(q, kind=kind, snr_db=snr_db, generator=gen, csi=csi)
    y = fake_quantize(y, bits, scale, ste=ste)
    loss = torch.as_tensor(fragment_loss, dtype=torch.float32)
    if loss.ndim == 0:
        loss = loss.expand(b)
    if float(loss.max()) <= 0.0:
        return y, torch.zeros_like(y)
    mask = _erasure_mask(b, n, bits, loss, gen)
    return y * (1.0 - mask), mask


def radio_link_np(symbols: np.ndarray, *, kind: str, snr_db: float, csi: bool, bits: int, scale: float,
                  fragment_loss: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The same chain in numpy with the radio's functions, per image: [B, 2k] float ->
    (received values, erasure mask bool). Channel draws first, then the fragment losses, per image."""
    codes = quantize(symbols, bits, scale)
    out = np.empty(codes.shape, np.float32)
    mask = np.zeros(codes.shape, bool)
    ranges = fragment_ranges(codes.shape[1], bits)
    for i in range(codes.shape[0]):
        z = real_to_complex(dequantize(codes[i], bits, scale))
        y, _ = apply_channel_np(z, kind=kind, snr_db=snr_db, rng=rng, csi=csi)
        out[i] = dequantize(quantize(complex_to_real(y), bits, scale), bits, scale)
        if fragment_loss > 0:
            for (a, e), lost in zip(ranges, rng.random(len(ranges)) < fragment_loss):
                mask[i, a:e] = lost
    out[mask] = 0.0
    return out, mask
