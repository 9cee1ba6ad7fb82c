"""sitl.fastmav against pymavlink, its reference, on seeded random input: the fast parser gives
pymavlink's messages for every buffer (fast ids, other ids, garbage, corruptions, truncations,
signed frames through comms.radio.signing's checks), the fast signer comms.radio.signing's
FrameSigner's and pymavlink's own signed bytes, and datagram packing keeps every frame in order."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from comms.radio.datagram import new_parser, pack_datagrams, parse_datagram
from comms.radio.signing import FrameSigner, Verifier, mavlink_timestamp, verified_messages
from sitl.fastmav import FAST_MSG_IDS, FastParser, FastSigner, crc16, decode_frames

KEY = bytes(range(1, 33))
_F32 = struct.Struct("<f")


def _f32(rng) -> float:
    """A float32 value as it travels: zeros (MAVLink 2 trims trailing zeros), ordinary values, and
    any bit pattern (NaN, inf, denormals) now and then."""
    k = rng.integers(6)
    if k == 0:
        return 0.0
    if k == 1:
        return _F32.unpack(rng.integers(0, 256, 4, dtype=np.uint8).tobytes())[0]
    return float(np.float32(rng.normal(0, 10.0 ** rng.integers(-3, 4))))


def _setpoint(rng):
    return M.MAVLink_set_position_target_local_ned_message(
        int(rng.integers(0, 2 ** 32)) if rng.integers(4) else 0, int(rng.integers(256)), int(rng.integers(256)),
        int(rng.choice([0, 1, 7, 8, 9, 255])), int(rng.integers(0, 2 ** 16)), *(_f32(rng) for _ in range(11)))


def _heartbeat(rng):
    return M.MAVLink_heartbeat_message(int(rng.integers(256)), int(rng.integers(256)), int(rng.integers(256)),
                                       int(rng.integers(0, 2 ** 32)) if rng.integers(2) else 0,
                                       int(rng.integers(256)), int(rng.integers(256)) if rng.integers(2) else 0)


def _other(rng):
    """A message the fast path leaves to pymavlink."""
    k = rng.integers(3)
    if k == 0:
        return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                              *(_f32(rng) for _ in range(6)))
    if k == 1:
        return M.MAVLink_param_request_list_message(int(rng.integers(256)), 1)
    return M.MAVLink_statustext_message(6, b"hello"[: rng.integers(6)])


def _frame(rng, *, signed: bool = False, fast_only: bool = True) -> bytes:
    mav = M.MAVLink(None, srcSystem=int(rng.integers(1, 256)), srcComponent=int(rng.integers(256)))
    mav.seq = int(rng.integers(256))
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id = int(rng.integers(256))
        mav.signing.timestamp = mavlink_timestamp() + int(rng.integers(1, 1000))
    make = [_setpoint, _heartbeat] if fast_only or rng.integers(3) else [_other]
    return make[rng.integers(len(make))](rng).pack(mav)


def _key(v):
    """A value as comparable data (NaN == NaN, -0.0 != 0.0)."""
    if isinstance(v, float):
        return ("f", struct.pack("<d", v)) if not math.isnan(v) else ("nan",)
    if isinstance(v, (list, tuple)):
        return tuple(_key(x) for x in v)
    return v


def _same(a, b) -> None:
    assert type(a) is type(b)
    assert _key([getattr(a, f) for f in a.get_fieldnames()]) == _key([getattr(b, f) for f in b.get_fieldnames()])
    assert vars(a._header) == vars(b._header)
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf()) and type(a.get_msgbuf()) is type(b.get_msgbuf())
    assert bytes(a._payload) == bytes(b._payload)
    assert (a._crc, a._signed, a._link_id, a.get_type(), a.get_msgId(), a.get_seq(), a.get_srcSystem(),
            a.get_srcComponent()) == (b._crc, b._signed, b._link_id, b.get_type(), b.get_msgId(), b.get_seq(),
                                      b.get_srcSystem(), b.get_srcComponent())


def _same_result(got, want) -> None:
    (gm, gbad, gtrunc), (wm, wbad, wtrunc) = got, want
    assert (len(gm), gbad, gtrunc) == (len(wm), wbad, wtrunc)
    for a, b in zip(gm, wm):
        _same(a, b)


def _corrupt(rng, buf: bytes) -> bytes:
    b = bytearray(buf)
    k = rng.integers(6)
    if k == 0 and b:                                   # a bit flip anywhere (CRC, header, payload)
        j = int(rng.integers(len(b)))
        b[j] ^= 1 << int(rng.integers(8))
    elif k == 1:                                       # truncated
        b = b[: int(rng.integers(len(b)))]
    elif k == 2:                                       # garbage in front or behind
        junk = rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes()
        b = bytearray(junk) + b if rng.integers(2) else b + bytearray(junk)
    elif k == 3 and len(b) > 2:                        # unknown incompatibility flags
        b[2] |= 1 << int(rng.integers(1, 8))
    elif k == 4 and len(b) > 9:                        # an id outside the dialect
        b[7:10] = bytes([0xEE, 0xEE, 0x0E])
    elif len(b) > 1:                                   # a payload length that disagrees with the frame
        b[1] = int(rng.integers(256))
    return bytes(b)


def test_fast_path_decodes_its_ids_and_nothing_else():
    assert FAST_MSG_IDS == {M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED}
    rng = np.random.default_rng(1)
    assert decode_frames(_frame(rng)) is not None
    assert decode_frames(M.MAVLink_param_request_list_message(1, 1).pack(M.MAVLink(None))) is None
    f = M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(M.MAVLink(None), force_mavlink1=True)
    assert decode_frames(f) is None  # MAVLink 1: pymavlink's


@pytest.mark.parametrize("seed", range(4))
def test_fast_parser_gives_pymavlink_messages_for_seeded_random_datagrams(seed):
    rng = np.random.default_rng(seed)
    fast, ref = FastParser(), new_parser()
    for k in range(1500):
        frames = [_frame(rng, signed=bool(rng.integers(4) == 0), fast_only=k % 3 != 0)
                  for _ in range(int(rng.integers(1, 5)))]
        buf = b"".join(frames)
        if k % 4 == 1:
            buf = _corrupt(rng, buf)
        _same_result(parse_datagram(fast, buf), parse_datagram(ref, buf))
    assert fast.fast_frames > 1000  # most clean datagrams did take the fast path


def test_fast_parser_behind_the_signed_link_checks_gives_the_same_messages_and_refusals():
    """sitl's signed path: comms.radio.signing checks every frame's signature and timestamp on
    the raw bytes, then the parser decodes it; the fast parser changes neither."""
    rng = np.random.default_rng(7)
    vf, vr = Verifier(KEY), Verifier(KEY)
    fast, ref = FastParser(), new_parser()
    sent: list[bytes] = []
    for k in range(1500):
        frames = [_frame(rng, signed=bool(rng.integers(5)), fast_only=k % 3 != 0)
                  for _ in range(int(rng.integers(1, 4)))]
        if sent and k % 7 == 0:
            frames.append(sent[int(rng.integers(len(sent)))])      # a replay
        buf = b"".join(frames)
        if k % 5 == 2:
            buf = _corrupt(rng, buf)                                 # forged or damaged
        sent += frames
        _same_result(verified_messages(fast, vf, buf), verified_messages(ref, vr, buf))
        assert vf.counters() == vr.counters() and vf.streams == vr.streams
    assert vf.refused["bad_signature"] and vf.refused["replayed"] and vf.refused["unsigned"] and vf.accepted > 1000


def test_crc16_is_pymavlinks_x25():
    rng = np.random.default_rng(3)
    for n in (0, 1, 9, 53, 280):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16(data) == M.x25crc(data).crc
        c = M.x25crc(data)
        c.accumulate(b"\x8f")
        assert crc16(b"\x8f", crc16(data)) == c.crc


def _sitl_frames(rng, k: int) -> list[bytes]:
    """Frames as the simulator's vehicles pack them: every message it sends, random seq/sysid."""
    out = []
    for _ in range(k):
        mav = M.MAVLink(None, srcSystem=int(rng.integers(1, 251)), srcComponent=1)
        mav.seq = int(rng.integers(256))
        j = rng.integers(5)
        if j == 0:
            m = _heartbeat(rng)
        elif j == 1:
            m = M.MAVLink_local_position_ned_message(int(rng.integers(2 ** 32)), *(_f32(rng) for _ in range(6)))
        elif j == 2:
            m = M.MAVLink_command_ack_message(int(rng.integers(2 ** 16)), int(rng.integers(10)))
        elif j == 3:
            m = M.MAVLink_statustext_message(int(rng.integers(8)), b"Takeoff complete"[: rng.integers(17)])
        else:
            m = M.MAVLink_encapsulated_data_message(int(rng.integers(2 ** 16)),
                                                    list(rng.integers(0, 256, 253) * (rng.integers(3) > 0)))
        out.append(m.pack(mav))
    return out


