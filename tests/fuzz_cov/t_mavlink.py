"""Harnesses of the MAVLink parsers: sitl's fast parser (differential against pymavlink), the
signature check, sitl's per-datagram receive, the agent's autopilot link."""

from __future__ import annotations

import hashlib
import hmac
import math
import socket
from collections import deque

from pymavlink.dialects.v20 import common as M

from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.signing import NEW_STREAM_WINDOW, Verifier, mavlink_timestamp, verified_messages
from sitl.fastmav import FastParser

from .common import TEST_KEY, T0_UNIX_S, Frames, InvariantError, check, clock, datagrams_of

_FAST, _REF = FastParser(), new_parser()


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def _msg_key(m) -> tuple:
    h = m.get_header()
    return (m.get_type(), bytes(m.get_msgbuf()), h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq,
            h.srcSystem, h.srcComponent, m._crc, bool(getattr(m, "_signed", False)))


def fuzz_fastmav(data: bytes) -> None:
    """FastParser reproduces pymavlink exactly (sitl.fastmav's docstring): per datagram, the
    same messages (type, frame, header, CRC, every field) and the same bad/truncated counts."""
    for d in datagrams_of(data, Frames()):
        fm, fb, ft = parse_datagram(_FAST, d)
        rm, rb, rt = parse_datagram(_REF, d)
        check((len(fm), fb, ft) == (len(rm), rb, rt),
              f"fast {len(fm)} msgs/{fb} bad/{ft}, pymavlink {len(rm)}/{rb}/{rt} for {d.hex()}")
        for a, b in zip(fm, rm):
            check(_msg_key(a) == _msg_key(b), f"header/frame differ: {_msg_key(a)} vs {_msg_key(b)}")
            da, db = a.to_dict(), b.to_dict()
            check(da.keys() == db.keys() and all(_same(da[k], db[k]) for k in da),
                  f"fields differ: {da} vs {db}")


# ---- signing: the spec's rules as a model --------------------------------------------------

def _sig_ok(frame: bytes) -> bool:
    return hmac.compare_digest(hashlib.sha256(TEST_KEY + frame[:-6]).digest()[:6], frame[-6:])


