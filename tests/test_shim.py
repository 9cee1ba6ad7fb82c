"""The shim: pure core on a fake clock (SNR, bandwidth, latency, loss, bad input, seeds), and
a real shim process over real UDP with RadioLink agents (round trip, measured against config).
"""

import json
import math
import os
import select
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.framing import build_data_fragment, encapsulated_frame
from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.client import NeighbourState, RadioLink, RadioProtocol, UavState
from comms.radio.reassembly import ReceivedPayload
from comms.radio.shim_config import load_config
from comms.radio.shim_core import ShimCore

REPO = Path(__file__).resolve().parents[1]
FOOTPRINT = Footprint(((10, -5), (10, 5), (0, 5), (0, -5)))


def unit_power_values(n_real, seed):
    # complex CN(0, 1): each real part has variance 1/2, so Es = 1 as the channel assumes
    return np.random.default_rng(seed).standard_normal(n_real) * math.sqrt(0.5)


def payload_of(values, image_id, bits=12, scale=4.0):
    return Payload.from_values(values, image_id=image_id, capture_time_us=image_id * 500_000,
                               pose=LeaderPose(0, 0, -10, 0), footprint=FOOTPRINT,
                               bits_per_symbol=bits, scale=scale)


def measured_snr_db(received: ReceivedPayload, sent_values) -> float:
    err = received.values[received.received_mask] - sent_values[received.received_mask]
    return 10 * math.log10(1.0 / (2 * np.mean(err.astype(np.float64) ** 2)))


class Swarm:
    """Agents (pure RadioProtocols) around a ShimCore on a fake clock."""

    def __init__(self, sysids, **overrides):
        self.core = ShimCore(load_config(None, overrides))
        self.protos = {s: RadioProtocol(s) for s in sysids}
        self.addr = {s: ("127.0.0.1", 20000 + s) for s in sysids}
        self.by_addr = {a: s for s, a in self.addr.items()}
        self.events = {s: [] for s in sysids}
        self.arrivals = {s: [] for s in sysids}  # (time, datagram bytes)
        self.t = 0.0
        for s in sysids:  # register every agent with a heartbeat
            self.send(s, self.protos[s].due_frames(self.t, None))

    def send(self, sysid, frames):
        for f in frames:
            self.core.ingest(f, self.addr[sysid], self.t)
        self.pump(self.t)

    def state(self, sysid, pos):
        self.send(sysid, [self.protos[sysid].encode_state(UavState(self.t, pos, (0, 0, 0)))])

    def pump(self, t):
        for addr, datagram in self.core.poll_due(t):
            s = self.by_addr[addr]
            self.arrivals[s].append((t, len(datagram)))
            self.events[s] += self.protos[s].receive(datagram, t)

    def run_until(self, t_end, dt=0.001):
        while self.t < t_end:
            self.t += dt
            self.pump(self.t)
        for s, p in self.protos.items():
            self.events[s] += p.poll_timeouts(t_end + 10)

    def payloads(self, sysid):
        return [e for e in self.events[sysid] if isinstance(e, ReceivedPayload)]


NO_AIR = {"latency.latency_s": 0.0, "latency.jitter_s": 0.0, "bandwidth.rate_bps": 0}


def test_awgn_noise_after_the_shim_matches_each_receivers_snr():
    sw = Swarm([1, 2, 3], **NO_AIR, **{"snr.kind": "per_receiver",
                                       "snr.per_receiver_db": {"2": 5.0, "3": 15.0}})
    sent = {}
    for i in range(10):
        sent[i] = unit_power_values(2048, seed=i)
        sw.send(1, sw.protos[1].encode_payload(payload_of(sent[i], i)))
    sw.run_until(0.1)
    for rx, snr_db in ((2, 5.0), (3, 15.0)):
        got = sw.payloads(rx)
        assert len(got) == 10 and all(g.complete for g in got)
        errs = np.concatenate([g.values - sent[g.header.image_id] for g in got]).astype(float)
        assert 10 * math.log10(1 / (2 * np.mean(errs ** 2))) == pytest.approx(snr_db, abs=0.25)
    link = next(l for l in sw.core.stats()["links"] if (l["src"], l["dst"]) == (1, 3))
    assert link["images_noised"] == 10 and link["snr_db_mean"] == 15.0


