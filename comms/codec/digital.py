"""The digital baseline: HEVC intra image coding + 5G NR LDPC + QAM over the same channels.

Owns, for one image and a budget of ``channel_uses`` complex channel uses (the same number
the semantic codec gets):

1. **Link plan** (:func:`link_plan`): ``channel_uses * bits_per_symbol`` coded bits split into
   the fewest 5G LDPC codewords of at most ``max_codeword_bits`` (4608, the paper's length;
   shorter when the budget is smaller) at code rate 1/3 or 2/3; the information bits of all
   blocks are the image's bit budget.
2. **Source coding** (:class:`HevcIntra`): HEVC intra (x265 through pillow-heif; BPG is the
   same HEVC intra coding in another container) at the highest quality whose bitstream fits
   the budget. *Bits counted*: the HEVC slice NAL unit(s) plus a 16-bit length field. The
   VPS/SPS/PPS parameter sets are identical for every image and quality at a given size
   (checked in tests), so, like the semantic decoder's weights, they are known to the
   receiver and not sent; the HEIF boxes (~370 B) are container overhead and not sent
   either. The receiver rebuilds a HEIF file from a template around the received NAL units.
3. **Channel coding and modulation** (:class:`DigitalLink`, Sionna ``sionna-no-rt``):
   LDPC5GEncoder (with the 5G bit interleaver for the QAM order), 4-QAM or 16-QAM (unit
   average energy), the channel of ``comms.channel`` (AWGN, or Rayleigh block fading with
   the fade known at the receiver), soft APP demapping with the per-image noise variance
   ``N0 / |h|^2`` after equalisation, 20-iteration BP decoding.
4. **Failure**: a failed block carrying payload bits (detected by comparing with the sent
   bits: a genie CRC, which costs the baseline no CRC bits), a bitstream libde265 cannot
   decode, or an image that does not fit even at the lowest quality all give the receiver's
   fallback image, and each kind is counted.

Sionna and pillow-heif are imported lazily: the flying stack never needs them.
"""

from __future__ import annotations

import io
import math
import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..channel import apply_channel_np, noise_variance

__all__ = [
    "DigitalScheme",
    "DIGITAL_SCHEMES",
    "LinkPlan",
    "link_plan",
    "HevcIntra",
    "DigitalLink",
    "DigitalResult",
    "digital_transmit",
    "LENGTH_FIELD_BITS",
]

LENGTH_FIELD_BITS = 16
"""Bits that tell the receiver how many payload bytes follow (the budget is < 8 KB)."""


@dataclass(frozen=True)
class DigitalScheme:
    """One digital configuration: 5G LDPC code rate and QAM order."""

    name: str
    rate_num: int
    rate_den: int
    bits_per_symbol: int
    """2 = 4-QAM, 4 = 16-QAM."""
    max_codeword_bits: int = 4608
    """The paper's codeword length ((1536, 4608) and (3072, 4608))."""
    bp_iterations: int = 20

    def __post_init__(self) -> None:
        if self.bits_per_symbol not in (2, 4, 6):
            raise ValueError(f"{self.name}: bits_per_symbol must be 2, 4 or 6, got {self.bits_per_symbol}")
        if not 0 < self.rate_num < self.rate_den:
            raise ValueError(f"{self.name}: code rate {self.rate_num}/{self.rate_den} must be in (0, 1)")

    @property
    def rate(self) -> float:
        return self.rate_num / self.rate_den

    @property
    def label(self) -> str:
        return f"LDPC {self.rate_num}/{self.rate_den} + {2 ** self.bits_per_symbol}-QAM"


DIGITAL_SCHEMES: dict[str, DigitalScheme] = {
    s.name: s for s in (
        DigitalScheme("ldpc13_4qam", 1, 3, 2),
        DigitalScheme("ldpc23_4qam", 2, 3, 2),
        DigitalScheme("ldpc13_16qam", 1, 3, 4),
        DigitalScheme("ldpc23_16qam", 2, 3, 4),
    )
}


