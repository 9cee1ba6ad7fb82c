"""The semantic payload as bytes: its versioned header and the packing of quantised symbols.

Owns the wire format of one image's worth of channel symbols (semantic or digital scheme):
the :class:`PayloadHeader` (image id, capture time, leader pose, camera footprint, scheme,
symbol count, bits per symbol, scale), its fixed 76-byte little-endian layout with a CRC-32,
and the bit packing of ``bits``-bit codes. Fragmentation into MAVLink messages lives in
:mod:`comms.radio.framing`; the byte table is in ``comms/RADIO.md``.

Everything here is pure (bytes and arrays in, bytes and arrays out). Malformed input raises
:class:`PayloadError` with a ``reason`` short enough to be a counter name.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

__all__ = [
    "HEADER_VERSION",
    "HEADER_BYTES",
    "MAX_BITS_PER_SYMBOL",
    "MAX_SYMBOL_COUNT",
    "Scheme",
    "LeaderPose",
    "Footprint",
    "PayloadHeader",
    "Payload",
    "PayloadError",
    "pack_header",
    "unpack_header",
    "pack_codes",
    "unpack_codes",
    "packed_size_bytes",
]

HEADER_VERSION = 1
MAX_BITS_PER_SYMBOL = 16
# 2**24 real values is ~16 MB of 8-bit codes: far beyond any image we send, small enough
# that a corrupt count can never make a receiver allocate gigabytes.
MAX_SYMBOL_COUNT = 1 << 24

# version, scheme, image_id, capture_time_us, north, east, down, yaw, 8 footprint floats,
# symbol_count, bits, flags, n_fragments, scale | crc32
_HEADER_BODY = struct.Struct("<BBHQ4f8fIBBHf")
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER_BODY.size + _CRC.size  # 76


class PayloadError(ValueError):
    """A payload or header that cannot be used; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Scheme(IntEnum):
    """What the symbols are: the semantic encoder's real values or the digital QAM baseline."""

    SEMANTIC = 0
    DIGITAL = 1


@dataclass(frozen=True)
class LeaderPose:
    """The leader's pose at capture time, NED metres and radians (yaw from north, clockwise)."""

    north_m: float
    east_m: float
    down_m: float
    yaw_rad: float


