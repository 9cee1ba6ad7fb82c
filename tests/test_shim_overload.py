"""The shim's pending deliveries stay bounded under overload: 300 would-be endpoints and a flood of
states against a long latency; the stalest states go first (counted), the leader's payload
survives whole."""

import math

import numpy as np

from comms.radio.client import RadioProtocol, UavState
from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.reassembly import ReceivedPayload
from comms.radio.shim_config import load_config
from comms.radio.shim_core import ShimCore

FOOTPRINT = Footprint(((10, -5), (10, 5), (0, 5), (0, -5)))


def _payload(image_id: int) -> Payload:
    values = np.random.default_rng(image_id).standard_normal(1024) * math.sqrt(0.5)
    return Payload.from_values(values, image_id=image_id, capture_time_us=image_id * 500_000,
                               pose=LeaderPose(0, 0, -10, 0), footprint=FOOTPRINT,
                               bits_per_symbol=8, scale=3.0)


def _addr(sysid: int) -> tuple[str, int]:
    return ("127.0.0.1", 30000 + sysid)


def test_pending_deliveries_stay_bounded_and_the_payload_survives():
    cap_frames, cap_bytes = 4096, 1 << 17
    core = ShimCore(load_config(None, {
        "bandwidth.rate_bps": 0,  # no air cap: only the pending-delivery caps hold it back
        "latency.latency_s": 5.0, "latency.jitter_s": 0.0,  # everything waits in the shim
        "channel.kind": "none", "max_pending_frames": cap_frames, "max_pending_bytes": cap_bytes}))
    # 300 would-be endpoints (addresses; system ids 1..250, then 1..50 again): 64 register
    protos = {a: RadioProtocol((a - 1) % 250 + 1) for a in range(1, 301)}
    t = 0.0
    for s, p in protos.items():
        core.ingest(p.encode_heartbeat(), _addr(s), t)
    st = core.stats()
    assert len(st["endpoints"]) == 64
    assert st["garbage_reasons"]["endpoints_full"] == 250 - 64
    assert st["garbage_reasons"]["sysid_taken"] == 50
    peak_frames = peak_bytes = 0
    for k in range(20):  # 20 rounds of states from everyone (and strangers): 64 x 63 x 20 copies
        t += 0.01
        for s, p in protos.items():
            core.ingest(p.encode_state(UavState(t, (s, 0.0, -10.0), (0.0, 0.0, 0.0))), _addr(s), t)
        st = core.stats()
        peak_frames, peak_bytes = max(peak_frames, st["queued_deliveries"]), max(peak_bytes, st["pending_bytes"])
        core.poll_due(t)
    assert peak_frames <= cap_frames and peak_bytes <= cap_bytes
    assert len(core._heap) <= 2 * cap_frames + 4096 + 64 * 63  # evicted entries are compacted away
    states_dropped = core.stats()["dropped_overload"]["stale_state_overload"]
    assert states_dropped > 64 * 63 * 20 - cap_frames - 64 * 63  # all but the newest (and the heartbeats)
    # the leader's image, queued last, on a full queue: older states make room for it
    t += 0.01
    frames = protos[1].encode_payload(_payload(7))
    for f in frames:
        core.ingest(f, _addr(1), t)
    st = core.stats()
    assert st["queued_deliveries"] <= cap_frames and st["pending_bytes"] <= cap_bytes
    assert "payload_overload" not in st["dropped_overload"]
    # the stalest states went first: every surviving state is newer than every evicted one
    live = [e for e in core._heap if e[3] is not None and e[4] == 0]
    assert live and min(e[0] for e in live) > 5.0 + 0.01 * 10
    # deliver everything: every registered follower gets the whole image
    got = {s: [] for s in range(1, 65)}
    for addr, datagram in core.poll_due(t + 6.0):
        s = addr[1] - 30000
        got[s] += [e for e in protos[s].receive(datagram, t + 6.0) if isinstance(e, ReceivedPayload)]
    for s in list(got)[1:]:
        got[s] += [e for e in protos[s].poll_timeouts(t + 20.0) if isinstance(e, ReceivedPayload)]
    del got[1]  # the leader hears states only
    assert all(len(v) == 1 and v[0].complete for v in got.values()), {s: len(v) for s, v in got.items()}
    assert core.stats()["queued_deliveries"] == 0 and core.stats()["pending_bytes"] == 0
    per_link = [l["drops_overload"] for l in core.stats()["links"]]
    assert sum(per_link) == sum(core.stats()["dropped_overload"].values())


def test_payload_is_dropped_only_when_nothing_else_is_left():
    core = ShimCore(load_config(None, {
        "bandwidth.rate_bps": 0, "latency.latency_s": 5.0, "latency.jitter_s": 0.0,
        "channel.kind": "none", "max_pending_frames": 64, "max_pending_bytes": 1 << 14}))
    leader, follower = RadioProtocol(1), RadioProtocol(2)
    core.ingest(follower.encode_heartbeat(), _addr(2), 0.0)
    core.ingest(leader.encode_heartbeat(), _addr(1), 0.0)
    for image_id in range(1, 30):  # ~10 frames an image, to one receiver: the cap (64) is hit
        for f in leader.encode_payload(_payload(image_id)):
            core.ingest(f, _addr(1), 0.01 * image_id)
    st = core.stats()
    assert st["queued_deliveries"] <= 64
    assert st["dropped_overload"]["payload_overload"] > 0  # newest payload dropped, not older ones
    kept = sorted(e[1] for e in core._heap if e[3] is not None)
    assert kept == sorted(kept) and len(kept) == st["queued_deliveries"]
