"""Reassembler under loss, duplication, reordering, interleaving, staleness and fuzzing."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.radio.framing import (DataFragment, build_data_fragment, fragment_payload,
                           fragment_symbol_range, parse_fragment)
from comms.radio.payload import Payload
from comms.radio.reassembly import ReassemblyConfig, Reassembler, serial_diff

from tests.test_payload import make_header, make_payload


def _deliver_all(r: Reassembler, items, t_end=100.0):
    out = []
    for src, frag in items:
        out += r.push(src, frag, 0.0)
    out += r.poll(t_end)
    return out


def _check_against(got, payload: Payload, kept_fragments):
    h = payload.header
    assert got.header == h
    kept_data = {f.index for f in map(parse_fragment, kept_fragments) if isinstance(f, DataFragment)}
    assert got.fragments_received == len(kept_data)
    assert np.array_equal(got.codes[got.received_mask], payload.codes[got.received_mask])
    assert np.all(got.codes[~got.received_mask] == 0)
    assert np.all(got.values[~got.received_mask] == 0.0)
    expected_mask = np.zeros(h.symbol_count, bool)
    for i in kept_data:
        start, stop = fragment_symbol_range(i, h.symbol_count, h.bits_per_symbol)
        expected_mask[start:stop] = True
    assert np.array_equal(got.received_mask, expected_mask)


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_loss_duplication_reordering(data):
    payload = make_payload(n=2000, bits=8, seed=data.draw(st.integers(0, 100)))
    frags = fragment_payload(payload, header_copies=2)
    keep = data.draw(st.lists(st.booleans(), min_size=len(frags), max_size=len(frags)))
    kept = [f for f, k in zip(frags, keep) if k]
    dups = data.draw(st.lists(st.sampled_from(kept), max_size=6)) if kept else []
    order = data.draw(st.permutations(kept + dups))
    r = Reassembler()
    got = _deliver_all(r, [(1, f) for f in order])
    n_headers = sum(not isinstance(parse_fragment(f), DataFragment) for f in kept)
    has_header = n_headers > 0
    if not has_header:
        assert got == []
        assert r.stats.images_lost_header == (1 if kept else 0)
        return
    assert len(got) == 1
    _check_against(got[0], payload, kept)
    # the second header copy is redundant by design: a duplicate (or stale once complete)
    assert r.stats.duplicates + r.stats.dropped["stale"] == len(dups) + n_headers - 1


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_interleaved_images_and_senders(seed):
    rng = np.random.default_rng(seed)
    payloads = {(src, i): make_payload(n=1500, image_id=i, seed=src * 10 + i)
                for src in (1, 2) for i in (40, 41, 42)}
    items = [(src, f) for (src, _), p in payloads.items() for f in fragment_payload(p)]
    items = [items[k] for k in rng.permutation(len(items))]
    r = Reassembler(ReassemblyConfig(max_images_in_flight=4))
    got = _deliver_all(r, items)
    assert sorted((g.source_sysid, g.header.image_id) for g in got) == sorted(payloads)
    for g in got:
        p = payloads[(g.source_sysid, g.header.image_id)]
        assert g.complete and np.array_equal(g.codes, p.codes)


def test_timeout_delivers_partial_with_erasures_and_late_fragments_are_stale():
    p = make_payload(n=1024)
    frags = fragment_payload(p)  # header, d0..d4, header
    r = Reassembler(ReassemblyConfig(timeout_s=0.5))
    for f in frags[:3]:
        assert r.push(7, f, 0.0) == []
    assert r.poll(0.4) == []
    (got,) = r.poll(0.6)
    assert not got.complete and got.fragments_received == 2 and got.erased_symbols == 1024 - 488
    assert r.stats.images_partial == 1 and r.stats.fragments_erased == 3
    for f in frags[3:]:  # d2, d3, d4 and the last header copy
        assert r.push(7, f, 0.7) == []
    assert r.stats.dropped["stale"] == 4


def test_too_many_in_flight_evicts_the_oldest():
    r = Reassembler(ReassemblyConfig(max_images_in_flight=2))
    firsts = [fragment_payload(make_payload(image_id=i))[:2] for i in range(3)]
    out = []
    for pair in firsts:
        for f in pair:
            out += r.push(1, f, 0.0)
    assert [g.header.image_id for g in out] == [0]


def test_old_image_is_stale_and_restart_is_accepted():
    r = Reassembler(ReassemblyConfig(max_images_in_flight=2, restart_gap=100))
    for i in (10, 11, 12):
        assert len(_deliver_all(r, [(1, f) for f in fragment_payload(make_payload(image_id=i))],
                                t_end=0.0)) == 1
    stale_before = r.stats.dropped["stale"]  # each image's last header copy came late
    # image 5 was never seen, but is older than anything still in flight: stale
    assert r.push(1, fragment_payload(make_payload(image_id=5))[0], 0.0) == []
    assert r.stats.dropped["stale"] == stale_before + 1
    # id 65000 is 548 behind 12 (wrapping): the sender restarted, accept it
    got = _deliver_all(r, [(1, f) for f in fragment_payload(make_payload(image_id=65000))])
    assert [g.header.image_id for g in got] == [65000]
    assert serial_diff(2, 65534) == 4 and serial_diff(65534, 2) == -4


def test_late_header_drops_data_that_does_not_fit():
    p = make_payload(n=600)  # 3 data fragments, the last holds 112 symbols
    frags = fragment_payload(p)
    r = Reassembler()
    r.push(1, build_data_fragment(p.header.image_id, 9, b"\x00" * 10), 0.0)  # no such index
    out = []
    for f in frags:
        out += r.push(1, f, 0.0)
    assert len(out) == 1 and out[0].complete
    assert r.stats.dropped["bad_index"] == 1


def test_fuzz_random_and_mutated_fragments_never_raise():
    rng = np.random.default_rng(1234)
    good = [f for i in range(4) for f in fragment_payload(make_payload(n=800, image_id=i, bits=8))]
    r = Reassembler(ReassemblyConfig(timeout_s=0.01))
    delivered = 0
    for k in range(6000):
        choice = rng.integers(4)
        if choice == 0:
            frag = rng.bytes(int(rng.integers(0, 300)))
        else:
            frag = bytearray(good[int(rng.integers(len(good)))])
            for _ in range(int(rng.integers(1, 4))):
                op = rng.integers(3)
                if op == 0 and frag:
                    frag[int(rng.integers(len(frag)))] = int(rng.integers(256))
                elif op == 1:
                    frag = frag[: int(rng.integers(0, len(frag) + 1))]
                else:
                    frag += rng.bytes(int(rng.integers(1, 40)))
            frag = bytes(frag)
        for g in r.push(int(rng.integers(1, 4)), frag, k * 1e-3) + r.poll(k * 1e-3):
            delivered += 1
            assert g.codes.shape == g.received_mask.shape == g.values.shape
            assert g.codes.size == g.header.symbol_count
            assert np.all(g.values[~g.received_mask] == 0)
    s = r.stats
    assert s.fragments == 6000
    assert sum(s.dropped.values()) > 1000  # most mutations are caught by a CRC or a length
    assert {"bad_fragment_crc", "truncated", "oversize"} <= set(s.dropped)
    # mutated-but-valid survivors still produce well-formed images (checked above)
    assert delivered >= 0


def test_header_fragment_for_a_different_header_is_a_conflict():
    p = make_payload(n=1024)
    other = Payload(make_header(symbol_count=1024, capture_time_us=9), p.codes)
    r = Reassembler()
    r.push(1, fragment_payload(p)[0], 0.0)
    r.push(1, fragment_payload(other)[0], 0.0)
    assert r.stats.dropped["header_conflict"] == 1


def test_a_new_header_under_a_delivered_id_is_a_restart():
    first = make_payload(n=1024, image_id=3)
    again = Payload(make_header(image_id=3, capture_time_us=1), first.codes[::-1].copy())
    r = Reassembler()
    assert len(_deliver_all(r, [(1, f) for f in fragment_payload(first)], t_end=0.0)) == 1
    got = _deliver_all(r, [(1, f) for f in fragment_payload(again)], t_end=0.0)
    assert len(got) == 1 and got[0].header.capture_time_us == 1
    assert np.array_equal(got[0].codes, again.codes)
