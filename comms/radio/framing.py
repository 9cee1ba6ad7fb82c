"""Fragmentation of a payload into MAVLink ENCAPSULATED_DATA, and the fragment wire format.

Owns how one :class:`comms.radio.payload.Payload` becomes MAVLink 2 frames: one
DATA_TRANSMISSION_HANDSHAKE announcing the image, then ENCAPSULATED_DATA messages whose
253-byte ``data`` each hold one *fragment*. Both messages have no target fields, so any
MAVLink router forwards them to every link. Built on pymavlink's transport-free dialect
class: frames are bytes, no sockets here.

Fragment layout (little-endian; byte table in ``comms/RADIO.md``)::

    0  u8  version << 4 | kind        kind 1 = header fragment, 2 = data fragment
    1  u16 image_id
    3  u16 index                      data: fragment number; header: copy number
    5  u8  used_len                   bytes of the 253 that are real (MAVLink 2 strips
                                      trailing zeros, so the length must travel with us)
    6  u16 crc16 (CCITT, binascii.crc_hqx) over bytes 0..5
    8  ... body: header fragment = the 76-byte PayloadHeader; data fragment = packed codes

The CRC protects the control fields only. The symbols are deliberately analog: the shim's
channel perturbs them, and the decoder wants noisy symbols rather than none. Every fragment
names its image, so interleaved images and a lost handshake cost nothing. The header travels
``header_copies`` times (first, and spread through the data) so that one lost frame does not
make a whole image undecodable.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.payload import (HEADER_BYTES, Payload, PayloadError, PayloadHeader, pack_codes,
                           pack_header, unpack_header)

__all__ = [
    "FRAGMENT_VERSION",
    "KIND_HEADER",
    "KIND_DATA",
    "ENCAPSULATED_DATA_BYTES",
    "FRAGMENT_PREFIX_BYTES",
    "FRAGMENT_BODY_BYTES",
    "HANDSHAKE_TYPE_SEMANTIC_PAYLOAD",
    "MAX_HEADER_COPIES",
    "HeaderFragment",
    "DataFragment",
    "symbols_per_fragment",
    "data_fragment_count",
    "fragment_symbol_range",
    "build_header_fragment",
    "build_data_fragment",
    "fragment_payload",
    "parse_fragment",
    "encode_payload_frames",
    "encapsulated_frame",
]

FRAGMENT_VERSION = 1
KIND_HEADER = 1
KIND_DATA = 2
ENCAPSULATED_DATA_BYTES = 253
_PREFIX = struct.Struct("<BHHBH")
FRAGMENT_PREFIX_BYTES = _PREFIX.size  # 8
FRAGMENT_BODY_BYTES = ENCAPSULATED_DATA_BYTES - FRAGMENT_PREFIX_BYTES  # 245
# DATA_TRANSMISSION_HANDSHAKE.type: MAVLINK_DATA_STREAM_TYPE defines 0..6 for image formats;
# a value outside it tells camera-image receivers that this stream is not theirs.
HANDSHAKE_TYPE_SEMANTIC_PAYLOAD = 200
MAX_HEADER_COPIES = 4


@dataclass(frozen=True)
class HeaderFragment:
    image_id: int
    copy_index: int
    header: PayloadHeader


@dataclass(frozen=True)
class DataFragment:
    image_id: int
    index: int
    body: bytes  # packed codes, exactly used_len - prefix bytes


def symbols_per_fragment(bits: int) -> int:
    """Real values one data fragment carries: as many as fit, rounded down to even so a
    fragment always holds whole complex channel uses (the shim's channel needs pairs)."""
    n = FRAGMENT_BODY_BYTES * 8 // bits
    return n - (n % 2)


def data_fragment_count(symbol_count: int, bits: int) -> int:
    per = symbols_per_fragment(bits)
    return (symbol_count + per - 1) // per


def fragment_symbol_range(index: int, symbol_count: int, bits: int) -> tuple[int, int]:
    """``[start, stop)`` of the real values that data fragment ``index`` carries."""
    per = symbols_per_fragment(bits)
    start = index * per
    return start, min(start + per, symbol_count)


def _fragment(kind: int, image_id: int, index: int, body: bytes) -> bytes:
    used = FRAGMENT_PREFIX_BYTES + len(body)
    if used > ENCAPSULATED_DATA_BYTES:
        raise ValueError(f"fragment body of {len(body)} bytes exceeds {FRAGMENT_BODY_BYTES}")
    head = struct.pack("<BHHB", FRAGMENT_VERSION << 4 | kind, image_id, index, used)
    return head + struct.pack("<H", binascii.crc_hqx(head, 0xFFFF)) + body


def build_header_fragment(header: PayloadHeader, copy_index: int = 0) -> bytes:
    return _fragment(KIND_HEADER, header.image_id, copy_index, pack_header(header))


def build_data_fragment(image_id: int, index: int, body: bytes) -> bytes:
    return _fragment(KIND_DATA, image_id, index, body)


def fragment_payload(payload: Payload, *, header_copies: int = 2) -> list[bytes]:
    """The fragments of one payload in sending order (each at most 253 bytes).

    Header copies go first and then evenly through the data (copy 2 of 2 last), so a burst
    of losses at the start of an image does not take every copy.
    """
    if not 1 <= header_copies <= MAX_HEADER_COPIES:
        raise ValueError(f"header_copies must be 1..{MAX_HEADER_COPIES}, got {header_copies}")
    h = payload.header
    data = []
    for i in range(h.n_fragments):
        start, stop = fragment_symbol_range(i, h.symbol_count, h.bits_per_symbol)
        data.append(build_data_fragment(h.image_id, i,
                                        pack_codes(payload.codes[start:stop], h.bits_per_symbol)))
    # copy k goes after round(k * n / (copies - 1)) data fragments: k = 0 first, last copy last
    slots = [0] if header_copies == 1 else [
        round(k * len(data) / (header_copies - 1)) for k in range(header_copies)]
    out: list[bytes] = []
    for pos in range(len(data) + 1):
        for k, slot in enumerate(slots):
            if slot == pos:
                out.append(build_header_fragment(h, k))
        if pos < len(data):
            out.append(data[pos])
    return out


def parse_fragment(data: bytes) -> HeaderFragment | DataFragment:
    """Parse one ENCAPSULATED_DATA ``data`` field; raises :class:`PayloadError` with a reason:
    ``oversize``, ``truncated``, ``bad_version``, ``bad_fragment_crc``, ``unknown_kind``,
    or any header reason (``bad_header_crc``, ``unknown_scheme``, ...)."""
    if len(data) > ENCAPSULATED_DATA_BYTES:
        raise PayloadError("oversize", f"fragment of {len(data)} bytes > {ENCAPSULATED_DATA_BYTES}")
    if len(data) < FRAGMENT_PREFIX_BYTES:
        raise PayloadError("truncated", f"fragment of {len(data)} bytes has no full prefix")
    ver_kind, image_id, index, used, crc = _PREFIX.unpack_from(data)
    if binascii.crc_hqx(bytes(data[:6]), 0xFFFF) != crc:
        raise PayloadError("bad_fragment_crc", "fragment control fields CRC mismatch")
    if ver_kind >> 4 != FRAGMENT_VERSION:
        raise PayloadError("bad_version", f"fragment version {ver_kind >> 4}, expected "
                           f"{FRAGMENT_VERSION}")
    if used > ENCAPSULATED_DATA_BYTES:
        raise PayloadError("oversize", f"used_len {used} > {ENCAPSULATED_DATA_BYTES}")
    if used < FRAGMENT_PREFIX_BYTES or len(data) < used:
        raise PayloadError("truncated", f"used_len {used}, {len(data)} bytes present")
    body = bytes(data[FRAGMENT_PREFIX_BYTES:used])
    kind = ver_kind & 0x0F
    if kind == KIND_DATA:
        return DataFragment(image_id, index, body)
    if kind == KIND_HEADER:
        if len(body) < HEADER_BYTES:
            raise PayloadError("truncated", f"header fragment body {len(body)} < {HEADER_BYTES}")
        header = unpack_header(body)
        if header.image_id != image_id:
            raise PayloadError("bad_header", f"header image_id {header.image_id} in a fragment "
                               f"for image {image_id}")
        return HeaderFragment(image_id, index, header)
    raise PayloadError("unknown_kind", f"fragment kind {kind}")


def encapsulated_frame(mav: mavlink2.MAVLink, seqnr: int, fragment: bytes) -> bytes:
    """One ENCAPSULATED_DATA frame from ``mav``'s system/component (advances its sequence)."""
    data = fragment + bytes(ENCAPSULATED_DATA_BYTES - len(fragment))
    frame = mavlink2.MAVLink_encapsulated_data_message(seqnr & 0xFFFF, data).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


def encode_payload_frames(payload: Payload, mav: mavlink2.MAVLink, *,
                          header_copies: int = 2) -> list[bytes]:
    """MAVLink 2 frames for one payload: the handshake, then one ENCAPSULATED_DATA per fragment.

    Handshake fields: ``type`` = 200 (ours, outside the image formats), ``size`` = bytes of
    fragment data, ``packets`` = ENCAPSULATED_DATA count, ``payload`` = 253, ``width`` = the
    image id (our payload is not a raster; this lets a receiver match the announcement),
    ``height`` = 0, ``jpg_quality`` = bits per symbol. ``seqnr`` counts from 0 per image, as in
    the MAVLink image transmission protocol.
    """
    fragments = fragment_payload(payload, header_copies=header_copies)
    h = payload.header
    hs = mavlink2.MAVLink_data_transmission_handshake_message(
        HANDSHAKE_TYPE_SEMANTIC_PAYLOAD, sum(len(f) for f in fragments), h.image_id, 0,
        len(fragments), ENCAPSULATED_DATA_BYTES, h.bits_per_symbol)
    frames = [hs.pack(mav)]
    mav.seq = (mav.seq + 1) % 256
    frames.extend(encapsulated_frame(mav, i, f) for i, f in enumerate(fragments))
    return frames
