"""What the harnesses share: the failure types, the datagram container format of every
corpus, the fixed test key and clock, and signed-frame builders."""

from __future__ import annotations

import struct

__all__ = ["InvariantError", "KnownOpen", "check", "split_datagrams", "join_datagrams", "TEST_KEY",
           "OTHER_KEY", "T0_UNIX_S", "clock", "Frames", "TS_EDGES", "MAX_DATAGRAMS"]


class InvariantError(AssertionError):
    """A parser broke one of its own invariants (not a crash, a wrong answer)."""


class KnownOpen(InvariantError):
    """An invariant failure that matches a bug reported against a file this work may not
    change; ``key`` names it (tests/test_fuzz_cov.py holds its strict-xfail regression test)."""

    def __init__(self, key: str, detail: str) -> None:
        super().__init__(f"known open bug {key}: {detail}")
        self.key = key


def check(ok: bool, what: str) -> None:
    if not ok:
        raise InvariantError(what)


# ---- the container: datagrams as u16-length-prefixed records -------------------------------
# Every datagram target reads its input as [u16 le length][datagram]..., the tail (if the last
# length overruns) as one more datagram: so a corpus file is a recorded sequence of datagrams,
# and libFuzzer's mutations keep most of them whole while it works on one.

MAX_DATAGRAMS = 64
_LEN = struct.Struct("<H")
_F32 = struct.Struct("<f")


def split_datagrams(data: bytes, limit: int = MAX_DATAGRAMS) -> list[bytes]:
    out, i, n = [], 0, len(data)
    while i < n and len(out) < limit:
        if i + 2 > n:
            out.append(data[i:])
            break
        (k,) = _LEN.unpack_from(data, i)
        i += 2
        out.append(data[i:i + k])
        i += k
    return out


def join_datagrams(datagrams: list[bytes]) -> bytes:
    return b"".join(_LEN.pack(len(d)) + d for d in datagrams)


# ---- signing: one test key, one fixed clock ------------------------------------------------

TEST_KEY = bytes(range(1, 33))
"""The key every signed corpus and harness uses (a test key, in the tree on purpose)."""
OTHER_KEY = bytes(range(101, 133))
T0_UNIX_S = 1_767_225_600.0  # 2026-01-01T00:00:00Z: every harness's and corpus's clock


def clock() -> float:
    return T0_UNIX_S


def _ts_now() -> int:
    from comms.radio.signing import mavlink_timestamp
    return mavlink_timestamp(T0_UNIX_S)


TS_EDGES = ("now", "zero", "max", "max-1", "window", "window-1", "window+1", "past", "future", "next")
"""Timestamps a structured harness signs at: the 48-bit edges, the new-stream window's edges."""


def edge_timestamp(name: str, prev: int, extra: int) -> int:
    from comms.radio.signing import NEW_STREAM_WINDOW
    now = _ts_now()
    return {"now": now, "zero": 0, "max": (1 << 48) - 1, "max-1": (1 << 48) - 2,
            "window": now - NEW_STREAM_WINDOW, "window-1": now - NEW_STREAM_WINDOW - 1,
            "window+1": now - NEW_STREAM_WINDOW + 1, "past": max(now - extra, 0),
            "future": min(now + extra, (1 << 48) - 1), "next": min(prev + 1, (1 << 48) - 1)}[name]