def _clock(seed: int):
    """A signing clock that moves now and then, sometimes backwards; the same for the same seed."""
    rng, t = np.random.default_rng(seed), [1.75e9]

    def clock():
        t[0] += float(rng.choice([0.0, 0.0, 1e-5, 3e-3, -1e-3]))
        return t[0]
    return clock


@pytest.mark.parametrize("resequence", [False, True])
def test_fast_signer_is_frame_signer_byte_for_byte(resequence):
    rng = np.random.default_rng(11)
    frames = _sitl_frames(rng, 3000)
    frames += [frames[0][:11], FrameSigner(KEY, 4).sign(frames[1])]  # too short; already signed
    a = FrameSigner(KEY, 1, clock=_clock(4), resequence=resequence)
    b = FastSigner(KEY, 1, clock=_clock(4), resequence=resequence)
    for f in frames:
        assert b.sign(f) == a.sign(f)
    assert (a.timestamp, a.seq) == (b.timestamp, b.seq)


def test_fast_signer_gives_pymavlinks_own_signed_frames():
    """pymavlink packing with signing on, and the fast signer over pymavlink's unsigned packing of
    the same message, seq and timestamp: the same bytes (CRC_EXTRA, zero trimming, signature)."""
    rng = np.random.default_rng(5)
    for _ in range(1000):
        msg = [_setpoint, _heartbeat, _other][rng.integers(3)](rng)
        sysid, seq, link, ts = int(rng.integers(1, 256)), int(rng.integers(256)), int(rng.integers(256)), \
            mavlink_timestamp() + int(rng.integers(1, 10 ** 6))
        signed = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        signed.seq = seq
        signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.link_id = KEY, True, link
        signed.signing.timestamp = ts
        want = msg.pack(signed)
        plain = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        plain.seq = seq
        s = FastSigner(KEY, link, clock=lambda: 1.42e9)  # the clock is far behind ts
        s.timestamp = ts - 1
        assert s.sign(msg.pack(plain)) == want