@dataclass(frozen=True)
class LinkPlan:
    n_blocks: int
    n: int
    """Coded bits per block."""
    k: int
    """Information bits per block."""
    channel_uses_used: int

    @property
    def info_bits(self) -> int:
        return self.n_blocks * self.k

    @property
    def payload_bytes(self) -> int:
        """Bytes of HEVC bitstream that fit, after the length field."""
        return max(0, (self.info_bits - LENGTH_FIELD_BITS) // 8)


def link_plan(scheme: DigitalScheme, channel_uses: int) -> LinkPlan:
    """Fewest equal LDPC blocks that fill ``channel_uses`` QAM symbols at ``scheme``'s rate."""
    if channel_uses < 16:
        raise ValueError(f"channel_uses must be >= 16, got {channel_uses}")
    coded = channel_uses * scheme.bits_per_symbol
    n_blocks = math.ceil(coded / scheme.max_codeword_bits)
    # each block a whole number of QAM symbols, so blocks map to symbols without straddling
    n = (coded // n_blocks) // scheme.bits_per_symbol * scheme.bits_per_symbol
    k = (n * scheme.rate_num) // scheme.rate_den
    return LinkPlan(n_blocks, n, k, n_blocks * n // scheme.bits_per_symbol)


# ---------------------------------------------------------------------------------------
# HEVC intra source coding
# ---------------------------------------------------------------------------------------
def _boxes(data: bytes, start: int = 0, end: int | None = None):
    """Top-level ISO-BMFF boxes: yield (type, offset, size, header_size)."""
    end = len(data) if end is None else end
    off = start
    while off + 8 <= end:
        size, typ = struct.unpack(">I4s", data[off:off + 8])
        hdr = 8
        if size == 1:
            size, hdr = struct.unpack(">Q", data[off + 8:off + 16])[0], 16
        elif size == 0:
            size = end - off
        if size < hdr:
            raise ValueError("malformed box")
        yield typ.decode("latin1"), off, size, hdr
        off += size


class HevcIntra:
    """HEVC intra coding of small RGB images with pillow-heif's x265 (4:2:0, 8 bit).

    ``encode`` returns the slice NAL units (each with a 4-byte length prefix stripped and
    re-added on decode; the count reported is NAL bytes + the 16-bit length field).
    """

    def __init__(self, height_px: int, width_px: int, chroma: str = "420"):
        import pillow_heif  # lazy: only the baseline needs it

        self._ph = pillow_heif
        self.size = (width_px, height_px)
        self.chroma = chroma
        ref = self._heif(np.zeros((height_px, width_px, 3), np.uint8), 50)
        self._template, self._len_field = self._make_template(ref)

    def _heif(self, image: np.ndarray, quality: int) -> bytes:
        h = self._ph.from_bytes(mode="RGB", size=self.size, data=np.ascontiguousarray(image).tobytes())
        buf = io.BytesIO()
        h.save(buf, quality=int(quality), chroma=self.chroma)
        return buf.getvalue()

    @staticmethod
    def _mdat(data: bytes) -> tuple[int, int, int]:
        for typ, off, size, hdr in _boxes(data):
            if typ == "mdat":
                return off, size, hdr
        raise ValueError("HEIF file without mdat")

    def _make_template(self, ref: bytes) -> tuple[bytes, tuple[int, int]]:
        """Everything before mdat, and where in it the item's extent length is stored."""
        m_off, m_size, _ = self._mdat(ref)
        if m_off + m_size != len(ref):
            raise ValueError("expected mdat to be the last box of the HEIF file")
        prefix = ref[:m_off]
        meta = next((o, s, h) for t, o, s, h in _boxes(prefix) if t == "meta")
        # meta is a FullBox: 4 bytes version/flags before its children
        iloc = next((o, s, h) for t, o, s, h in _boxes(prefix, meta[0] + meta[2] + 4, meta[0] + meta[1]) if t == "iloc")
        p = iloc[0] + iloc[2]
        version = prefix[p]
        p += 4
        sizes = prefix[p] << 8 | prefix[p + 1]
        off_size, len_size, base_size, idx_size = sizes >> 12, (sizes >> 8) & 15, (sizes >> 4) & 15, sizes & 15
        p += 2
        count = struct.unpack(">H", prefix[p:p + 2])[0] if version < 2 else struct.unpack(">I", prefix[p:p + 4])[0]
        p += 2 if version < 2 else 4
        if count != 1:
            raise ValueError(f"expected one item in iloc, found {count}")
        p += 2 if version < 2 else 4  # item_ID
        if version in (1, 2):
            p += 2  # construction_method
        p += 2 + base_size  # data_reference_index, base_offset
        extents = struct.unpack(">H", prefix[p:p + 2])[0]
        p += 2
        if extents != 1:
            raise ValueError(f"expected one extent, found {extents}")
        if version in (1, 2) and idx_size:
            p += idx_size
        p += off_size
        return prefix, (p, len_size)

    def encode(self, image: np.ndarray, quality: int) -> bytes:
        """The coded bitstream of ``image`` at x265 ``quality`` (0..100): NAL units with their
        4-byte length prefixes, as they sit in the HEIF mdat."""
        data = self._heif(image, quality)
        off, size, hdr = self._mdat(data)
        return data[off + hdr:off + size]

    @staticmethod
    def counted_bytes(nal: bytes) -> int:
        """Bytes that go over the link: NAL unit bytes (4-byte prefixes dropped, NAL lengths
        are recoverable since the stream is one slice) + the 16-bit length field."""
        n, p, total = 0, 0, 0
        while p + 4 <= len(nal):
            ln = struct.unpack(">I", nal[p:p + 4])[0]
            total += ln
            n += 1
            p += 4 + ln
        extra = 4 * (n - 1)  # more than one NAL would need its length sent too
        return total + extra + LENGTH_FIELD_BITS // 8

    def decode(self, nal: bytes) -> np.ndarray:
        """Rebuild a HEIF file around ``nal`` and decode it; raises ValueError if undecodable."""
        pos, ln = self._len_field
        prefix = bytearray(self._template)
        if len(nal) >= 1 << (8 * ln):
            raise ValueError("bitstream too long for the template's extent length field")
        prefix[pos:pos + ln] = len(nal).to_bytes(ln, "big")
        data = bytes(prefix) + struct.pack(">I4s", 8 + len(nal), b"mdat") + nal
        try:
            img = np.asarray(self._ph.open_heif(io.BytesIO(data), convert_hdr_to_8bit=True).to_pillow().convert("RGB"))
        except Exception as e:  # noqa: BLE001 - libheif raises several kinds; all mean "undecodable"
            raise ValueError(f"undecodable HEVC bitstream: {e}") from None
        if img.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"decoded image has shape {img.shape}")
        return img

    def fit(self, image: np.ndarray, max_bytes: int) -> tuple[int, bytes] | None:
        """Highest quality (0..100) whose counted size is <= ``max_bytes``; None if none fits.

        x265's size is monotone in quality up to small wobbles, so bisect, then step up
        while the next quality still fits.
        """
        fits = lambda q: self.counted_bytes(self.encode(image, q)) <= max_bytes  # noqa: E731
        if not fits(0):
            return None
        lo, hi = 0, 100
        if fits(hi):
            return hi, self.encode(image, hi)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        return lo, self.encode(image, lo)


# ---------------------------------------------------------------------------------------
# LDPC + QAM link
# ---------------------------------------------------------------------------------------
class DigitalLink:
    """5G LDPC + QAM over one channel use budget; batched over images (torch CPU, Sionna)."""

    def __init__(self, scheme: DigitalScheme, channel_uses: int):
        import torch
        from sionna.phy.fec.ldpc import LDPC5GDecoder, LDPC5GEncoder
        from sionna.phy.mapping import Demapper, Mapper

        self._torch = torch
        self.scheme = scheme
        self.plan = link_plan(scheme, channel_uses)
        bps = scheme.bits_per_symbol
        self.encoder = LDPC5GEncoder(self.plan.k, self.plan.n, num_bits_per_symbol=bps)
        self.decoder = LDPC5GDecoder(self.encoder, num_iter=scheme.bp_iterations, hard_out=True)
        self.mapper = Mapper("qam", bps)
        self.demapper = Demapper("app", "qam", bps)

    def modulate(self, info_bits: np.ndarray) -> np.ndarray:
        """[B, n_blocks * k] bits -> [B, channel_uses_used] complex64 unit-energy symbols."""
        t = self._torch
        b = info_bits.shape[0]
        u = t.from_numpy(info_bits.reshape(b, self.plan.n_blocks, self.plan.k).astype(np.float32))
        with t.no_grad():
            c = self.encoder(u).reshape(b, -1)
            x = self.mapper(c)
        return x.numpy().astype(np.complex64)

    def demodulate(self, y: np.ndarray, no: np.ndarray) -> np.ndarray:
        """Equalised symbols [B, S] and per-image noise variance [B] -> info bits [B, n_blocks*k]."""
        t = self._torch
        b = y.shape[0]
        with t.no_grad():
            yt = t.from_numpy(np.ascontiguousarray(y).astype(np.complex64))
            not_ = t.from_numpy(np.asarray(no, np.float32)).reshape(b, 1).expand(b, y.shape[1])
            llr = self.demapper(yt, not_)
            u_hat = self.decoder(llr.reshape(b, self.plan.n_blocks, self.plan.n))
        return u_hat.reshape(b, -1).numpy().astype(np.uint8)

    def transmit(self, info_bits: np.ndarray, *, channel: str, snr_db: float,
                 rng: np.random.Generator) -> np.ndarray:
        """Send [B, info_bits] over ``channel`` (one fade per image, known at the receiver)."""
        x = self.modulate(info_bits)
        y = np.empty_like(x)
        no = np.empty(x.shape[0], np.float64)
        n0 = noise_variance(float(snr_db))
        for i in range(x.shape[0]):
            y[i], h = apply_channel_np(x[i], kind=channel, snr_db=snr_db, rng=rng, csi=True)
            # zero-forcing by a scalar fade scales the noise by 1/|h|^2 and loses nothing
            no[i] = n0 / max(abs(h) ** 2, 1e-6)
        return self.demodulate(y, no)


@lru_cache(maxsize=16)
def _link(scheme_name: str, channel_uses: int) -> DigitalLink:
    return DigitalLink(DIGITAL_SCHEMES[scheme_name], channel_uses)


@dataclass
class DigitalResult:
    images: np.ndarray
    """Receiver images uint8 [B,H,W,3] (fallback where the link or the bitstream failed)."""
    payload_bytes: np.ndarray
    """Counted bytes sent per image (0 where nothing fits)."""
    quality: np.ndarray
    """x265 quality per image, -1 where nothing fits."""
    n_link_failures: int = 0
    n_undecodable: int = 0
    n_no_fit: int = 0

    @property
    def n_fallback(self) -> int:
        return self.n_link_failures + self.n_undecodable + self.n_no_fit


def _bytes_to_bits(payload: bytes, n_bits: int, rng: np.random.Generator) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(payload, np.uint8))
    pad = rng.integers(0, 2, n_bits - bits.size, dtype=np.uint8)  # unused bits: random fill
    return np.concatenate([bits, pad])


def digital_transmit(images: np.ndarray, *, scheme: str, channel_uses: int, channel: str, snr_db: float,
                     rng: np.random.Generator, fallback: np.ndarray, hevc: HevcIntra | None = None,
                     source_cache: dict | None = None) -> DigitalResult:
    """Send each image with HEVC + ``scheme`` in ``channel_uses`` over ``channel`` at ``snr_db``.

    ``source_cache`` (dict) memoises the HEVC fit per (image bytes hash, budget), since the
    source coding does not depend on the channel. ``fallback`` [H,W,3] uint8 is what a
    receiver shows when it has nothing.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 [B,H,W,3], got {images.dtype} {images.shape}")
    if fallback.shape != images.shape[1:] or fallback.dtype != np.uint8:
        raise ValueError(f"fallback must be uint8 {images.shape[1:]}, got {fallback.dtype} {fallback.shape}")
    link = _link(scheme, int(channel_uses))
    plan = link.plan
    hevc = hevc or HevcIntra(images.shape[1], images.shape[2])
    cache = source_cache if source_cache is not None else {}
    b = images.shape[0]
    out = np.repeat(fallback[None], b, axis=0)
    sent = np.zeros(b, np.int64)
    quality = np.full(b, -1, np.int64)
    fits: list[tuple[int, bytes] | None] = []
    for i in range(b):
        key = (images[i].tobytes().__hash__(), plan.payload_bytes)
        if key not in cache:
            cache[key] = hevc.fit(images[i], plan.payload_bytes)
        fits.append(cache[key])
    res = DigitalResult(out, sent, quality)
    idx = [i for i in range(b) if fits[i] is not None]
    res.n_no_fit = b - len(idx)
    if not idx:
        return res
    frames = []
    for i in idx:
        q, nal = fits[i]
        body = nal[4:]  # the single slice NAL; its length rides in the 16-bit field
        if len(nal) != 4 + struct.unpack(">I", nal[:4])[0]:
            raise ValueError("HEVC stream with more than one NAL unit; counted_bytes assumed one")
        frames.append(len(body).to_bytes(2, "big") + body)
        sent[i], quality[i] = len(frames[-1]), q
    bits = np.stack([_bytes_to_bits(f, plan.info_bits, rng) for f in frames])
    bits_hat = link.transmit(bits, channel=channel, snr_db=snr_db, rng=rng)
    for j, i in enumerate(idx):
        used_blocks = math.ceil(8 * len(frames[j]) / plan.k)
        span = used_blocks * plan.k
        if np.any(bits_hat[j, :span] != bits[j, :span]):
            res.n_link_failures += 1
            continue
        body = frames[j][2:]
        try:
            out[i] = hevc.decode(struct.pack(">I", len(body)) + body)
        except ValueError:
            res.n_undecodable += 1
    return res