class Frames:
    """MAVLink 2 frames built from fuzzer choices, signed with the test key at chosen
    timestamps (or with another key, or not at all); remembers every frame it signed with
    the test key, so a harness can tell genuine frames from everything else."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common as M
        self.M = M
        self.genuine: set[bytes] = set()
        self.last_ts = _ts_now()

    def message(self, fdp):
        """One message of a handful of kinds the stack acts on, fields from the fuzzer."""
        M = self.M
        kind = fdp.ConsumeIntInRange(0, 9)
        f = lambda: _F32.unpack(fdp.ConsumeBytes(4).ljust(4, b"\0"))[0] if fdp.ConsumeBool() else fdp.PickValueInList(
            [0.0, 1.0, -1.0, float("nan"), float("inf"), 1e38, 5.0])
        u = lambda bits: fdp.ConsumeIntInRange(0, (1 << bits) - 1)
        if kind == 0:
            return M.MAVLink_heartbeat_message(u(8), u(8), u(8), u(32), u(8), 3)
        if kind == 1:
            return M.MAVLink_local_position_ned_message(u(32), f(), f(), f(), f(), f(), f())
        if kind == 2:
            return M.MAVLink_set_position_target_local_ned_message(
                u(32), 1, 1, M.MAV_FRAME_LOCAL_NED, u(16), f(), f(), f(), f(), f(), f(), f(), f(), f(), f(), f())
        if kind == 3:
            return M.MAVLink_command_long_message(1, 1, fdp.PickValueInList(
                [400, 22, 21, 176, 20, 511, 512, u(16)]), u(8), f(), f(), f(), f(), f(), f(), f())
        if kind == 4:
            return M.MAVLink_attitude_message(u(32), f(), f(), f(), f(), f(), f())
        if kind == 5:
            return M.MAVLink_encapsulated_data_message(u(16), fdp.ConsumeBytes(253).ljust(253, b"\0"))
        if kind == 6:
            return M.MAVLink_statustext_message(u(8), fdp.ConsumeBytes(50))
        if kind == 7:
            return M.MAVLink_command_ack_message(u(16), u(8))
        if kind == 8:
            return M.MAVLink_param_set_message(1, 1, fdp.ConsumeBytes(16), f(), u(8))
        return M.MAVLink_data_transmission_handshake_message(u(8), u(32), u(16), u(16), u(16), u(8), u(8))

    def frame(self, fdp, *, sysid: int | None = None, compid: int | None = None) -> bytes:
        """A packed frame, then signed (test key at an edge timestamp, or another key) or not."""
        from comms.radio.signing import FrameSigner
        M = self.M
        mav = M.MAVLink(None, srcSystem=fdp.ConsumeIntInRange(0, 255) if sysid is None else sysid,
                        srcComponent=fdp.ConsumeIntInRange(0, 255) if compid is None else compid)
        mav.seq = fdp.ConsumeIntInRange(0, 255)
        raw = bytes(self.message(fdp).pack(mav))
        how = fdp.ConsumeIntInRange(0, 7)
        if how == 0:
            return raw
        key = OTHER_KEY if how == 1 else TEST_KEY
        signer = FrameSigner(key, fdp.ConsumeIntInRange(0, 255), clock=lambda: 0.0)
        ts = edge_timestamp(fdp.PickValueInList(list(TS_EDGES)), self.last_ts, fdp.ConsumeIntInRange(0, 1 << 40))
        signer.timestamp = ts - 1  # sign() takes max(timestamp + 1, clock) = ts
        out = signer.sign(raw)
        if key == TEST_KEY:
            self.genuine.add(out)
            self.last_ts = ts
        return out

    @staticmethod
    def mutate(fdp, frame: bytes) -> bytes:
        """One of a few damages a radio or a forger does to a frame."""
        op = fdp.ConsumeIntInRange(0, 5)
        if op == 0 or not frame:
            return frame
        b = bytearray(frame)
        if op == 1:
            i = fdp.ConsumeIntInRange(0, len(b) - 1)
            b[i] ^= 1 << fdp.ConsumeIntInRange(0, 7)
        elif op == 2:
            del b[fdp.ConsumeIntInRange(0, len(b) - 1):]
        elif op == 3 and len(b) > 13:  # a forger's timestamp: trailer rewritten, signature kept
            ts = fdp.ConsumeIntInRange(0, (1 << 48) - 1)
            b[-12:-6] = ts.to_bytes(6, "little")
        elif op == 4:
            b += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 16))
        else:
            b[2] = fdp.ConsumeIntInRange(0, 255)  # incompat flags
        return bytes(b)


def structured_datagrams(fdp, frames: Frames, *, n_max: int = 6, sysid=None, compid=None) -> list[bytes]:
    """A few datagrams of built frames (genuine, forged, mutated, duplicated, reordered)."""
    pool: list[bytes] = []
    out = []
    for _ in range(fdp.ConsumeIntInRange(1, n_max)):
        parts = []
        for _ in range(fdp.ConsumeIntInRange(1, 4)):
            choice = fdp.ConsumeIntInRange(0, 3)
            if choice == 0 and pool:  # replay / duplicate an earlier frame
                parts.append(fdp.PickValueInList(pool))
            else:
                fr = frames.frame(fdp, sysid=sysid, compid=compid)
                pool.append(fr)
                parts.append(frames.mutate(fdp, fr) if choice == 1 else fr)
        if fdp.ConsumeBool():
            parts.reverse()
        out.append(b"".join(parts))
    return out


def datagrams_of(data: bytes, frames: Frames, **kw) -> list[bytes]:
    """The harness input as datagrams: byte 0 even -> the recorded container format (corpus
    traffic, raw); odd -> structured frames the fuzzer's bytes choose (signed at the edges)."""
    import atheris
    if not data:
        return []
    if data[0] % 2 == 0:
        return split_datagrams(data[1:])
    return structured_datagrams(atheris.FuzzedDataProvider(data[1:]), frames, **kw)
