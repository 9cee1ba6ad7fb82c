"""The radio with space in it: the leader's payload delivery within 1 s, state delivery and air
utilisation for N UAVs in formation, through ShimCore in process (no sockets), on a simulated clock.

N UAVs sit on the formation template (autonomy.policy.formation_geometry.template_ne_m, 1.2 m
spacing, 10 m up); the leader (UAV 0) sends one codec image (1024 symbols at 8 bits, as
comms.radio.client.link_budget) at 2 Hz, everyone a state at the profile's adaptive rate
(comms.radio.profiles.profile_state_rate) with a random phase and a heartbeat at 1 Hz. For each
follower and image: reached = the whole image reassembled within 1 s of its sending.

    .venv/bin/python bench/bench_radio_space.py                 # N = 16, 32, 64, auto profile
    .venv/bin/python bench/bench_radio_space.py --n 64 --profile espnow --range 3 --relay 0 3
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from autonomy.policy.formation_geometry import template_ne_m
from comms.radio.client import RadioConfig, RadioProtocol, UavState
from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.profiles import choose_profile, get_profile, profile_state_rate, shim_overrides
from comms.radio.reassembly import ReceivedPayload
from comms.radio.shim_config import load_config
from comms.radio.shim_core import ShimCore

SPACING_M = 1.2
ALTITUDE_M = 10.0
IMAGE_RATE_HZ = 2.0


def run(n: int, profile_name: str, range_m: float | None, relay_hops: int, seconds: float, seed: int = 0,
        dt_s: float = 0.002) -> dict:
    profile = get_profile(profile_name)
    rate_hz, budget = profile_state_rate(profile, n, image_rate_hz=IMAGE_RATE_HZ)
    over = shim_overrides(profile) | {"seed": seed, "n_uavs": n, "space.relay_hops": relay_hops,
                                      "stats_interval_s": 0}
    if range_m is not None:
        over["space.range_m"] = range_m
    core = ShimCore(load_config(None, over))
    rng = np.random.default_rng(seed)
    ne = template_ne_m(n, SPACING_M)
    pos = [(float(ne[i, 0]), float(ne[i, 1]), -ALTITUDE_M) for i in range(n)]
    protos = [RadioProtocol(i + 1, RadioConfig(state_rate_hz=rate_hz, n_uavs=n)) for i in range(n)]
    addr = [("127.0.0.1", 40000 + i) for i in range(n)]
    by_addr = {a: i for i, a in enumerate(addr)}
    next_state = rng.uniform(0, 1 / rate_hz, n)
    next_hb = rng.uniform(0, 1.0, n)
    next_image, image_id, sent_at = 0.25, 0, {}
    reached: dict[tuple[int, int], float] = {}
    states_rx = np.zeros(n)
    t, steps = 0.0, int(seconds / dt_s)
    values = np.random.default_rng(1).standard_normal(1024) * math.sqrt(0.5)
    for i in range(n):  # everyone heard once (registration), positions known
        core.ingest(protos[i].encode_heartbeat(), addr[i], 0.0)
        core.ingest(protos[i].encode_state(UavState(0.0, pos[i], (0.0, 0.0, 0.0))), addr[i], 0.0)
    wall0 = time.perf_counter()
    for _ in range(steps):
        t += dt_s
        for i in np.nonzero(next_state <= t)[0]:
            core.ingest(protos[i].encode_state(UavState(t, pos[i], (0.0, 0.0, 0.0))), addr[i], t)
            next_state[i] += 1 / rate_hz
        for i in np.nonzero(next_hb <= t)[0]:
            core.ingest(protos[i].encode_heartbeat(), addr[i], t)
            next_hb[i] += 1.0
        if t >= next_image and t < seconds - 1.0:  # the last second only drains
            image_id += 1
            p = Payload.from_values(values, image_id=image_id, capture_time_us=int(t * 1e6),
                                    pose=LeaderPose(0, 0, -ALTITUDE_M, 0),
                                    footprint=Footprint(((5, -5), (5, 5), (-5, 5), (-5, -5))),
                                    bits_per_symbol=8, scale=3.0)
            for f in protos[0].encode_payload(p):
                core.ingest(f, addr[0], t)
            sent_at[image_id] = t
            next_image += 1 / IMAGE_RATE_HZ
        for a, datagram in core.poll_due(t):
            i = by_addr[a]
            for ev in protos[i].receive(datagram, t):
                if isinstance(ev, ReceivedPayload) and ev.complete:
                    reached.setdefault((i, ev.header.image_id), t)
                elif not isinstance(ev, ReceivedPayload):
                    states_rx[i] += getattr(ev, "sysid", None) is not None
    wall = time.perf_counter() - wall0
    st = core.stats()
    pairs = [(i, k) for i in range(1, n) for k in sent_at]
    ok = sum(1 for i, k in pairs if (i, k) in reached and reached[(i, k)] - sent_at[k] <= 1.0)
    late = [reached[(i, k)] - sent_at[k] for i, k in pairs if (i, k) in reached]
    busy = np.array([e["air_busy_s"] for e in st["endpoints"]]) / seconds
    state_links = [l["delivery"] for l in st["links"] if l["src"] != 1 and l["delivery"] is not None]
    leader_links = [l["delivery"] for l in st["links"] if l["src"] == 1 and l["delivery"] is not None]
    space = range_m if range_m is not None else profile.range_m
    tried = [(l["packets"], l["packets"] + l["drops_loss"] + l["drops_collision"] + l["drops_queue"]
              + l["drops_overload"]) for l in st["links"] if l["src"] != 1]
    in_range = sum(a for a, _ in tried) / max(sum(b for _, b in tried), 1)
    return {
        "n": n, "profile": profile.name, "range_m": space, "relay_hops": relay_hops, "state_rate_hz": rate_hz,
        "budget_utilisation": budget.utilisation, "images": len(sent_at),
        "payload_within_1s": ok / max(len(pairs), 1),
        "payload_latency_p95_s": float(np.percentile(late, 95)) if late else None,
        "air_utilisation_global": 8.0 * st["air_bytes"] / (load_config(None, over).bandwidth.rate_bps * seconds),
        "local_utilisation_mean": float(busy.mean()) if space else None,
        "local_utilisation_max": float(busy.max()) if space else None,
        "state_link_delivery_mean": float(np.mean(state_links)) if state_links else None,
        "state_delivery_in_range": in_range,
        "leader_link_delivery_mean": float(np.mean(leader_links)) if leader_links else None,
        "relayed_frames": sum(e["relayed"] for e in st["endpoints"]),
        "collisions": sum(l["drops_collision"] for l in st["links"]),
        "overload_drops": sum(st["dropped_overload"].values()),
        "peak_queued": st["queued_deliveries"], "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--profile", default="", help="sik, espnow, wifi-mesh; empty: choose_profile(N)")
    ap.add_argument("--range", type=float, nargs="+", default=[-1.0],
                    help="space.range_m values (m); -1 = the profile's own range, 0 = unlimited")
    ap.add_argument("--relay", type=int, nargs="+", default=[0, 3], help="space.relay_hops values")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="N = 16, 2 s, relay 3 only (the bench smoke test)")
    args = ap.parse_args()
    if args.quick:
        args.n, args.seconds, args.relay = [16], 2.0, [3]
    print("N   profile    range_m relay  state_Hz budget%  payload<=1s  p95_s  air%glob  local%mean/max  "
          "state_deliv(in range)  leader_deliv  relayed  collis  overload  wall_s")
    for n in args.n:
        name = args.profile or choose_profile(n)[0].name
        for r in args.range:
            for h in args.relay:
                x = run(n, name, None if r < 0 else r, h, args.seconds, args.seed)
                loc = (f"{100 * x['local_utilisation_mean']:5.1f}/{100 * x['local_utilisation_max']:5.1f}"
                       if x["local_utilisation_mean"] is not None else "     -     ")
                p95 = f"{x['payload_latency_p95_s']:.3f}" if x["payload_latency_p95_s"] is not None else "  -  "
                print(f"{n:<3d} {x['profile']:<10s} {x['range_m']:7.1f} {h:5d} {x['state_rate_hz']:8.0f} "
                      f"{100 * x['budget_utilisation']:7.0f}  {100 * x['payload_within_1s']:10.1f}%  {p95}  "
                      f"{100 * x['air_utilisation_global']:8.1f}  {loc}     "
                      f"{x['state_link_delivery_mean']:.3f} ({x['state_delivery_in_range']:.3f})        "
                      f"{x['leader_link_delivery_mean']:.3f}    "
                      f"{x['relayed_frames']:6d}  {x['collisions']:6d}  {x['overload_drops']:8d}  "
                      f"{x['wall_s']:6.1f}", flush=True)


if __name__ == "__main__":
    main()