def _ts(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


class _Model:
    """The signing spec's receive rules (mavlink.io message_signing), written from the spec."""

    def __init__(self) -> None:
        self.local = mavlink_timestamp(T0_UNIX_S)
        self.last: dict[tuple, int] = {}

    def decide(self, frame: bytes, sysid: int, compid: int) -> str | None:
        if not (len(frame) > 13 and frame[0] == 0xFD and frame[2] & 1):
            return "unsigned"
        if not _sig_ok(frame):
            return "bad_signature"
        stream, ts = (sysid, compid, frame[-13]), _ts(frame)
        if stream in self.last:
            if ts <= self.last[stream]:
                return "replayed"
        elif ts + NEW_STREAM_WINDOW < self.local:
            return "stale"
        self.last[stream] = ts
        self.local = max(self.local, ts)
        return None


class _Accepted:
    """What a signed receiver acts on must be genuine and, per stream, strictly newer."""

    def __init__(self, frames: Frames, raw: bool) -> None:
        self.frames, self.raw = frames, raw
        self.last: dict[tuple, int] = {}
        self.local = mavlink_timestamp(T0_UNIX_S)

    def add(self, m, what: str) -> None:
        f = bytes(m.get_msgbuf())
        check(len(f) > 13 and f[0] == 0xFD and f[2] & 1, f"{what}: unsigned frame acted on: {f.hex()}")
        # genuine = signed with the key. Not "signed in this execution": the fuzzer found (bench run,
        # crashes/signing/embedded_earlier_frame) a frame the key signed in an earlier execution,
        # byte for byte, inside another frame's payload; to a fresh verifier that is a new stream
        # inside the spec's one-minute window, which MAVLink signing accepts by design (a replay
        # into a restarted receiver). What no receiver may do is act on a frame the key did not sign.
        check(_sig_ok(f) or f in self.frames.genuine, f"{what}: forged frame acted on: {f.hex()}")
        stream, ts = (m.get_srcSystem(), m.get_srcComponent(), f[-13]), _ts(f)
        if stream in self.last:
            check(ts > self.last[stream], f"{what}: replayed frame acted on (ts {ts} <= {self.last[stream]})")
        else:
            check(ts + NEW_STREAM_WINDOW >= self.local, f"{what}: stale new stream acted on (ts {ts})")
        self.last[stream] = ts
        self.local = max(self.local, ts)


def fuzz_signing(data: bytes) -> None:
    """verified_messages + Verifier: nothing unsigned, forged, replayed or stale comes out;
    the Verifier's decision on every frame is the spec's; streams stay bounded; 48-bit
    timestamp edges (0, 2^48 - 1, the new-stream window) decided as the spec says."""
    frames = Frames()
    dgs = datagrams_of(data, frames)
    raw = bool(data) and data[0] % 2 == 0
    v = Verifier(TEST_KEY, clock=clock)
    acc = _Accepted(frames, raw)
    parser = new_parser()
    n_out = 0
    for d in dgs:
        msgs, bad, _ = verified_messages(parser, v, d)
        for m in msgs:
            acc.add(m, "verified_messages")
        n_out += len(msgs)
    # (an accepted frame pymavlink cannot decode, e.g. PX4's EVENT 410, is dropped after the check)
    check(n_out <= v.accepted, f"{v.accepted} frames accepted but {n_out} delivered")
    check(len(v.streams) <= 4096, "stream table beyond MAX_STREAMS")
    # the Verifier alone on every whole frame, against the model
    if not raw:
        v2, model = Verifier(TEST_KEY, clock=clock), _Model()
        for d in dgs:
            if len(d) < 10 or d[0] != 0xFD:
                continue
            sysid, compid, msg_id = d[5], d[6], d[7] | d[8] << 8 | d[9] << 16
            got, want = v2.check_frame(d, msg_id, sysid, compid), model.decide(d, sysid, compid)
            check(got == want, f"Verifier says {got}, the spec {want}, for {d.hex()}")


# ---- sitl: one vehicle's receive path ------------------------------------------------------

_SERVER = None
_SINK = None


def _server():
    global _SERVER, _SINK
    if _SERVER is None:
        from sitl.server import ServerConfig, SimServer
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        _SERVER = SimServer(ServerConfig(n_vehicles=1, base_port=port, signing_key=TEST_KEY, clock="lockstep",
                                         scenario="empty"))
        _SINK = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the peer's replies land here
        _SINK.bind(("127.0.0.1", 0))
        _SINK.setblocking(False)
    return _SERVER


_HOME = None


def _fresh_vehicle(s):
    """A new vehicle 1 (as SimServer builds it) and fresh link state, so each input starts alike."""
    from sitl.vehicle import MavVehicle
    global _HOME
    old = s.vehicles[0]
    if _HOME is None:
        _HOME = old.home_ned_m.copy()
    v = MavVehicle(old.cfg, s.airframe, _HOME, start_wall_s=s.start_wall_s, unix_epoch_s=T0_UNIX_S)
    s.vehicles[0] = v
    s.verifiers[0] = Verifier(TEST_KEY, clock=clock)
    s.peers[0].clear()
    s.companion_seq[0].clear()
    s.security[0].clear()
    s.stats.extra.pop("handler_errors", None)
    s.answered[0] = False
    return v


def fuzz_sitl_link(data: bytes) -> None:
    """SimServer._datagram on a signed vehicle link: it never raises, no handler fails, every
    message handed to the vehicle is a genuine frame, newer on its stream; peers capped."""
    s = _server()
    v = _fresh_vehicle(s)
    frames = Frames()
    dgs = datagrams_of(data, frames)
    acc = _Accepted(frames, bool(data) and data[0] % 2 == 0)
    real = v.handle

    def handle(msg, *a):  # the vehicle's own handler, watched
        acc.add(msg, "sitl vehicle")
        return real(msg, *a)

    v.handle = handle
    addr = _SINK.getsockname()
    for d in dgs:
        s._datagram(0, d, addr)
    check(len(s.peers[0]) <= 16, "peer table beyond its cap")
    check(not s.stats.extra.get("handler_errors"),
          f"a vehicle handler raised: {s.stats.extra.get('last_handler_error')}")
    try:
        while True:
            _SINK.recv(65535)
    except BlockingIOError:
        pass


# ---- the agent's autopilot link ------------------------------------------------------------

_LINK_SOCK_KEEP = []


def _autopilot_link(signed: bool):
    from autonomy.flight.autopilot import AutopilotLink
    link = AutopilotLink("udpin:127.0.0.1:0", sysid=1, signing_key=TEST_KEY if signed else None)
    if link.verifier is not None:
        link.verifier = Verifier(TEST_KEY, clock=clock)
    return link


def fuzz_autopilot(data: bytes) -> None:
    """AutopilotLink.recv (pymavlink's UDP connection and parser, fed the datagrams in place
    of its socket): nothing it returns is from another system, has non-finite or unbounded
    flight fields, or (signed link) is unsigned, forged or replayed; its lists stay bounded."""
    from autonomy.flight.autopilot import autopilot_message_ok
    if not data:
        return
    signed = data[0] & 2 == 0
    frames = Frames()
    dgs = datagrams_of(bytes([data[0] & 1]) + data[1:], frames, sysid=1, compid=1)
    link = _autopilot_link(signed)
    queue = deque(dgs)
    link.m.recv = lambda n=None: queue.popleft() if queue else b""  # the datagrams, in place of recvfrom
    link.m.select = lambda timeout: bool(queue)
    acc = _Accepted(frames, data[0] % 2 == 0)
    try:
        for _ in range(len(dgs) + 2):
            for m in link.recv(0.0002):  # the drain after a LOCAL_POSITION_NED included
                check(m.get_srcSystem() == 1, f"message from system {m.get_srcSystem()} returned")
                check(autopilot_message_ok(m), f"non-finite or unbounded fields returned: {m}")
                if signed:
                    acc.add(m, "autopilot link")
            if not queue:
                break
        check(len(link.events) <= 100, "events list unbounded")
        check(len(link.texts) <= 100, f"{len(link.texts)} texts kept")
    finally:
        link.close()