@dataclass(frozen=True)
class Footprint:
    """Ground footprint of the camera image: where the four image corners land, NED metres.

    Corners are ``(north_m, east_m)`` pairs in image order: pixel (row 0, col 0), (row 0,
    last col), (last row, last col), (last row, col 0), i.e. top-left, top-right,
    bottom-right, bottom-left. Four corners rather than half-widths so that a tilted or
    yawed camera is described exactly; a receiver maps pixels to ground with the bilinear
    (or homography) map through these corners.
    """

    corners_ne_m: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        corners = tuple((float(n), float(e)) for n, e in self.corners_ne_m)
        if len(corners) != 4:
            raise ValueError(f"Footprint needs 4 (north_m, east_m) corners, got {len(corners)}")
        object.__setattr__(self, "corners_ne_m", corners)

    @classmethod
    def axis_aligned(cls, *, center_north_m: float, center_east_m: float, half_north_m: float,
                     half_east_m: float, yaw_rad: float = 0.0) -> "Footprint":
        """A nadir camera's rectangle: image up points along ``yaw_rad`` (0 = north)."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        # image axes in NED: "up" (towards row 0) = (c, s), "right" (towards last col) = (-s, c)
        corners = []
        for up, right in ((1, -1), (1, 1), (-1, 1), (-1, -1)):
            du, dr = up * half_north_m, right * half_east_m
            corners.append((center_north_m + du * c - dr * s, center_east_m + du * s + dr * c))
        return cls(tuple(corners))


@dataclass(frozen=True)
class PayloadHeader:
    """Everything a receiver needs to use one image's symbols.

    ``symbol_count`` counts real values (two per complex channel use), so it is even.
    ``capture_time_us`` is simulation time in microseconds (an integer, so it is exact).
    ``n_fragments`` is derived (data fragments needed at this ``bits_per_symbol``) and is
    carried only as a consistency check.
    """

    image_id: int
    capture_time_us: int
    pose: LeaderPose
    footprint: Footprint
    scheme: Scheme
    symbol_count: int
    bits_per_symbol: int
    scale: float
    version: int = HEADER_VERSION
    n_fragments: int = field(default=-1)

    def __post_init__(self) -> None:
        from comms.radio.framing import data_fragment_count  # framing owns the fragment size

        _check_range("image_id", self.image_id, 0, 0xFFFF)
        _check_range("capture_time_us", self.capture_time_us, 0, 2**64 - 1)
        _check_range("bits_per_symbol", self.bits_per_symbol, 1, MAX_BITS_PER_SYMBOL)
        _check_range("symbol_count", self.symbol_count, 0, MAX_SYMBOL_COUNT)
        if self.symbol_count % 2:
            raise PayloadError("bad_header", f"symbol_count must be even (2 reals per channel "
                               f"use), got {self.symbol_count}")
        if self.version != HEADER_VERSION:
            raise PayloadError("bad_version", f"header version {self.version}, this code speaks "
                               f"{HEADER_VERSION}")
        try:
            object.__setattr__(self, "scheme", Scheme(self.scheme))
        except ValueError:
            raise PayloadError("unknown_scheme", f"scheme {self.scheme!r}; known: "
                               f"{[s.name.lower() for s in Scheme]}") from None
        # Round every float to what the wire holds (float32), so the sender quantises with
        # exactly the scale the receiver will read, and a header equals its own round trip.
        try:
            scale = _f32(self.scale)
        except (TypeError, ValueError):
            scale = math.nan
        if not (math.isfinite(scale) and scale > 0):
            raise PayloadError("bad_header", f"scale must be finite and > 0 (float32), got "
                               f"{self.scale!r}")
        object.__setattr__(self, "scale", scale)
        p = self.pose
        object.__setattr__(self, "pose", LeaderPose(_f32(p.north_m), _f32(p.east_m),
                                                    _f32(p.down_m), _f32(p.yaw_rad)))
        object.__setattr__(self, "footprint", Footprint(tuple(
            (_f32(n), _f32(e)) for n, e in self.footprint.corners_ne_m)))
        p = self.pose
        floats = (p.north_m, p.east_m, p.down_m, p.yaw_rad,
                  *(v for c in self.footprint.corners_ne_m for v in c))
        if not all(math.isfinite(v) for v in floats):
            raise PayloadError("bad_header", "pose and footprint must be finite")
        n = data_fragment_count(self.symbol_count, self.bits_per_symbol)
        if n > 0xFFFF:  # the header's n_fragments and a fragment's index are u16 on the wire
            raise PayloadError("bad_header", f"{self.symbol_count} symbols at {self.bits_per_symbol} bits "
                               f"need {n} fragments, more than the 65535 a header can announce")
        if self.n_fragments == -1:
            object.__setattr__(self, "n_fragments", n)
        elif self.n_fragments != n:
            raise PayloadError("bad_header", f"n_fragments {self.n_fragments} does not match "
                               f"{self.symbol_count} symbols at {self.bits_per_symbol} bits ({n})")


def _f32(x: float) -> float:
    with np.errstate(over="ignore"):  # overflow becomes inf, which validation then refuses
        return float(np.float32(x))


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or not lo <= value <= hi:
        raise PayloadError("bad_header", f"{name} must be an integer in {lo}..{hi}, got {value!r}")


@dataclass(frozen=True, eq=False)
class Payload:
    """One image's symbols as the sender holds them: a header and ``symbol_count`` codes."""

    header: PayloadHeader
    codes: np.ndarray

    def __post_init__(self) -> None:
        codes = np.ascontiguousarray(self.codes, dtype=np.uint16).reshape(-1)
        if codes.size != self.header.symbol_count:
            raise ValueError(f"payload has {codes.size} codes but header says "
                             f"{self.header.symbol_count}")
        if codes.size and int(codes.max()) >> self.header.bits_per_symbol:
            raise ValueError(f"codes exceed {self.header.bits_per_symbol} bits; quantise with "
                             f"comms.quantize.quantize(x, bits, scale) first")
        object.__setattr__(self, "codes", codes)

    @classmethod
    def from_values(cls, values: np.ndarray, *, image_id: int, capture_time_us: int,
                    pose: LeaderPose, footprint: Footprint, bits_per_symbol: int, scale: float,
                    scheme: Scheme = Scheme.SEMANTIC) -> "Payload":
        """Quantise real channel values (``[2k]``, re/im interleaved) into a payload."""
        from comms.quantize import quantize

        values = np.asarray(values).reshape(-1)
        header = PayloadHeader(image_id=image_id, capture_time_us=capture_time_us, pose=pose,
                               footprint=footprint, scheme=scheme, symbol_count=int(values.size),
                               bits_per_symbol=bits_per_symbol, scale=float(scale))
        return cls(header, quantize(values, bits_per_symbol, header.scale))