def test_rayleigh_one_fade_per_image_and_receiver():
    sw = Swarm([1, 2], **NO_AIR, **{"channel.kind": "rayleigh", "snr.snr_db": 20.0})
    per_image = []
    for i in range(300):
        v = unit_power_values(1024, seed=i)
        sw.send(1, sw.protos[1].encode_payload(payload_of(v, i % 60000)))
        (g,) = [e for e in sw.events[2][-3:] if isinstance(e, ReceivedPayload)][-1:]
        # equalised noise is n / h: within an image it is one Gaussian, between images the
        # effective SNR is 20 dB + 10 log10 |h|^2 with |h|^2 ~ Exp(1)
        half = [measured_snr_db(ReceivedPayload(1, g.header, g.codes, m, g.values, 0, 0, 0), v)
                for m in (np.arange(1024) < 512, np.arange(1024) >= 512)]
        assert abs(half[0] - half[1]) < 1.5  # same fade on both halves of one image
        per_image.append(measured_snr_db(g, v))
    per_image = np.array(per_image)
    assert np.median(per_image) == pytest.approx(20 + 10 * math.log10(math.log(2)), abs=1.0)
    # P(|h|^2 < 0.1) = 1 - exp(-0.1) = 9.5 %
    assert np.mean(per_image < 10.0) == pytest.approx(0.095, abs=0.05)


def test_path_loss_snr_from_the_state_broadcasts():
    sw = Swarm([1, 2, 3], **NO_AIR, **{"snr.kind": "path_loss", "snr.ref_snr_db": 30.0,
                                       "snr.path_loss_exponent": 2.0, "snr.snr_db": 0.0})
    sw.state(1, (0.0, 0.0, -10.0))
    sw.state(2, (10.0, 0.0, -10.0))   # 10 m: 30 - 20 = 10 dB
    sw.state(3, (0.0, 100.0, -10.0))  # 100 m: -10 dB
    sw.send(1, sw.protos[1].encode_payload(payload_of(unit_power_values(512, 0), 1)))
    snr = {l["dst"]: l["snr_db_last"] for l in sw.core.stats()["links"] if l["src"] == 1}
    assert snr == {2: pytest.approx(10.0), 3: pytest.approx(-10.0)}
    states = [e for e in sw.events[3] if isinstance(e, NeighbourState)]
    assert {e.sysid for e in states} == {1, 2}
    assert [e.state.pos_ned_m for e in states if e.sysid == 2] == [(10.0, 0.0, -10.0)]


def test_bandwidth_cap_and_latency_against_config():
    rate_bps, latency_s = 20000.0, 0.1
    sw = Swarm([1, 2], **{"latency.latency_s": latency_s, "latency.jitter_s": 0.0,
                          "bandwidth.rate_bps": rate_bps, "bandwidth.queue_limit_bytes": 100000})
    sw.run_until(0.5)  # the registration heartbeats have left the air
    sw.arrivals[2].clear()
    frames = [sw.protos[1].encode_state(UavState(i, (1, 2, 3), (1, 1, 1))) for i in range(50)]
    sw.send(1, frames)
    sw.run_until(3.5, dt=0.0005)
    times = np.array([t for t, _ in sw.arrivals[2]]) - 0.5
    size_bits = len(frames[0]) * 8
    assert times[0] == pytest.approx(latency_s + size_bits / rate_bps, abs=0.002)
    assert times[-1] - times[0] == pytest.approx(49 * size_bits / rate_bps, abs=0.003)


