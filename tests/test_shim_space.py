"""The shim's air with space in it (space.range_m > 0): heard only in range, air taken only there
(spatial reuse), hidden senders collide, the leader's payload relayed to followers out of its range."""

import math

import numpy as np

from comms.radio.client import NeighbourState, RadioProtocol, UavState
from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.reassembly import ReceivedPayload
from comms.radio.shim_config import load_config
from comms.radio.shim_core import ShimCore

QUIET = {"latency.latency_s": 0.0, "latency.jitter_s": 0.0, "channel.kind": "none"}


class Line:
    """UAVs at given north positions (m), 10 m up, around one ShimCore on a fake clock."""

    def __init__(self, north_m, **overrides):
        self.core = ShimCore(load_config(None, QUIET | overrides))
        self.n = len(north_m)
        self.protos = [RadioProtocol(i + 1) for i in range(self.n)]
        self.addr = [("127.0.0.1", 41000 + i) for i in range(self.n)]
        self.pos = [(float(x), 0.0, -10.0) for x in north_m]
        self.got = [[] for _ in range(self.n)]
        for i in range(self.n):
            self.state(i, 0.0)
        self.drain(0.5)
        self.got = [[] for _ in range(self.n)]

    def state(self, i, t):
        self.core.ingest(self.protos[i].encode_state(UavState(t, self.pos[i], (0, 0, 0))), self.addr[i], t)

    def drain(self, t):
        for a, d in self.core.poll_due(t):
            i = self.addr.index(a)
            self.got[i] += self.protos[i].receive(d, t)

    def heard_from(self, i):
        return sorted({e.sysid - 1 for e in self.got[i] if isinstance(e, NeighbourState)})


def test_a_frame_is_heard_only_within_range():
    line = Line([0.0, 2.0, 6.0], **{"space.range_m": 3.0})
    for i in range(3):
        line.state(i, 1.0)
    line.drain(2.0)
    assert line.heard_from(0) == [1] and line.heard_from(1) == [0] and line.heard_from(2) == []
    links = {(l["src"], l["dst"]): l for l in line.core.stats()["links"]}
    assert links[(1, 3)]["out_of_range"] >= 1 and links[(1, 3)]["packets"] == 0


def test_far_apart_senders_reuse_the_air():
    def burst_end(range_m):
        line = Line([0.0, 1.0, 100.0, 101.0], **{"space.range_m": range_m, "bandwidth.rate_bps": 8000,
                                                 "bandwidth.queue_limit_bytes": 1 << 20})
        t0 = 1.0
        for k in range(10):  # 10 states from UAV 0 and 10 from UAV 2 at once
            line.state(0, t0 + 1e-6 * k)
            line.state(2, t0 + 1e-6 * k)
        return line.core._endpoints[line.addr[0]].air_busy_until_s - t0
    one_air, reuse = burst_end(1e4), burst_end(10.0)
    frame_s = len(RadioProtocol(1).encode_state(UavState(1.0, (0.0, 0.0, -10.0), (0, 0, 0)))) * 8 / 8000
    assert math.isclose(reuse, 10 * frame_s, rel_tol=0.05)  # each pair alone on its air
    assert math.isclose(one_air, 20 * frame_s, rel_tol=0.05)  # in range of each other: they take turns


def test_hidden_senders_collide_at_the_receiver_between_them():
    line = Line([0.0, 4.0, 8.0], **{"space.range_m": 5.0, "bandwidth.rate_bps": 8000})
    line.state(0, 1.0)
    line.state(2, 1.0)  # 0 and 2 cannot hear each other: both send at once, 1 hears garbage
    line.drain(2.0)
    assert line.heard_from(1) == []
    links = {(l["src"], l["dst"]): l for l in line.core.stats()["links"]}
    assert links[(1, 2)]["drops_collision"] == 1 and links[(3, 2)]["drops_collision"] == 1
    assert line.core.stats()["queued_deliveries"] == 0


def _image(image_id):
    values = np.random.default_rng(image_id).standard_normal(1024) * math.sqrt(0.5)
    return Payload.from_values(values, image_id=image_id, capture_time_us=image_id * 500_000,
                               pose=LeaderPose(0, 0, -10, 0), footprint=Footprint(((1, -1), (1, 1), (-1, 1), (-1, -1))),
                               bits_per_symbol=8, scale=3.0)


def test_followers_relay_the_leaders_payload_beyond_its_range():
    for hops, reached in ((0, [1]), (3, [1, 2, 3])):
        line = Line([0.0, 2.5, 5.0, 7.5], **{"space.range_m": 3.0, "space.relay_hops": hops,
                                             "bandwidth.rate_bps": 250_000})
        for f in line.protos[0].encode_payload(_image(1)):
            line.core.ingest(f, line.addr[0], 1.0)
        line.drain(1.5)
        for i in range(4):
            line.got[i] += line.protos[i].poll_timeouts(10.0)
        whole = [i for i in range(1, 4) if any(isinstance(e, ReceivedPayload) and e.complete for e in line.got[i])]
        assert whole == reached, (hops, whole)
        relayed = sum(e["relayed"] for e in line.core.stats()["endpoints"])
        assert (relayed > 0) == (hops > 0)


def test_everyone_in_range_delivers_what_one_air_delivers():
    counts = []
    for over in ({}, {"space.range_m": 1e4}):
        line = Line([0.0, 1.0, 2.0, 3.0], **over)
        for k in range(20):
            for i in range(4):
                line.state(i, 1.0 + 0.01 * k)
            line.drain(1.0 + 0.01 * k)
        line.drain(5.0)
        counts.append([len(g) for g in line.got])
    assert counts[0] == counts[1]