def test_packed_datagrams_keep_every_frame_in_order_within_the_size():
    rng = np.random.default_rng(2)
    for _ in range(200):
        frames = _sitl_frames(rng, int(rng.integers(0, 12)))
        limit = int(rng.choice([0, 100, 300, 1400]))
        out = pack_datagrams(frames, limit)
        assert b"".join(out) == b"".join(frames)
        if limit <= 0:
            assert out == frames
        for d in out:
            msgs, bad, _ = parse_datagram(new_parser(), d)
            assert bad == 0
            assert len(d) <= limit or len(msgs) == 1
        assert sum(len(parse_datagram(new_parser(), d)[0]) for d in out) == len(frames)


def test_server_fast_and_reference_paths_act_alike_on_a_signed_link():
    """Two simulators, one on the fast path and one on pymavlink's, fed the same signed datagrams
    (genuine setpoints, heartbeats and commands, forgeries, replays, unsigned frames, garbage):
    the same refusals, vehicle state and replies (frames compared unsigned: the signing clocks differ)."""
    from comms.radio.signing import LINK_STATION, sign_outgoing
    from sitl.server import ServerConfig, SimServer
    from tests.mav_client import free_port_block

    n, key = 2, KEY
    base = free_port_block(2 * n)
    cfg = dict(n_vehicles=n, flavour="px4", estimator_delay_s=0.0, camera_hz=0.0, clock="lockstep", signing_key=key)
    fast = SimServer(ServerConfig(base_port=base, fast_mavlink=True, **cfg))
    ref = SimServer(ServerConfig(base_port=base + n, fast_mavlink=False, datagram_bytes=0, **cfg))
    sent = {id(fast): [], id(ref): []}
    for srv in (fast, ref):
        srv._sendto = lambda i, wire, addr, out=sent[id(srv)]: out.extend((i, w) for w in wire)
    try:
        rng = np.random.default_rng(9)
        gcs = sign_outgoing(M.MAVLink(None, srcSystem=255, srcComponent=190), key, LINK_STATION)
        forger = sign_outgoing(M.MAVLink(None, srcSystem=255, srcComponent=190), bytes(32 * [7]), LINK_STATION)
        plain = M.MAVLink(None, srcSystem=255, srcComponent=190)
        history: list[bytes] = []
        addr = ("127.0.0.1", 9)
        for k in range(400):
            i = int(rng.integers(n))
            j = rng.integers(10)
            if j < 4:
                m = M.MAVLink_set_position_target_local_ned_message(int(rng.integers(2 ** 32)), i + 1, 1, 1, 0x0DC7,
                                                                     0, 0, -5, *rng.normal(0, 1, 3), 0, 0, 0, 0, 0)
            elif j < 6:
                m = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
            else:
                c = [(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), (M.MAV_CMD_NAV_TAKEOFF, 0), (M.MAV_CMD_DO_SET_MODE, 1)][j % 3]
                m = M.MAVLink_command_long_message(i + 1, 1, c[0], 0, c[1], 6, 0, 0, 0, 0, float("nan"))
            mav = [gcs, gcs, gcs, forger, plain][rng.integers(5)]
            frame = m.pack(mav)
            data = frame if k % 9 else history[int(rng.integers(len(history)))] if history else frame
            if k % 13 == 5:
                data = _corrupt(rng, data)
            history.append(frame)
            for srv in (fast, ref):
                srv._datagram(i, data, addr)
                if k % 10 == 9:
                    srv.physics_step(0.1)
                    srv.emit_telemetry()
        assert [dict(c) for c in fast.security] == [dict(c) for c in ref.security]
        assert sum(fast.security[0].values()) > 50 and any(c["bad_signature"] for c in fast.security)
        for a, b in zip(fast.vehicles, ref.vehicles):
            assert (a.mode, a.armed, a.landed_state, vars(a.counters)) == \
                (b.mode, b.armed, b.landed_state, vars(b.counters))
        assert np.array_equal(fast.state.pos_ned_m, ref.state.pos_ned_m)

        def content(out):  # (vehicle, message type, fields) of every frame, signature and seq aside
            rows = []
            for i, d in out:
                for msg in parse_datagram(new_parser(), d)[0]:
                    fields = {k: v for k, v in msg.to_dict().items() if k not in ("time_unix_usec",)}
                    rows.append((i, msg.get_type(), _key(sorted(fields.items(), key=str))))
            return rows
        got, want = content(sent[id(fast)]), content(sent[id(ref)])
        assert len(got) == len(want) > 100
        assert [r[:2] for r in got] == [r[:2] for r in want]
        same = sum(a == b for a, b in zip(got, want))
        assert same == len(want), [(a, b) for a, b in zip(got, want) if a != b][:3]
        assert fast.stats.frames_out == ref.stats.frames_out == len(sent[id(ref)]) > len(sent[id(fast)])
        assert fast.parser.fast_frames > 100
    finally:
        fast.close()
        ref.close()
