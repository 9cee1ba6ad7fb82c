"""The digital baseline as the flying stack carries it: one image <-> QAM symbols of one payload.

The leader HEVC-codes its frame at the best quality that fits the link plan of
``comms.codec.digital`` (the same channel uses as the semantic codec), prefixes a 16-bit length
and a CRC-16 of the bitstream, LDPC-encodes and QAM-maps it; the symbols travel in a
``Scheme.DIGITAL`` payload and the shim's channel acts on them like on semantic symbols.
A follower equalised by the shim estimates its noise variance blindly (decision-directed,
from the distance of each symbol to the nearest constellation point), demaps softly, BP
decodes, checks the CRC and decodes the HEVC bitstream. Any failure returns None: the
follower then has no image for that frame (counted), just as the evaluation's fallback.

Unlike the evaluation's genie check, a real receiver needs the CRC: it costs 16 of the
information bits.
"""

from __future__ import annotations

import binascii
import math
import struct

import numpy as np

from .digital import DIGITAL_SCHEMES, HevcIntra, _link

__all__ = ["DigitalImageLink", "estimate_noise_variance"]


def _constellation(bits_per_symbol: int) -> np.ndarray:
    m = int(round(math.sqrt(2 ** bits_per_symbol)))
    levels = np.arange(-(m - 1), m, 2, dtype=np.float64)
    pts = (levels[:, None] + 1j * levels[None, :]).reshape(-1)
    return pts / np.sqrt(np.mean(np.abs(pts) ** 2))  # unit average energy, as Sionna's mapper


def estimate_noise_variance(y: np.ndarray, bits_per_symbol: int) -> float:
    """Decision-directed N0: mean squared distance to the nearest constellation point.

    Biased low at very low SNR (decisions fall on wrong points); there the LDPC code fails
    anyway, so the bias costs nothing that matters.
    """
    pts = _constellation(bits_per_symbol)
    d2 = np.abs(np.asarray(y)[:, None] - pts[None, :]) ** 2
    return float(max(d2.min(axis=1).mean(), 1e-4))


class DigitalImageLink:
    """HEVC + 5G LDPC + QAM for one image per payload (Sionna and pillow-heif loaded lazily)."""

    def __init__(self, scheme: str, channel_uses: int, *, height_px: int = 64, width_px: int = 64) -> None:
        if scheme not in DIGITAL_SCHEMES:
            raise ValueError(f"unknown digital scheme {scheme!r}; choose one of {sorted(DIGITAL_SCHEMES)}")
        self.scheme = DIGITAL_SCHEMES[scheme]
        self.link = _link(scheme, int(channel_uses))
        self.plan = self.link.plan
        self.hevc = HevcIntra(height_px, width_px)
        self.max_body_bytes = max(0, (self.plan.info_bits - 32) // 8)  # 16-bit length + CRC-16

    def encode(self, image: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int] | None:
        """Image uint8 [H,W,3] -> (complex symbols [channel_uses_used], HEVC quality), or None
        if even the lowest quality does not fit."""
        fit = self.hevc.fit(image, self.max_body_bytes + 2)  # counted size = body + its 16-bit length
        if fit is None:
            return None
        quality, nal = fit
        body = nal[4:]
        if len(body) > self.max_body_bytes:
            return None
        frame = struct.pack(">HH", len(body), binascii.crc_hqx(body, 0xFFFF)) + body
        bits = np.unpackbits(np.frombuffer(frame, np.uint8))
        fill = rng.integers(0, 2, self.plan.info_bits - bits.size, dtype=np.uint8)
        return self.link.modulate(np.concatenate([bits, fill])[None])[0], quality

    def decode(self, y: np.ndarray) -> np.ndarray | None:
        """Received (equalised) complex symbols -> image uint8 [H,W,3], or None on any failure."""
        y = np.asarray(y, np.complex64).reshape(-1)
        if y.size != self.plan.channel_uses_used:
            return None
        no = estimate_noise_variance(y, self.scheme.bits_per_symbol)
        bits = self.link.demodulate(y[None], np.array([no]))[0]
        data = np.packbits(bits[: (bits.size // 8) * 8]).tobytes()
        length, crc = struct.unpack(">HH", data[:4])
        body = data[4:4 + length]
        if length > self.max_body_bytes or binascii.crc_hqx(body, 0xFFFF) != crc:
            return None
        try:
            return self.hevc.decode(struct.pack(">I", len(body)) + body)
        except ValueError:
            return None
