"""Payload header and fragment wire format: round trips, bit packing, refusals with reasons."""

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.framing import (ENCAPSULATED_DATA_BYTES, HANDSHAKE_TYPE_SEMANTIC_PAYLOAD,
                           DataFragment, HeaderFragment, build_data_fragment,
                           data_fragment_count, encode_payload_frames, fragment_payload,
                           parse_fragment, symbols_per_fragment)
from comms.radio.payload import (HEADER_BYTES, Footprint, LeaderPose, Payload, PayloadError,
                           PayloadHeader, Scheme, pack_codes, pack_header, unpack_codes,
                           unpack_header)
from comms.quantize import dequantize


def make_header(**kw) -> PayloadHeader:
    base = dict(image_id=3, capture_time_us=1_500_000, pose=LeaderPose(1.0, -2.0, -10.0, 0.5),
                footprint=Footprint.axis_aligned(center_north_m=1, center_east_m=-2,
                                                 half_north_m=6, half_east_m=4, yaw_rad=0.5),
                scheme=Scheme.SEMANTIC, symbol_count=1024, bits_per_symbol=8, scale=4.0)
    base.update(kw)
    return PayloadHeader(**base)


def make_payload(n=1024, bits=8, image_id=3, seed=0, scheme=Scheme.SEMANTIC) -> Payload:
    values = np.random.default_rng(seed).standard_normal(n) * 0.7
    h = make_header()
    return Payload.from_values(values, image_id=image_id, capture_time_us=h.capture_time_us,
                               pose=h.pose, footprint=h.footprint, bits_per_symbol=bits,
                               scale=4.0, scheme=scheme)


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(image_id=st.integers(0, 0xFFFF), t_us=st.integers(0, 2**64 - 1),
       pose=st.tuples(finite, finite, finite, finite), corners=st.lists(finite, min_size=8, max_size=8),
       n_pairs=st.integers(0, 5000), bits=st.integers(1, 16), scale=st.floats(1e-3, 1e3),
       scheme=st.sampled_from(list(Scheme)))
def test_header_round_trip(image_id, t_us, pose, corners, n_pairs, bits, scale, scheme):
    h = PayloadHeader(image_id=image_id, capture_time_us=t_us, pose=LeaderPose(*pose),
                      footprint=Footprint(tuple(zip(corners[::2], corners[1::2]))),
                      scheme=scheme, symbol_count=2 * n_pairs, bits_per_symbol=bits, scale=scale)
    buf = pack_header(h)
    assert len(buf) == HEADER_BYTES == 76
    assert unpack_header(buf) == h


def test_header_refusals_name_the_reason():
    buf = bytearray(pack_header(make_header()))
    buf[10] ^= 0x01
    with pytest.raises(PayloadError) as e:
        unpack_header(bytes(buf))
    assert e.value.reason == "bad_header_crc"
    # a well-formed CRC around an unknown scheme is refused for the scheme
    body = bytearray(pack_header(make_header())[:-4])
    body[1] = 7
    with pytest.raises(PayloadError) as e:
        unpack_header(bytes(body) + struct.pack("<I", zlib.crc32(bytes(body))))
    assert e.value.reason == "unknown_scheme"
    with pytest.raises(PayloadError) as e:
        unpack_header(pack_header(make_header())[:40])
    assert e.value.reason == "truncated"
    with pytest.raises(PayloadError, match="even"):
        make_header(symbol_count=1023)
    with pytest.raises(PayloadError, match="scale"):
        make_header(scale=float("nan"))


@settings(max_examples=60, deadline=None)
@given(bits=st.integers(1, 16), n=st.integers(0, 600), seed=st.integers(0, 2**31))
def test_code_packing_round_trip(bits, n, seed):
    codes = np.random.default_rng(seed).integers(0, 1 << bits, size=n).astype(np.uint16)
    buf = pack_codes(codes, bits)
    assert len(buf) == (n * bits + 7) // 8
    np.testing.assert_array_equal(unpack_codes(buf, bits, n), codes)


def test_footprint_axis_aligned_corners_in_image_order():
    fp = Footprint.axis_aligned(center_north_m=10, center_east_m=0, half_north_m=2, half_east_m=1)
    assert fp.corners_ne_m == ((12, -1), (12, 1), (8, 1), (8, -1))
    with pytest.raises(ValueError, match="4"):
        Footprint(((0, 0), (1, 1)))


@pytest.mark.parametrize("bits", [1, 4, 8, 12, 16])
def test_fragments_carry_every_symbol(bits):
    p = make_payload(n=2000, bits=bits)
    frags = fragment_payload(p, header_copies=2)
    assert all(len(f) <= ENCAPSULATED_DATA_BYTES for f in frags)
    parsed = [parse_fragment(f) for f in frags]
    headers = [f for f in parsed if isinstance(f, HeaderFragment)]
    data = sorted((f for f in parsed if isinstance(f, DataFragment)), key=lambda f: f.index)
    assert [h.copy_index for h in headers] == [0, 1]
    assert isinstance(parsed[0], HeaderFragment) and isinstance(parsed[-1], HeaderFragment)
    assert len(data) == data_fragment_count(2000, bits) == p.header.n_fragments
    per = symbols_per_fragment(bits)
    got = np.concatenate([unpack_codes(f.body, bits, min(per, 2000 - f.index * per)) for f in data])
    np.testing.assert_array_equal(got, p.codes)


def test_frames_parse_with_pymavlink_and_keep_trailing_zero_symbols():
    # the lowest code everywhere packs to zero bytes, which MAVLink 2 strips on the wire
    h = make_header(symbol_count=300)
    p = Payload(h, np.zeros(300, dtype=np.uint16))
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    frames = encode_payload_frames(p, mav)
    rx = mavlink2.MAVLink(None)
    msgs = rx.parse_buffer(b"".join(frames))
    assert msgs[0].get_type() == "DATA_TRANSMISSION_HANDSHAKE"
    assert msgs[0].type == HANDSHAKE_TYPE_SEMANTIC_PAYLOAD and msgs[0].width == h.image_id
    assert msgs[0].packets == len(msgs) - 1
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in msgs)
    assert [m.seqnr for m in msgs[1:]] == list(range(len(msgs) - 1))
    data = [parse_fragment(bytes(m.data)) for m in msgs[1:]]
    bodies = [f.body for f in data if isinstance(f, DataFragment)]
    assert b"".join(bodies) == bytes(300)


def test_fragment_refusals():
    good = build_data_fragment(5, 0, b"\x01\x02")
    with pytest.raises(PayloadError) as e:
        parse_fragment(good + bytes(300))
    assert e.value.reason == "oversize"
    with pytest.raises(PayloadError) as e:
        parse_fragment(good[:-1])
    assert e.value.reason == "truncated"
    bad = bytearray(good)
    bad[3] ^= 0xFF
    with pytest.raises(PayloadError) as e:
        parse_fragment(bytes(bad))
    assert e.value.reason == "bad_fragment_crc"


def test_payload_values_survive_quantisation():
    p = make_payload(n=512, bits=12)
    back = dequantize(p.codes, 12, p.header.scale)
    values = np.random.default_rng(0).standard_normal(512) * 0.7
    assert np.max(np.abs(back - values)) <= 8.0 / 4096
