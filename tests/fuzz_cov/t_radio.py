"""Harnesses of the swarm radio: the agent's radio client, the shim's core, fragment
reassembly, and the payload header / fragment / code parsers."""

from __future__ import annotations

import binascii
import math
import struct
import zlib

import numpy as np
from pymavlink.dialects.v20 import common as M

from comms.radio.client import NeighbourState, RadioConfig, RadioProtocol
from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.framing import (DataFragment, HeaderFragment, build_data_fragment, build_header_fragment,
                                 encode_payload_frames, fragment_payload, fragment_symbol_range, parse_fragment)
from comms.radio.payload import (HEADER_BYTES, Footprint, LeaderPose, Payload, PayloadError, PayloadHeader, Scheme,
                                 pack_codes, pack_header, unpack_codes, unpack_header)
from comms.radio.reassembly import ReassemblyConfig, Reassembler, ReceivedPayload
from comms.radio.signing import FrameSigner, LINK_RADIO

from .common import TEST_KEY, Frames, InvariantError, check, clock, split_datagrams

_F32 = struct.Struct("<f")


def _f(fdp) -> float:
    return _F32.unpack(fdp.ConsumeBytes(4).ljust(4, b"\0"))[0] if fdp.ConsumeBool() else float(fdp.ConsumeIntInRange(-50, 50))


def _payload(fdp, image_id: int) -> Payload | None:
    """A payload the fuzzer sizes: 0..600 symbols (even) of 1..16 bits, codes from its bytes."""
    bits = fdp.ConsumeIntInRange(1, 16)
    n = 2 * fdp.ConsumeIntInRange(0, 300)
    raw = np.frombuffer(fdp.ConsumeBytes(2 * n).ljust(2 * n, b"\0"), dtype="<u2")
    codes = (raw & ((1 << bits) - 1)).astype(np.uint16)
    try:
        h = PayloadHeader(image_id=image_id, capture_time_us=fdp.ConsumeIntInRange(0, (1 << 64) - 1),
                          pose=LeaderPose(_f(fdp), _f(fdp), _f(fdp), _f(fdp)),
                          footprint=Footprint(((_f(fdp), _f(fdp)), (1, 2), (2, 2), (2, 1))),
                          scheme=Scheme(fdp.ConsumeIntInRange(0, 1)), symbol_count=n, bits_per_symbol=bits,
                          scale=abs(_f(fdp)) or 1.0)
    except PayloadError:
        return None
    return Payload(h, codes)


def _liar_header(fdp, p: Payload) -> PayloadHeader | None:
    """A header under the payload's id whose sizes disagree with its fragments."""
    h = p.header
    try:
        return PayloadHeader(image_id=h.image_id, capture_time_us=h.capture_time_us, pose=h.pose,
                             footprint=h.footprint, scheme=h.scheme,
                             symbol_count=2 * fdp.ConsumeIntInRange(0, 1 << 23),
                             bits_per_symbol=fdp.ConsumeIntInRange(1, 16), scale=h.scale)
    except PayloadError:
        return None


class _Sent:
    """Every fragment and header pushed whole, by (source, image id[, index])."""

    def __init__(self) -> None:
        self.bodies: dict[tuple, set] = {}
        self.headers: dict[tuple, list] = {}

    def note(self, src: int, frag_bytes: bytes) -> None:
        try:
            f = parse_fragment(frag_bytes)
        except PayloadError:
            return
        if isinstance(f, HeaderFragment):
            self.headers.setdefault((src, f.image_id), []).append(f.header)
        else:
            self.bodies.setdefault((src, f.image_id, f.index), set()).add(f.body)

    def check_delivered(self, r: ReceivedPayload, what: str) -> None:
        h = r.header
        check(isinstance(r, ReceivedPayload), f"{what}: delivered {type(r)}")
        check(h in self.headers.get((r.source_sysid, h.image_id), []), f"{what}: header never sent: {h}")
        n = h.symbol_count
        check(r.codes.shape == (n,) and r.received_mask.shape == (n,) and r.values.shape == (n,),
              f"{what}: arrays do not have the header's {n} symbols")
        check(r.fragments_received <= h.n_fragments, f"{what}: more fragments than the header's")
        check(not r.complete or bool(r.received_mask.all()), f"{what}: complete with erasures")
        check(bool(np.all(r.values[~r.received_mask] == 0.0)) and bool(np.all(np.isfinite(r.values))),
              f"{what}: erased values not 0, or non-finite values")
        check(int(r.codes.max(initial=0)) < (1 << h.bits_per_symbol), f"{what}: codes beyond their bits")
        got = 0
        for index in range(h.n_fragments):
            start, stop = fragment_symbol_range(index, n, h.bits_per_symbol)
            m = r.received_mask[start:stop]
            if not m.any():
                continue
            check(bool(m.all()), f"{what}: fragment {index} partly received")
            got += 1
            body = pack_codes(r.codes[start:stop], h.bits_per_symbol)
            check(body in self.bodies.get((r.source_sysid, h.image_id, index), ()),
                  f"{what}: fragment {index} of image {h.image_id} delivered but never sent whole")
        check(got == r.fragments_received, f"{what}: mask says {got} fragments, count {r.fragments_received}")


