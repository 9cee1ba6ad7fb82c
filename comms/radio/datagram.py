"""MAVLink per datagram: a frame never spans two datagrams, in parsing and in packing
(:func:`pack_datagrams`, several whole frames to a datagram, as the autopilots send them).

Every UDP endpoint of the stack (sitl's vehicles, the shim, the agents' radio) parses each
datagram on its own: the parser starts empty, and bytes left at the end of a datagram (a
truncated frame) are dropped, never joined to the next datagram. Joining them let fuzzed
datagrams assemble commands nobody sent (300 k fuzzed datagrams gave 5 commands, 2
setpoints and a mode change on a vehicle). pymavlink's robust mode returns garbage as
``MAVLink_bad_data``; ids outside the dialect (``MAVLink_unknown``) cannot be CRC-checked
(no CRC_EXTRA), so they are garbage too.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

__all__ = ["new_parser", "parse_datagram", "pack_datagrams"]


def new_parser() -> mavlink2.MAVLink:
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    return p


def _reset(p: mavlink2.MAVLink) -> None:
    p.buf = bytearray()
    p.buf_index = 0
    p.expected_length = mavlink2.HEADER_LEN_V1 + 2
    p.have_prefix_error = False


def parse_datagram(parser: mavlink2.MAVLink, datagram: bytes) -> tuple[list, int, bool]:
    """(whole valid frames in ``datagram``, number of bad pieces: garbage, unknown ids, a
    parser exception, or a truncated frame at the end; whether the datagram ended in a
    truncated frame). Nothing carries over to the next datagram."""
    _reset(parser)
    bad = 0
    try:
        msgs = parser.parse_buffer(datagram) or []
    except Exception:  # pymavlink's robust mode still raises on a few malformed inputs
        msgs, bad = [], 1
    truncated = parser.buf_len() > 0
    bad += truncated  # a partial frame at the end: truncated, not "to be continued"
    _reset(parser)
    good = []
    for m in msgs:
        if isinstance(m, (mavlink2.MAVLink_bad_data, mavlink2.MAVLink_unknown)):
            bad += 1
        else:
            good.append(m)
    return good, bad, truncated


def pack_datagrams(frames: list[bytes], max_bytes: int) -> list[bytes]:
    """``frames`` in order, joined into datagrams of at most ``max_bytes`` (a frame longer than
    that goes alone); ``max_bytes`` <= 0: one datagram per frame, as pymavlink sends them."""
    if max_bytes <= 0 or len(frames) < 2:
        return frames
    out, cur, size = [], [], 0
    for f in frames:
        if cur and size + len(f) > max_bytes:
            out.append(b"".join(cur))
            cur, size = [], 0
        cur.append(f)
        size += len(f)
    out.append(b"".join(cur))
    return out
