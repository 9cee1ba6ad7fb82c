"""MAVLink 2 message signing for every link of the stack: keys, signing out, checking in.

One 32-byte secret key per run signs every frame on every link (autopilot <-> agent,
station <-> sitl, agent <-> shim <-> agent). The MAVLink signing spec
(https://mavlink.io/en/guide/message_signing.html) fixes the frame: incompat flag 0x01 and
a 13-byte trailer (link id, 48-bit timestamp in 10 us units since 2015-01-01, the first 48
bits of SHA-256(key + frame up to and including the timestamp)).

Outgoing frames are signed by pymavlink (:func:`sign_outgoing`). Incoming frames are checked
by our own :class:`Verifier`, not by pymavlink's ``check_signature``: that one (pymavlink
2.4.x) stores a new stream's timestamp *before* it checks the signature, so one forged frame
with a timestamp of 2^48 - 1 silences the genuine stream it names for good. The rules here
are the spec's, in the order that makes them safe:

1. an unsigned frame is refused (counted ``unsigned``) unless its message id is in
   ``accept_unsigned`` (empty by default: our vehicles accept nothing unsigned);
2. the signature is checked first, in constant time (``bad_signature``); a frame that fails
   changes no state at all;
3. then the timestamp, per stream (system id, component id, link id): it must be greater
   than the last one accepted on that stream (``replayed``); a stream seen for the first
   time may start at most one minute behind the local timestamp (``stale``);
4. an accepted frame moves its stream's timestamp, and the local timestamp, forward.

So a forger (no key) cannot move any timestamp, and a replay of a genuine frame is refused
because its stream has already passed its timestamp. Streams are created only by correctly
signed frames, so their table is bounded by the key holders (and capped regardless).

Keys reach processes as files (``--signing-key FILE``): 64 hex digits, or 32 raw bytes, or a
:class:`Keyring` file (the keys of one process under per-vehicle keys). ``swarm-launch``
hands each child its keys through an inherited pipe (``/dev/fd/N``), so a key is never on a
command line, in the environment, in a log or in the run folder.

**Per-vehicle keys** (``swarm-launch --keys per-vehicle``): as real fleets key each vehicle,
every UAV i gets two keys of its own, derived one-way from the run's master key
(:func:`derive_key`, HMAC-SHA-256 of a label naming the link and the UAV):

- ``autopilot i``: vehicle i's autopilot link (the simulated vehicle, its agent, and a ground
  station that takes it over);
- ``radio i``: UAV i's link with the swarm radio. The shim accepts a frame from system id
  i + 1 only under ``radio i`` (:class:`Verifier` with ``sender_keys``) and re-signs what it
  delivers to UAV k with ``radio k`` (:meth:`FrameSigner.sign` with ``resign``).

A process holds only the keys of the links it ends: an agent its UAV's two, an agent host
those of the UAVs it flies, the simulator every ``autopilot`` key (it plays every autopilot),
the shim every ``radio`` key. So a key taken from one companion computer signs nothing that
another vehicle or the shim accepts as another UAV, and the master key (kept by whoever
launched the run) never leaves the launcher. A station derives vehicle i's key from the
master: ``python -m comms.radio.signing derive MASTER --uav i``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import time
from collections import Counter, OrderedDict
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

__all__ = ["FrameSigner", "KEY_BYTES", "Keyring", "derive_key", "load_keyring", "as_keyring", "LINK_AUTOPILOT", "LINK_RADIO", "LINK_SHIM", "LINK_STATION", "KeyError_",
           "new_key", "load_key", "parse_key", "mavlink_timestamp", "sign_outgoing", "Verifier",
           "frame_is_signed", "key_pipe"]

KEY_BYTES = 32
SIGNATURE_BYTES = 13
IFLAG_SIGNED = 0x01
MAVLINK_EPOCH_UNIX_S = 1420070400          # 2015-01-01T00:00:00Z
NEW_STREAM_WINDOW = 60 * 100_000           # one minute in 10 us units (the spec, pymavlink, C library)
MAX_STREAMS = 4096

# Link ids (the trailer's first byte): one per kind of link, so that a process's frames on
# different links form different streams and their timestamps never collide.
LINK_AUTOPILOT = 1   # a vehicle (sitl) and the agent's autopilot link
LINK_RADIO = 2       # an agent's frames to the swarm radio
LINK_SHIM = 3        # frames the shim re-frames (payload symbols after the channel)
LINK_STATION = 4     # ground stations and test clients


class KeyError_(ValueError):
    """A signing key that cannot be used; the message says why."""


def new_key() -> bytes:
    """A fresh random 32-byte key (``secrets``: the OS's CSPRNG)."""
    return secrets.token_bytes(KEY_BYTES)


def parse_key(data: bytes) -> bytes:
    """32 raw bytes, or 64 hex digits (surrounding whitespace ignored)."""
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == KEY_BYTES:
        return bytes(data)
    raise KeyError_(f"a signing key is {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex digits, got {len(data)} bytes")


def load_key(path: str | os.PathLike) -> bytes:
    """The key in ``path`` (a file, or ``/dev/fd/N`` for an inherited pipe); one-line errors."""
    try:
        with open(path, "rb") as f:
            data = f.read(4 * KEY_BYTES + 1)
    except OSError as e:
        raise KeyError_(f"cannot read signing key {path}: {e.strerror or e}") from None
    try:
        key = parse_key(data)
    except KeyError_ as e:
        raise KeyError_(f"signing key {path}: {e}") from None
    if key == bytes(KEY_BYTES):
        raise KeyError_(f"signing key {path} is all zeros (that key disables signing in MAVLink)")
    return key


LINK_KINDS = ("autopilot", "radio")
KEYRING_HEADER = "# semanticbc-swarm keyring"
MAX_KEYRING_BYTES = 1 << 20


def derive_key(master: bytes, link: str, uav: int) -> bytes:
    """UAV ``uav``'s key for ``link`` ('autopilot' or 'radio'), derived one way from
    ``master``: HMAC-SHA-256(master, 'semanticbc-swarm/<link>/<uav>'). Knowing one derived key
    tells nothing of the master or of any other UAV's key."""
    if link not in LINK_KINDS:
        raise KeyError_(f"a key is derived for one of {LINK_KINDS}, not {link!r}")
    if len(master) != KEY_BYTES:
        raise KeyError_(f"a master key is {KEY_BYTES} bytes, got {len(master)}")
    if not 0 <= int(uav) < 255:
        raise KeyError_(f"UAV index must be 0..254, got {uav}")
    return hmac.new(bytes(master), f"semanticbc-swarm/{link}/{int(uav)}".encode(), hashlib.sha256).digest()


class Keyring:
    """The signing keys one process holds: one key for every link (``run``), or per-vehicle
    keys (module docstring) by link kind and UAV index. Asking for a key the ring lacks is a
    :class:`KeyError_`, never a silent fall-back to another key."""

    def __init__(self, run: bytes | None = None, keys: dict[tuple[str, int], bytes] | None = None) -> None:
        if (run is None) == (not keys):
            raise KeyError_("a keyring holds either one run key or per-vehicle keys")
        for k in ([run] if run is not None else list(keys.values())):
            if len(k) != KEY_BYTES:
                raise KeyError_(f"a signing key is {KEY_BYTES} bytes, got {len(k)}")
            if k == bytes(KEY_BYTES):
                raise KeyError_("an all-zero key disables signing in MAVLink")
        self.run = None if run is None else bytes(run)
        self.keys = {} if run is not None else {(str(a), int(u)): bytes(k) for (a, u), k in keys.items()}

    @classmethod
    def per_vehicle(cls, master: bytes, uavs, links=LINK_KINDS) -> "Keyring":
        """The derived keys of ``links`` for ``uavs`` (what one process of a run holds)."""
        return cls(keys={(link, u): derive_key(master, link, u) for link in links for u in uavs})

    @property
    def per_vehicle_keys(self) -> bool:
        return self.run is None

    def key(self, link: str, uav: int) -> bytes:
        if self.run is not None:
            return self.run
        try:
            return self.keys[(link, int(uav))]
        except KeyError:
            raise KeyError_(f"this keyring holds no {link} key for UAV {uav}") from None

    def autopilot(self, uav: int) -> bytes:
        return self.key("autopilot", uav)

    def radio(self, uav: int) -> bytes:
        return self.key("radio", uav)

    def by_sysid(self, link: str) -> dict[int, bytes]:
        """{system id: key} of ``link``'s per-vehicle keys (UAV i flies system id i + 1)."""
        return {u + 1: k for (a, u), k in self.keys.items() if a == link}

    def to_bytes(self) -> bytes:
        if self.run is not None:
            return self.run.hex().encode()
        lines = [KEYRING_HEADER] + [f"{a} {u} {k.hex()}" for (a, u), k in sorted(self.keys.items())]
        return ("\n".join(lines) + "\n").encode()

    @classmethod
    def parse(cls, data: bytes) -> "Keyring":
        """A single key (:func:`parse_key`) or a keyring file: lines ``<link> <uav> <64 hex>``
        under the header line, '#' comments and blank lines ignored."""
        if not data.lstrip().startswith(b"#"):
            return cls(run=parse_key(data))
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            raise KeyError_("a keyring file is ASCII text") from None
        keys: dict[tuple[str, int], bytes] = {}
        for n, line in enumerate(text.splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 3 or parts[0] not in LINK_KINDS or not parts[1].isdigit() or int(parts[1]) >= 255:
                raise KeyError_(f"keyring line {n}: want '<autopilot|radio> <uav 0..254> <64 hex digits>'")
            if (parts[0], int(parts[1])) in keys:
                raise KeyError_(f"keyring line {n}: {parts[0]} {parts[1]} given twice")
            keys[(parts[0], int(parts[1]))] = parse_key(parts[2].encode())
        if not keys:
            raise KeyError_("the keyring holds no key")
        return cls(keys=keys)

    def __repr__(self) -> str:  # never the keys themselves
        if self.run is not None:
            return "Keyring(one run key)"
        return f"Keyring({len(self.keys)} per-vehicle keys)"


def as_keyring(key: "bytes | Keyring | None") -> "Keyring | None":
    """A keyring from a run key (bytes), a keyring, or None."""
    if key is None or isinstance(key, Keyring):
        return key
    return Keyring(run=bytes(key))


def load_keyring(path: str | os.PathLike) -> Keyring:
    """The key or keyring in ``path`` (a file, or ``/dev/fd/N``); one-line errors."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_KEYRING_BYTES + 1)
    except OSError as e:
        raise KeyError_(f"cannot read signing key {path}: {e.strerror or e}") from None
    if len(data) > MAX_KEYRING_BYTES:
        raise KeyError_(f"signing key {path}: larger than a keyring can be ({MAX_KEYRING_BYTES} bytes)")
    try:
        return Keyring.parse(data)
    except KeyError_ as e:
        raise KeyError_(f"signing key {path}: {e}") from None


def key_pipe(key: "bytes | Keyring") -> int:
    """A pipe holding ``key`` (hex, or a keyring's text); returns the read end (inheritable)
    for a child to open as ``/dev/fd/N``. The write end is closed, so the child reads the key
    then EOF. (A keyring of 250 UAVs is ~40 kB, inside a Linux pipe's 64 kB buffer.)"""
    data = key.to_bytes() if isinstance(key, Keyring) else key.hex().encode()
    if len(data) > 65536:
        raise KeyError_(f"a keyring of {len(data)} bytes does not fit a pipe's buffer")
    r, w = os.pipe()
    os.write(w, data)
    os.close(w)
    os.set_inheritable(r, True)
    return r


def mavlink_timestamp(unix_s: float | None = None) -> int:
    """Now (or ``unix_s``) in the signing clock: 10 us units since 2015-01-01."""
    t = time.time() if unix_s is None else unix_s
    return max(int((t - MAVLINK_EPOCH_UNIX_S) * 100_000), 0)


def _accept_all(_mav, _msg_id) -> bool:
    return True


def sign_outgoing(mav: mavlink2.MAVLink, key: bytes, link_id: int) -> mavlink2.MAVLink:
    """Make ``mav`` sign every frame it packs, with ``link_id`` and a timestamp starting at
    the current time (pymavlink then adds one per frame, as the spec asks).

    pymavlink's own inbound check is switched off on this object (it is unsafe, see the
    module docstring): frames it parses come back whether signed or not, and the caller runs
    them through a :class:`Verifier`."""
    if len(key) != KEY_BYTES:
        raise KeyError_(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.link_id = int(link_id) & 0xFF
    mav.signing.timestamp = max(mav.signing.timestamp, mavlink_timestamp())
    mav.signing.allow_unsigned_callback = _accept_all
    mav.check_signature = lambda *_a, **_k: True  # the Verifier decides, after parsing
    return mav


class FrameSigner:
    """Signs already packed MAVLink 2 frames at the moment they are sent.

    The spec wants a stream's timestamps to rise in the order the receiver gets its frames.
    A sender that packs frames in one order and sends them in another (the simulator puts a
    command's ACK before the message the command produced) must therefore sign at the
    socket, not when packing: this sets the signed flag, recomputes the CRC (the flag is
    covered by it) and appends link id, timestamp and signature. The timestamp is the later
    of the previous one + 1 and the clock, so it tracks real time and never repeats."""

    def __init__(self, key: bytes, link_id: int, *, clock=time.time, resequence: bool = False) -> None:
        if len(key) != KEY_BYTES:
            raise KeyError_(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self.key, self.link_id, self._clock = bytes(key), int(link_id) & 0xFF, clock
        self.timestamp = mavlink_timestamp(clock())
        self.resequence = resequence
        """Also renumber the MAVLink sequence in sending order (it counts frames on the link),
        so receivers' loss counters see no gap where the sender only reordered."""
        self.seq = 0

    def sign(self, frame: bytes, *, resign: bool = False) -> bytes:
        """``frame`` signed; a signed frame stays as it is unless ``resign`` (its signature
        is then replaced by ours: the shim re-signs what it relays under per-vehicle keys)."""
        if len(frame) < 12 or frame[0] != 0xFD or (frame[2] & IFLAG_SIGNED and not resign):
            return frame  # MAVLink 1 cannot be signed; a signed frame stays as it is
        from pymavlink.dialects.v20.common import mavlink_map, x25crc

        body = bytearray(frame[:10 + frame[1]])
        body[2] |= IFLAG_SIGNED
        if self.resequence:
            body[4] = self.seq
            self.seq = (self.seq + 1) & 0xFF
        msg_id = body[7] | (body[8] << 8) | (body[9] << 16)
        crc = x25crc(body[1:])
        crc.accumulate(bytes([mavlink_map[msg_id].crc_extra]))
        body += struct.pack("<H", crc.crc)
        self.timestamp = max(self.timestamp + 1, mavlink_timestamp(self._clock()))
        body += bytes([self.link_id]) + self.timestamp.to_bytes(6, "little")
        return bytes(body + hashlib.sha256(self.key + body).digest()[:6])


def frame_is_signed(frame: bytes) -> bool:
    return len(frame) > SIGNATURE_BYTES and frame[0] == 0xFD and bool(frame[2] & IFLAG_SIGNED)


_TS = struct.Struct("<IH")


class Verifier:
    """Checks parsed frames against one key, the spec's rules (module docstring); counts why
    frames were refused in :attr:`refused`.

    ``check(msg)`` takes a pymavlink message (its ``get_msgbuf()`` is the frame as received)
    and returns ``None`` if it may be acted on, else the reason it was refused.
    """

    def __init__(self, key: bytes | None, *, accept_unsigned: frozenset[int] = frozenset(),
                 clock=time.time, sender_keys: dict[int, bytes] | None = None) -> None:
        """``key``: the link's one key; or ``sender_keys`` {system id: key}, each sender's own
        (a frame from a system id without a key is refused, counted ``unknown_sender``)."""
        if (key is None) == (sender_keys is None):
            raise KeyError_("a verifier checks against one key or against each sender's key")
        for k in ([key] if key is not None else list(sender_keys.values())):
            if len(k) != KEY_BYTES:
                raise KeyError_(f"a signing key is {KEY_BYTES} bytes, got {len(k)}")
        self.key = None if key is None else bytes(key)
        self._sender_hash = None if sender_keys is None else {int(s): hashlib.sha256(bytes(k))
                                                             for s, k in sender_keys.items()}
        self.accept_unsigned = frozenset(accept_unsigned)
        self._clock = clock
        self.timestamp = mavlink_timestamp(clock())
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.accepted = 0
        self.accepted_unsigned = 0
        self.refused: Counter = Counter()

    def check_frame(self, frame: bytes, msg_id: int, sysid: int, compid: int) -> str | None:
        if not frame_is_signed(frame):
            if msg_id in self.accept_unsigned:
                self.accepted_unsigned += 1
                return None
            self.refused["unsigned"] += 1
            return "unsigned"
        if self._sender_hash is None:
            h = hashlib.sha256(self.key)
        else:
            base = self._sender_hash.get(sysid)
            if base is None:
                self.refused["unknown_sender"] += 1
                return "unknown_sender"
            h = base.copy()
        h.update(memoryview(frame)[:-6])
        if not hmac.compare_digest(h.digest()[:6], bytes(frame[-6:])):
            self.refused["bad_signature"] += 1
            return "bad_signature"
        link_id = frame[-13]
        lo, hi = _TS.unpack_from(frame, len(frame) - 12)
        ts = lo | (hi << 32)
        key = (sysid, compid, link_id)
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                self.refused["replayed"] += 1
                return "replayed"
            self.streams.move_to_end(key)
        else:
            self.timestamp = max(self.timestamp, mavlink_timestamp(self._clock()))
            if ts + NEW_STREAM_WINDOW < self.timestamp:
                self.refused["stale"] += 1
                return "stale"
            if len(self.streams) >= MAX_STREAMS:
                self.streams.popitem(last=False)
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        self.accepted += 1
        return None

    def check(self, msg) -> str | None:
        return self.check_frame(msg.get_msgbuf(), msg.get_msgId(), msg.get_srcSystem(), msg.get_srcComponent())

    def counters(self) -> dict:
        return {"accepted": self.accepted, "accepted_unsigned": self.accepted_unsigned, **dict(self.refused)}


def key_file_for_tests(path: Path, key: bytes) -> Path:
    """Write ``key`` as hex to ``path`` with owner-only permissions (tests and tools)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex())
    return path


def verified_messages(parser, verifier: Verifier, datagram: bytes) -> tuple[list, int, bool]:
    """The messages of one datagram that a signed link may act on, checked *before* parsing.

    A signed link's datagram is whole MAVLink 2 frames back to back (as every sender of
    ours, pymavlink's and the ground stations' UDP links send them). Each frame's signature
    and timestamp are checked on its raw bytes (a SHA-256, microseconds), and only accepted
    frames go to pymavlink's parser; garbage stops the walk (the rest of that datagram is
    dropped). So a flood of forgeries costs a hash each, not a full parse. Returns
    (messages, bad pieces, ended in a truncated frame); refusals are counted in
    ``verifier.refused`` (unsigned, bad_signature, replayed, stale)."""
    from comms.radio.datagram import parse_datagram

    out: list = []
    bad, i, n = 0, 0, len(datagram)
    while i < n:
        magic = datagram[i]
        if magic == 0xFE and i + 8 <= n:                      # MAVLink 1: can never be signed
            flen = 8 + datagram[i + 1]
            if i + flen > n:
                return out, bad + 1, True
            verifier.refused["unsigned"] += 1
            i += flen
            continue
        if magic != 0xFD or i + 10 > n:
            return out, bad + 1, magic == 0xFD
        plen, flags = datagram[i + 1], datagram[i + 2]
        signed = bool(flags & IFLAG_SIGNED)
        flen = 12 + plen + (SIGNATURE_BYTES if signed else 0)
        if i + flen > n:
            return out, bad + 1, True
        frame = datagram[i:i + flen]
        i += flen
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        if verifier.check_frame(frame, msg_id, frame[5], frame[6]) is not None:
            continue
        msgs, b, _ = parse_datagram(parser, frame)
        bad += b
        out += msgs
    return out, bad, False


def main(argv: list[str] | None = None) -> int:
    """``python -m comms.radio.signing``: make a master key, or derive one UAV's key from it."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m comms.radio.signing",
                                 description="MAVLink 2 signing keys of the swarm (module docstring: per-vehicle keys)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    new = sub.add_parser("new", help="write a fresh random master key (64 hex digits, owner-only file)")
    new.add_argument("out", help="file to write (refused if it exists)")
    der = sub.add_parser("derive", help="UAV i's own key, derived from the run's master key "
                                        "(what a ground station needs to take vehicle i over)")
    der.add_argument("master", help="the master key file given to swarm-launch --signing-key")
    der.add_argument("--uav", type=int, required=True, help="UAV index (0 = the leader; system id = index + 1)")
    der.add_argument("--link", choices=LINK_KINDS, default="autopilot",
                     help="which of its links: autopilot (ground stations) or radio (default: %(default)s)")
    der.add_argument("-o", "--out", help="write the key here (owner-only file, refused if it exists); "
                                         "default: print it")
    a = ap.parse_args(argv)

    def write(path: str, key: bytes) -> None:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as e:
            raise KeyError_(f"cannot create {path}: {e.strerror or e}") from None
        with os.fdopen(fd, "w") as f:
            f.write(key.hex() + "\n")

    try:
        if a.cmd == "new":
            write(a.out, new_key())
            print(f"wrote a fresh master key to {a.out}")
            return 0
        key = derive_key(load_key(a.master), a.link, a.uav)
        if a.out:
            write(a.out, key)
            print(f"wrote UAV {a.uav}'s {a.link} key to {a.out}")
        else:
            print(key.hex())
        return 0
    except KeyError_ as e:
        print(f"signing: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