def _check_reassembler_bounded(ra: Reassembler) -> None:
    cfg = ra.config
    check(len(ra._sources) <= 256, "reassembly: more sources than system ids")
    for src in ra._sources.values():
        check(len(src.images) <= cfg.max_images_in_flight, "reassembly: images in flight beyond the cap")
        check(len(src.recent) <= cfg.recent_window, "reassembly: recent ids beyond the window")
        for img in src.images.values():
            cap = cfg.max_fragments_before_header if img.header is None else img.header.n_fragments
            check(len(img.bodies) <= max(cap, cfg.max_fragments_before_header),
                  "reassembly: fragments held beyond the cap")


# ---- reassembly -----------------------------------------------------------------------------

def fuzz_reassembly(data: bytes) -> None:
    """Reassembler.push/poll over fragments lost, duplicated, reordered, interleaved across
    images and senders, stale, forged (CRC-valid control fields, wrong body or index) and
    headers that disagree with their fragments: it never raises, its state stays capped, and
    every image it delivers holds only a header and fragment bodies that were pushed whole."""
    import atheris
    fdp = atheris.FuzzedDataProvider(data)
    cfg = ReassemblyConfig(timeout_s=fdp.PickValueInList([0.05, 1.0]), max_images_in_flight=fdp.ConsumeIntInRange(1, 4),
                           restart_gap=fdp.PickValueInList([1, 8, 256]), recent_window=fdp.PickValueInList([1, 4, 64]),
                           max_fragments_before_header=fdp.PickValueInList([1, 3, 256]))
    ra, sent, now = Reassembler(cfg), _Sent(), 0.0
    items: list[tuple[int, bytes]] = []
    base_id = fdp.ConsumeIntInRange(0, 0xFFFF)
    for k in range(fdp.ConsumeIntInRange(1, 4)):
        src = fdp.PickValueInList([1, 1, 1, 2, 255])
        image_id = (base_id + fdp.PickValueInList([k, k, 300 * k, -k, 0x8000 + k])) & 0xFFFF
        p = _payload(fdp, image_id)
        if p is None:
            continue
        frags = fragment_payload(p, header_copies=fdp.ConsumeIntInRange(1, 4))
        if fdp.ConsumeBool():
            liar = _liar_header(fdp, p)
            if liar is not None:
                frags.insert(fdp.ConsumeIntInRange(0, len(frags)), build_header_fragment(liar))
        if fdp.ConsumeBool():  # a forged data fragment: valid control CRC, any index and body
            frags.append(build_data_fragment(image_id, fdp.ConsumeIntInRange(0, 0xFFFF),
                                             fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 245))))
        items += [(src, f) for f in frags]
    if not items:
        return
    out: list[ReceivedPayload] = []
    for _ in range(fdp.ConsumeIntInRange(0, 3 * len(items))):
        op = fdp.ConsumeIntInRange(0, 7)
        src, frag = fdp.PickValueInList(items) if op < 2 else items[fdp.ConsumeIntInRange(0, len(items) - 1)]
        if op == 2:  # a damaged one (the CRC should catch control-field damage)
            b = bytearray(frag)
            b[fdp.ConsumeIntInRange(0, len(b) - 1)] ^= 1 << fdp.ConsumeIntInRange(0, 7)
            frag = bytes(b)
        elif op == 3:
            frag = frag[:fdp.ConsumeIntInRange(0, len(frag))]
        elif op == 4:
            now += fdp.PickValueInList([0.01, 0.5, 2.0])
            out += ra.poll(now)
            continue
        sent.note(src, frag)
        out += ra.push(src, frag, now)
        _check_reassembler_bounded(ra)
    out += ra.poll(now + 10.0)
    check(not any(s.images for s in ra._sources.values()), "reassembly: images left after every timeout")
    for r in out:
        sent.check_delivered(r, "reassembly")


