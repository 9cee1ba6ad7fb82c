"""The simulator's fast path for the MAVLink a swarm streams, with pymavlink as the reference.

A flying swarm sends each vehicle a setpoint per control step and a heartbeat a second, and
receives its telemetry: those few messages are most of the simulator's MAVLink work. This
module handles them with one ``struct`` call and one CRC each, and leaves everything else to
pymavlink, whose results it reproduces exactly:

- :class:`FastParser` is pymavlink's parser (``MAVLink``) whose ``parse_buffer`` decodes a
  buffer of whole, CRC-valid MAVLink 2 frames of :data:`FAST_MSG_IDS` into the very message
  objects pymavlink's ``decode`` builds (same class, fields, header, ``get_msgbuf()``, CRC,
  ``_signed`` as a parser without a key gives). Any other buffer (another message id,
  garbage, a bad CRC, a truncated frame, unknown incompatibility flags, MAVLink 1) goes to
  pymavlink whole, untouched. It checks no signature: on a signed link each frame has passed
  ``comms.radio.signing`` (signature, stream timestamp) on its raw bytes before it gets here,
  exactly as before.
- :class:`FastSigner` is ``comms.radio.signing.FrameSigner`` (same state, same rules, the same
  bytes frame for frame) with the per-frame costs taken out: the CRC_EXTRA table and the
  key's hash state are looked up once, not per frame.
- :func:`datagrams` packs a link's frames, in order, into as few UDP datagrams as fit
  ``max_bytes`` (as PX4's and ArduPilot's UDP links do): one ``sendto`` per vehicle and tick
  instead of one per frame. Every receiver of ours parses whole datagrams of back-to-back
  frames (``comms.radio.datagram``, pymavlink's ``mavutil`` and ``parse_buffer``).

Telemetry is encoded for many vehicles at once by ``sitl.telemetry_batch``.
"""

from __future__ import annotations

import hashlib
import struct

from pymavlink.dialects.v20 import common as mavlink

from comms.radio.signing import IFLAG_SIGNED, SIGNATURE_BYTES, FrameSigner, mavlink_timestamp

__all__ = ["FAST_MSG_IDS", "FastParser", "FastSigner", "crc16", "decode_frames"]

FAST_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED})
"""Inbound messages the fast path decodes; the rest go to pymavlink."""

_CRC_EXTRA = {k: bytes([cls.crc_extra]) for k, cls in mavlink.mavlink_map.items()}
"""CRC_EXTRA of every message id of the dialect, as the byte the CRC takes."""


def _crc16_slow(data: bytes, crc: int = 0xFFFF) -> int:
    c = mavlink.x25crc()
    c.crc = crc
    c.accumulate(data)
    return c.crc


crc16 = mavlink.mcrf4xx if mavlink.mcrf4xx is not None else _crc16_slow
"""CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``data`` from ``crc`` (default 0xFFFF): pymavlink's
own C routine (fastcrc) where installed, else its pure-Python one."""


class _Layout:
    """How one message class sits on the wire: its struct, size, CRC_EXTRA and field order."""

    def __init__(self, cls) -> None:
        if sum(cls.lengths) != len(cls.lengths):
            raise ValueError(f"{cls.msgname}: array fields are not on the fast path")
        self.cls = cls
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        self.crc_extra = bytes([cls.crc_extra])
        self.orders = tuple(cls.orders)
        self.has_bytes = "s" in cls.unpacker.format


_LAYOUTS = {k: _Layout(mavlink.mavlink_map[k]) for k in FAST_MSG_IDS}
_Header = mavlink.MAVLink_header


def decode_frames(buf: bytes) -> list | None:
    """The messages of ``buf`` if it is nothing but whole MAVLink 2 frames of
    :data:`FAST_MSG_IDS` with valid CRCs (signed or not), each as pymavlink's ``decode`` builds
    it in a parser without a signing key; None for anything else (the caller asks pymavlink)."""
    out = []
    i, n = 0, len(buf)
    while i < n:
        if n - i < 12 or buf[i] != 0xFD:
            return None
        plen, flags = buf[i + 1], buf[i + 2]
        if flags & ~IFLAG_SIGNED:
            return None  # pymavlink: "invalid incompat_flags", a bad-data piece
        sig = SIGNATURE_BYTES if flags else 0
        end = i + 12 + plen + sig
        if end > n:
            return None
        msg_id = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        lay = _LAYOUTS.get(msg_id)
        if lay is None:
            return None
        body_end = i + 10 + plen
        crc = buf[body_end] | (buf[body_end + 1] << 8)
        if crc16(lay.crc_extra, crc16(buf[i + 1:body_end])) != crc:
            return None
        payload = buf[i + 10:body_end]
        if plen < lay.size:
            payload = payload + bytes(lay.size - plen)  # MAVLink 2 trims trailing zeros
        elif plen > lay.size:
            payload = payload[:lay.size]
        t = lay.unpack(payload)
        fields = [t[k] for k in lay.orders]
        if lay.has_bytes:
            fields = [f.rstrip(b"\x00") if isinstance(f, bytes) else f for f in fields]
        m = lay.cls(*fields)
        frame = bytearray(buf[i:end])
        m._signed = False  # a parser without a key checks no signature (comms.radio.signing did)
        m._msgbuf = frame
        m._payload = frame[6:-(2 + sig)]  # sic: pymavlink's decode slices from 6
        m._crc = crc
        m._header = _Header(msg_id, flags, buf[i + 3], plen, buf[i + 4], buf[i + 5], buf[i + 6])
        out.append(m)
        i = end
    return out


class FastParser(mavlink.MAVLink):
    """pymavlink's parser, with :func:`decode_frames` in front of ``parse_buffer`` while it holds
    no partial input (as ``comms.radio.datagram.parse_datagram`` uses it: empty before and after
    every datagram). The returned messages are pymavlink's for every buffer; the parser's own
    counters (``total_packets_received`` ...) do not count the fast path's frames."""

    def __init__(self) -> None:
        super().__init__(None)
        self.robust_parsing = True
        self.fast_frames = 0
        """Frames the fast path decoded (the rest: pymavlink)."""

    def parse_buffer(self, s):
        if self.buf_len() == 0:
            msgs = decode_frames(s)
            if msgs:
                self.fast_frames += len(msgs)
                return msgs
        return super().parse_buffer(s)


class FastSigner(FrameSigner):
    """:class:`comms.radio.signing.FrameSigner`, byte for byte and state for state (timestamp,
    sequence)."""

    def __init__(self, key: bytes, link_id: int, **kw) -> None:
        super().__init__(key, link_id, **kw)
        self._key_hash = hashlib.sha256(self.key)

    def sign(self, frame: bytes) -> bytes:
        extra = _CRC_EXTRA.get(frame[7] | (frame[8] << 8) | (frame[9] << 16)) if len(frame) >= 12 else None
        if extra is None or frame[0] != 0xFD or frame[2] & IFLAG_SIGNED:
            return super().sign(frame)  # unsigned as it is, or the reference's own error
        body = bytearray(frame[:10 + frame[1]])
        body[2] |= IFLAG_SIGNED
        if self.resequence:
            body[4] = self.seq
            self.seq = (self.seq + 1) & 0xFF
        crc = crc16(extra, crc16(memoryview(body)[1:]))
        self.timestamp = ts = max(self.timestamp + 1, mavlink_timestamp(self._clock()))
        body += _CRC_TS.pack(crc, self.link_id, ts & 0xFFFFFFFF, ts >> 32)
        h = self._key_hash.copy()
        h.update(body)
        return bytes(body + h.digest()[:6])


_CRC_TS = struct.Struct("<HBIH")