def test_queue_overflow_and_loss_are_counted_per_link():
    sw = Swarm([1, 2, 3], **{"bandwidth.rate_bps": 8000.0, "bandwidth.queue_limit_bytes": 400,
                             "loss.kind": "bernoulli", "loss.loss_rate": 0.25})
    # the registration heartbeats have left the air, and 2 and 3 are silent (> 1 s): 1 has the
    # whole queue (with others live it would hold only its fair share)
    sw.run_until(1.5)
    sw.send(1, [sw.protos[1].encode_state(UavState(i, (1, 2, 3), (1, 1, 1))) for i in range(30)])
    sw.run_until(2.0)
    links = {(l["src"], l["dst"]): l for l in sw.core.stats()["links"]}
    l12, l13 = links[(1, 2)], links[(1, 3)]
    assert l12["drops_queue"] == l13["drops_queue"] == 20  # 10 frames of 40 B fill 400 B
    assert l12["packets"] + l12["drops_loss"] == 10
    ep = next(e for e in sw.core.stats()["endpoints"] if e["sysid"] == 1)
    assert ep["dropped"]["queue_full"] == 20


def test_links_are_reproducible_whatever_the_interleaving():
    def run(order):
        sw = Swarm([1, 2, 3], **NO_AIR, **{"loss.kind": "bernoulli", "loss.loss_rate": 0.3,
                                           "seed": 11})
        for s in order:
            for i in range(5):
                sw.send(s, sw.protos[s].encode_payload(payload_of(unit_power_values(600, i), i)))
        sw.run_until(0.01)
        return {s: sorted((g.source_sysid, g.header.image_id, g.codes.tobytes())
                          for g in sw.payloads(s)) for s in (1, 2, 3)}

    assert run([1, 2, 3]) == run([3, 1, 2])


def test_bad_input_is_counted_and_dropped_while_good_traffic_flows():
    sw = Swarm([1, 2], **NO_AIR)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    good_header = sw.protos[1].encode_payload(payload_of(unit_power_values(512, 0), 9))[1]
    corrupt_crc = bytearray(good_header)
    corrupt_crc[20] ^= 0xFF  # inside the MAVLink payload: the frame CRC fails
    hdr = mavlink2.MAVLink(None).parse_buffer(good_header)[0]
    bad_hdr_crc = bytearray(bytes(hdr.data))
    bad_hdr_crc[30] ^= 0x01  # inside our payload header, under a valid MAVLink CRC
    unknown_scheme = bytearray(bytes(hdr.data))
    unknown_scheme[9] = 9  # scheme byte (fragment prefix 8 + offset 1), CRC-32 made valid
    unknown_scheme[80:84] = struct.pack("<I", zlib.crc32(bytes(unknown_scheme[8:80])))
    bad = [
        os.urandom(300), b"", b"\xfd", good_header[:40], bytes(corrupt_crc),
        encapsulated_frame(mav, 0, bytes(bad_hdr_crc)),
        encapsulated_frame(mav, 0, bytes(unknown_scheme)),
        encapsulated_frame(mav, 0, build_data_fragment(9, 0, b"")[:5] + b"\x00" * 248),
    ]
    for b in bad:
        sw.core.ingest(b, sw.addr[1], 0.0)
    sw.core.ingest(os.urandom(100), ("127.0.0.1", 9), 0.0)  # garbage from a stranger
    sw.state(1, (1.0, 2.0, 3.0))
    assert any(isinstance(e, NeighbourState) for e in sw.events[2])
    s = sw.core.stats()
    dropped = next(e for e in s["endpoints"] if e["sysid"] == 1)["dropped"]
    assert dropped["bad_frame"] >= 2 and dropped["truncated_frame"] >= 1
    assert dropped["bad_header_crc"] == 1 and dropped["bad_fragment_crc"] == 1
    assert dropped["unknown_scheme"] == 1
    assert s["garbage_unknown_source"] == 1 and s["ingest_errors"] == 0
    assert len(s["endpoints"]) == 2


# ---- a real shim process over real UDP ------------------------------------------------------

def start_shim(tmp_path, *sets, stats_interval_s=0.5):
    args = [sys.executable, "-m", "comms.radio.shim", "--port", "0", "--seed", "5",
            "--stats-jsonl", str(tmp_path / "stats.jsonl"),
            "--set", f"stats_interval_s={stats_interval_s}"]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.5)
        if r:
            line = proc.stdout.readline()
            if line.startswith("comms-shim listening on"):
                return proc, int(line.rsplit(":", 1)[1])
        if proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"shim did not start: {proc.stderr.read()}")