# ---- payload header, fragment, codes --------------------------------------------------------

def fuzz_payload(data: bytes) -> None:
    """parse_fragment / unpack_header / unpack_codes on raw bytes (byte 0 bit 0: the harness
    fixes the CRCs first, so the fuzzer reaches the field checks): only PayloadError; what
    parses is in range and round-trips to the same bytes."""
    if not data:
        return
    mode, buf = data[0], bytearray(data[1:])
    if mode & 1 and len(buf) >= 8:
        if mode & 2 and len(buf) >= 8 + HEADER_BYTES:  # the embedded header's CRC-32 too
            h = buf[8:8 + HEADER_BYTES - 4]
            buf[8 + HEADER_BYTES - 4:8 + HEADER_BYTES] = struct.pack("<I", zlib.crc32(h))
        buf[6:8] = struct.pack("<H", binascii.crc_hqx(bytes(buf[:6]), 0xFFFF))
    buf = bytes(buf)
    try:
        frag = parse_fragment(buf)
    except PayloadError as e:
        check(isinstance(e.reason, str) and e.reason, "PayloadError without a reason")
        frag = None
    if isinstance(frag, DataFragment):
        check(len(frag.body) == buf[5] - 8, "data fragment body is not used_len - prefix")
    elif isinstance(frag, HeaderFragment):
        h = frag.header
        check(h.image_id == struct.unpack_from("<H", buf, 1)[0], "header fragment for another image")
        check(0 <= h.symbol_count <= 1 << 24 and h.symbol_count % 2 == 0 and 1 <= h.bits_per_symbol <= 16
              and math.isfinite(h.scale) and h.scale > 0, f"header out of range: {h}")
        again = pack_header(h)
        check(unpack_header(again) == h, "header does not round-trip")
        body = frag_body = buf[8:8 + HEADER_BYTES]
        check(again[:65] == body[:65] and again[66:72] == frag_body[66:72], "header re-packs to other bytes")
    for src in (buf[:HEADER_BYTES], buf):
        try:
            h = unpack_header(src)
        except PayloadError:
            continue
        check(unpack_header(pack_header(h)) == h, "header does not round-trip")
    bits = 1 + (mode >> 4)
    n = (len(buf) * 8) // bits
    n -= n % 2
    try:
        codes = unpack_codes(buf, bits, n + (mode >> 2 & 1))
    except PayloadError:
        check(mode >> 2 & 1 and (n + 1) * bits > len(buf) * 8, "unpack_codes refused a buffer that fits")
        return
    check(codes.dtype == np.uint16 and int(codes.max(initial=0)) < 1 << bits, "codes beyond their bits")
    check(np.array_equal(unpack_codes(pack_codes(codes, bits), bits, codes.size), codes), "codes do not round-trip")


# ---- the radio client -----------------------------------------------------------------------

def _signer(link: int = LINK_RADIO) -> FrameSigner:
    return FrameSigner(TEST_KEY, link, clock=clock)