def pack_header(h: PayloadHeader) -> bytes:
    """The 76-byte header: fields, then CRC-32 (zlib) over them."""
    p = h.pose
    body = _HEADER_BODY.pack(h.version, int(h.scheme), h.image_id, h.capture_time_us,
                             p.north_m, p.east_m, p.down_m, p.yaw_rad,
                             *(v for c in h.footprint.corners_ne_m for v in c),
                             h.symbol_count, h.bits_per_symbol, 0, h.n_fragments, h.scale)
    return body + _CRC.pack(zlib.crc32(body))


def unpack_header(buf: bytes) -> PayloadHeader:
    """Parse and validate a header; raises :class:`PayloadError` (CRC first, then fields)."""
    if len(buf) < HEADER_BYTES:
        raise PayloadError("truncated", f"header needs {HEADER_BYTES} bytes, got {len(buf)}")
    body = bytes(buf[:_HEADER_BODY.size])
    (crc,) = _CRC.unpack_from(buf, _HEADER_BODY.size)
    if zlib.crc32(body) != crc:
        raise PayloadError("bad_header_crc", "header CRC-32 mismatch")
    f = _HEADER_BODY.unpack(body)
    version, scheme, image_id, t_us, n, e, d, yaw = f[:8]
    corners = tuple((f[8 + 2 * i], f[9 + 2 * i]) for i in range(4))
    symbol_count, bits, _flags, n_frag, scale = f[16:]
    return PayloadHeader(image_id=image_id, capture_time_us=t_us,
                         pose=LeaderPose(n, e, d, yaw), footprint=Footprint(corners),
                         scheme=scheme, symbol_count=symbol_count, bits_per_symbol=bits,
                         scale=scale, version=version, n_fragments=n_frag)


def packed_size_bytes(n_codes: int, bits: int) -> int:
    """Bytes that ``n_codes`` codes of ``bits`` bits take when bit-packed."""
    return (n_codes * bits + 7) // 8


def pack_codes(codes: np.ndarray, bits: int) -> bytes:
    """Bit-pack uint16 codes, most significant bit first (8 and 16 bits take a fast path)."""
    codes = np.asarray(codes, dtype=np.uint16).reshape(-1)
    if bits == 8:
        return codes.astype(np.uint8).tobytes()
    if bits == 16:
        return codes.astype("<u2").tobytes()
    shifts = np.arange(bits - 1, -1, -1, dtype=np.uint16)
    bit_matrix = ((codes[:, None] >> shifts) & 1).astype(np.uint8)
    return np.packbits(bit_matrix.reshape(-1)).tobytes()


def unpack_codes(buf: bytes, bits: int, n_codes: int) -> np.ndarray:
    """Inverse of :func:`pack_codes`; ``buf`` must hold at least ``n_codes`` codes."""
    need = packed_size_bytes(n_codes, bits)
    if len(buf) < need:
        raise PayloadError("truncated", f"{n_codes} codes of {bits} bits need {need} bytes, "
                           f"got {len(buf)}")
    raw = np.frombuffer(buf, dtype=np.uint8, count=need)
    if bits == 8:
        return raw.astype(np.uint16)
    if bits == 16:
        return raw.view("<u2").astype(np.uint16)
    bit_matrix = np.unpackbits(raw)[: n_codes * bits].reshape(n_codes, bits).astype(np.uint16)
    weights = (1 << np.arange(bits - 1, -1, -1)).astype(np.uint16)
    return (bit_matrix * weights).sum(axis=1, dtype=np.uint32).astype(np.uint16)