def stop_shim(proc):
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return proc.returncode


def poll_until(links, pred, timeout_s=10.0):
    events = {l.sysid: [] for l in links}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred(events):
        for l in links:
            events[l.sysid] += l.poll(0.01)
    return events


def test_round_trip_through_a_real_shim_process(tmp_path):
    snr_db = 15.0
    proc, port = start_shim(tmp_path, f"snr.snr_db={snr_db}", "latency.latency_s=0.01")
    try:
        leader, f2, f3 = (RadioLink("127.0.0.1", port, sysid=s) for s in (1, 2, 3))
        with leader, f2, f3:
            poll_until([leader, f2, f3], lambda ev: False, timeout_s=0.3)  # all registered
            # garbage straight at the shim's port first: it must keep serving
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
                for _ in range(20):
                    junk.sendto(os.urandom(200), ("127.0.0.1", port))
            sent = {}
            for i in range(4):
                sent[i] = unit_power_values(1024, seed=100 + i)
                leader.send_payload(payload_of(sent[i], i, bits=12))
                leader.send_state(UavState(0.5 * i, (1.0, 2.0, -10.0), (0.5, 0.0, 0.0)))
                f2.send_state(UavState(0.5 * i, (3.0, 2.0, -10.0), (0.0, 0.5, 0.0)))
                # the leader's real image rate (2/s): faster bursts exceed its fair share of the air
                time.sleep(0.5)

            def done(ev):
                return (all(sum(isinstance(e, ReceivedPayload) for e in ev[s]) == 4 for s in (2, 3))
                        and any(isinstance(e, NeighbourState) and e.state.time_s == 1.5
                                for e in ev[2]))

            ev = poll_until([leader, f2, f3], done)
        assert done(ev), {s: [type(e).__name__ for e in v] for s, v in ev.items()}
        for s in (2, 3):
            got = [e for e in ev[s] if isinstance(e, ReceivedPayload)]
            assert all(g.complete and g.source_sysid == 1 for g in got)
            assert sorted(g.header.image_id for g in got) == [0, 1, 2, 3]
            errs = np.concatenate([g.values - sent[g.header.image_id] for g in got]).astype(float)
            assert 10 * math.log10(1 / (2 * np.mean(errs ** 2))) == pytest.approx(snr_db, abs=0.5)
            assert got[0].header.pose == LeaderPose(0, 0, -10, 0)
        states3 = {e.sysid for e in ev[3] if isinstance(e, NeighbourState)}
        assert states3 == {1, 2}
        leader_states = [e.state for e in ev[2] if isinstance(e, NeighbourState) and e.sysid == 1]
        assert leader_states[0].pos_ned_m == (1.0, 2.0, -10.0)
        assert leader_states[-1].time_s == 1.5
        assert not [e for e in ev[1] if isinstance(e, ReceivedPayload)]  # no echo to the sender
    finally:
        rc = stop_shim(proc)
    assert rc == 0
    records = [json.loads(l) for l in (tmp_path / "stats.jsonl").read_text().splitlines()]
    last = records[-1]
    assert last["garbage_unknown_source"] == 20 and len(last["endpoints"]) == 3
    link = next(l for l in last["links"] if (l["src"], l["dst"]) == (1, 2))
    assert link["images_noised"] == 4 and link["snr_db_mean"] == snr_db