def _radio_datagrams(fdp, frames: Frames, sent: _Sent, signed: bool) -> list[bytes]:
    """Datagrams of a swarm's traffic: payload bursts (fragments lost, duplicated, reordered),
    states and other frames from the fuzzer, mutated, replayed, split."""
    signer = _signer()
    pool: list[bytes] = []
    for k in range(fdp.ConsumeIntInRange(0, 2)):
        sysid = fdp.PickValueInList([1, 1, 2, 3])
        p = _payload(fdp, (k * 7 + fdp.ConsumeIntInRange(0, 3)) & 0xFFFF)
        if p is None:
            continue
        mav = M.MAVLink(None, srcSystem=sysid, srcComponent=191)
        for fr in encode_payload_frames(p, mav, header_copies=fdp.ConsumeIntInRange(1, 4)):
            if signed and fdp.ConsumeIntInRange(0, 15):
                fr = signer.sign(fr)
                frames.genuine.add(fr)
            pool.append(fr)
    for _ in range(fdp.ConsumeIntInRange(0, 6)):
        pool.append(frames.frame(fdp, sysid=fdp.PickValueInList([1, 2, 3, 4, 9, 0]), compid=191))
    if not pool:
        return []
    out = []
    for _ in range(fdp.ConsumeIntInRange(1, 12)):
        parts = []
        for _ in range(fdp.ConsumeIntInRange(1, 6)):
            fr = fdp.PickValueInList(pool) if fdp.ConsumeBool() else pool[fdp.ConsumeIntInRange(0, len(pool) - 1)]
            parts.append(Frames.mutate(fdp, fr) if fdp.ConsumeIntInRange(0, 3) == 0 else fr)
        out.append(b"".join(parts))
    return out


def _note_fragments(sent: _Sent, datagrams: list[bytes]) -> None:
    """Every ENCAPSULATED_DATA fragment a datagram holds whole (what a receiver may deliver)."""
    p = new_parser()
    for d in datagrams:
        msgs, _, _ = parse_datagram(p, d)
        for m in msgs:
            if m.get_msgId() == M.MAVLINK_MSG_ID_ENCAPSULATED_DATA:
                sent.note(m.get_srcSystem(), bytes(m.data))


def fuzz_radio_client(data: bytes) -> None:
    """RadioProtocol.receive (byte 0 bit 1: signed link): never raises; states only from
    1..n_uavs (not itself), finite and bounded; payloads only from the leader, made of
    fragments and a header that arrived whole (signed: genuinely signed); state capped."""
    import atheris
    if not data:
        return
    signed = not data[0] & 2
    frames, sent = Frames(), _Sent()
    if data[0] % 2 == 0:
        dgs = split_datagrams(data[1:])
    else:
        dgs = _radio_datagrams(atheris.FuzzedDataProvider(data[1:]), frames, sent, signed)
    proto = RadioProtocol(2, RadioConfig(n_uavs=4, leader_sysid=1), signing_key=TEST_KEY if signed else None)
    if signed:
        from comms.radio.signing import Verifier
        proto._verifier = Verifier(TEST_KEY, clock=clock)
    _note_fragments(sent, dgs)
    cfg = proto.config
    now, events = 0.0, []
    for d in dgs:
        now += 0.05
        events += proto.receive(d, now)
        events += proto.poll_timeouts(now)
        _check_reassembler_bounded(proto.reassembler)
    events += proto.poll_timeouts(now + 10.0)
    for ev in events:
        if isinstance(ev, NeighbourState):
            s = ev.state
            check(1 <= ev.sysid <= cfg.n_uavs and ev.sysid != proto.sysid, f"state from system {ev.sysid}")
            check(all(math.isfinite(x) and abs(x) <= cfg.max_position_m for x in s.pos_ned_m)
                  and all(math.isfinite(x) and abs(x) <= cfg.max_speed_m_s for x in s.vel_ned_m_s),
                  f"state out of bounds: {s}")
        elif not isinstance(ev, ReceivedPayload):  # another per-neighbour event of the client's
            sid = getattr(ev, "sysid", None)
            check(sid is not None and 1 <= sid <= cfg.n_uavs and sid != proto.sysid, f"event {ev!r}")
        else:
            check(ev.source_sysid == cfg.leader_sysid,
                  f"payload from {getattr(ev, 'source_sysid', ev)}")
            sent.check_delivered(ev, "radio client")
    if signed and data[0] % 2:
        check(proto.stats.frames_in <= sum(1 for _ in frames.genuine) + sum(d.count(b"\xfd") for d in dgs),
              "more frames than arrived")


# ---- the shim -------------------------------------------------------------------------------

_ADDRS = [("127.0.0.1", 40001 + i) for i in range(5)]


def fuzz_shim(data: bytes) -> None:
    """ShimCore.ingest + poll_due (byte 0 bit 1: signed air), datagrams from 5 addresses with
    the clock advancing: never raises nor counts a handler error; endpoints capped, each a
    valid id; every datagram out goes to a registered agent, is whole valid frames, none of
    them from the receiver itself, states finite and bounded, payload only from the leader,
    every frame either one that arrived whole from the sender or the shim's re-framed
    fragment; signed air: every frame out is correctly signed."""
    import atheris
    from comms.radio.shim_config import ShimConfig
    from comms.radio.shim_core import ShimCore
    if not data:
        return
    signed = not data[0] & 2
    frames, sent = Frames(), _Sent()
    if data[0] % 2 == 0:
        recs = split_datagrams(data[1:])
        metas, dgs = [r[0] if r else 0 for r in recs], [r[1:] for r in recs]
    else:
        fdp = atheris.FuzzedDataProvider(data[1:])
        dgs = _radio_datagrams(fdp, frames, sent, signed)
        metas = [fdp.ConsumeIntInRange(0, 255) for _ in dgs]
    cfg = ShimConfig(n_uavs=4, max_endpoints=3, image_hold_s=0.1, endpoint_timeout_s=1.0)
    core = ShimCore(cfg, signing_key=TEST_KEY if signed else None)
    if signed:
        from comms.radio.signing import Verifier
        core._verifier = Verifier(TEST_KEY, clock=clock)
    now, outs, by_addr = 0.0, [], {}
    for meta, d in zip(metas, dgs):
        addr = _ADDRS[meta % len(_ADDRS)]
        by_addr.setdefault(addr, []).append(d)
        now += (meta >> 3) * 0.02
        core.ingest(d, addr, now)
        check(core.ingest_errors == 0, "a shim handler raised")
        check(len(core._endpoints) <= cfg.max_endpoints, "endpoints beyond max_endpoints")
        sysids = {a: ep.sysid for a, ep in core._endpoints.items()}
        check(all(1 <= s <= cfg.n_uavs for s in sysids.values()), f"endpoint ids {sysids}")
        check(len(set(sysids.values())) == len(sysids), f"two live endpoints share an id: {sysids}")
        outs += [(a, b, dict(sysids)) for a, b in core.poll_due(now)]
    now += 5.0
    outs += [(a, b, {x: ep.sysid for x, ep in core._endpoints.items()}) for a, b in core.poll_due(now)]
    parser = new_parser()
    for addr, dg, sysids in outs:
        check(addr in sysids, f"datagram to an unregistered address {addr}")
        msgs, bad, truncated = parse_datagram(parser, dg)
        check(bad == 0 and not truncated and msgs, f"datagram out is not whole valid frames: {dg.hex()}")
        check(len(dg) <= cfg.max_datagram_bytes or len(msgs) == 1, "datagram out beyond max_datagram_bytes")
        for m in msgs:
            f, sid = bytes(m.get_msgbuf()), m.get_srcSystem()
            check(sid != sysids[addr], f"frame of system {sid} sent back to itself")
            mid = m.get_msgId()
            if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                check(all(math.isfinite(x) and abs(x) <= 1e5 for x in (m.x, m.y, m.z))
                      and all(math.isfinite(x) and abs(x) <= 1e3 for x in (m.vx, m.vy, m.vz)), f"state out: {m}")
            if mid in (M.MAVLINK_MSG_ID_ENCAPSULATED_DATA, M.MAVLINK_MSG_ID_DATA_TRANSMISSION_HANDSHAKE):
                check(sid == cfg.leader_sysid, f"payload traffic from system {sid} on air")
            if signed:
                from .t_mavlink import _sig_ok
                check(f[0] == 0xFD and f[2] & 1 and _sig_ok(f), f"unsigned or forged frame on signed air: {f.hex()}")
            reframed = mid == M.MAVLINK_MSG_ID_ENCAPSULATED_DATA and cfg.channel.kind != "none"
            if not reframed:
                check(any(f in d for a, ds in by_addr.items() for d in ds), f"frame out that never arrived whole: {f.hex()}")