def test_bandwidth_and_latency_over_real_udp(tmp_path):
    rate_bps, latency_s = 16000.0, 0.15
    proc, port = start_shim(tmp_path, f"bandwidth.rate_bps={rate_bps}",
                            f"latency.latency_s={latency_s}", "latency.jitter_s=0",
                            "bandwidth.queue_limit_bytes=100000", stats_interval_s=0)
    try:
        with RadioLink("127.0.0.1", port, sysid=1) as tx, RadioLink("127.0.0.1", port, sysid=2) as rx:
            poll_until([tx, rx], lambda ev: False, timeout_s=1.2)  # heartbeats have drained
            n = 40
            frames = [tx.protocol.encode_state(UavState(i, (1, 2, 3), (1, 1, 1))) for i in range(n)]
            t0 = time.monotonic()
            tx._send_frames(frames)  # one burst, as a payload would be
            arrivals = []
            deadline = t0 + 10
            while len(arrivals) < n and time.monotonic() < deadline:
                arrivals += [time.monotonic() for e in rx.poll(0.005)
                             if isinstance(e, NeighbourState) and e.sysid == 1]
    finally:
        stop_shim(proc)
    assert len(arrivals) == n
    frame_s = len(frames[0]) * 8 / rate_bps
    first_delay = arrivals[0] - t0
    span = arrivals[-1] - arrivals[0]
    # the shim holds every frame for the latency and spaces the burst by the bandwidth cap:
    # causal lower bounds, which a busy machine can only exceed (how far over they land on
    # this machine is a figure: bench/bench_radio.py --only timing)
    assert first_delay >= latency_s + frame_s - 0.005
    assert span >= (n - 1) * frame_s * 0.9


def test_sender_restart_reusing_image_ids_still_gets_through():
    sw = Swarm([1, 2], **NO_AIR)
    v = unit_power_values(512, 0)
    sw.send(1, sw.protos[1].encode_payload(payload_of(v, 0)))
    sw.protos[1] = RadioProtocol(1)  # the leader restarts and counts from image 0 again
    restarted = Payload.from_values(v, image_id=0, capture_time_us=7, pose=LeaderPose(0, 0, -10, 0),
                                    footprint=FOOTPRINT, bits_per_symbol=12, scale=4.0)
    sw.send(1, sw.protos[1].encode_payload(restarted))
    sw.run_until(0.01)
    assert [g.header.capture_time_us for g in sw.payloads(2)] == [0, 7]
    assert all(g.complete for g in sw.payloads(2))


def test_cli_refuses_a_bad_config_with_the_known_keys():
    out = subprocess.run([sys.executable, "-m", "comms.radio.shim", "--set", "lossy.kind=none"],
                         cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "unknown keys ['lossy']; allowed keys are" in out.stderr and "'loss'" in out.stderr


def test_agent_side_survives_garbage_and_mutated_datagrams():
    rx = RadioProtocol(2)
    tx = RadioProtocol(1)
    good = b"".join(tx.encode_payload(payload_of(unit_power_values(1024, 1), 4)))
    good += tx.encode_state(UavState(1.0, (1, 2, 3), (0, 0, 0)))
    rng = np.random.default_rng(7)
    for k in range(1500):
        d = bytearray(good if k % 3 else rng.bytes(int(rng.integers(0, 600))))
        for _ in range(int(rng.integers(0, 4))):
            if d:
                d[int(rng.integers(len(d)))] = int(rng.integers(256))
        d = d[: int(rng.integers(0, len(d) + 1))] if k % 5 == 0 else d
        rx.receive(bytes(d), k * 0.01)
        rx.poll_timeouts(k * 0.01)
    assert rx.stats.bad_frames > 100
    # and it still works afterwards
    fresh = RadioProtocol(1)
    events = rx.receive(b"".join(fresh.encode_payload(payload_of(unit_power_values(512, 2), 999))),
                        20.0)
    assert any(isinstance(e, ReceivedPayload) and e.header.image_id == 999 for e in events)


def test_digital_scheme_crosses_the_same_channel():
    from comms.radio.payload import Scheme

    sw = Swarm([1, 2], **NO_AIR, **{"snr.snr_db": 30.0})
    v = unit_power_values(1024, 3)
    p = Payload.from_values(v, image_id=1, capture_time_us=0, pose=LeaderPose(0, 0, -10, 0),
                            footprint=FOOTPRINT, bits_per_symbol=10, scale=4.0,
                            scheme=Scheme.DIGITAL)
    sw.send(1, sw.protos[1].encode_payload(p))
    (g,) = sw.payloads(2)
    assert g.header.scheme is Scheme.DIGITAL
    assert measured_snr_db(g, v) == pytest.approx(30.0, abs=1.0)
