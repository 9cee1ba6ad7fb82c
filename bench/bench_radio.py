"""Benchmarks of the swarm radio: framing and reassembly throughput, shim forwarding capacity
with 16 agents on loopback (target >= 20 k forwarded messages/s), and the link budget.

Prints figures; asserts nothing. Run from the repository root:

    .venv/bin/python bench/bench_radio.py            # everything (~30 s)
    .venv/bin/python bench/bench_radio.py --only shim --agents 16 --seconds 3
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from comms.radio.framing import encode_payload_frames, fragment_payload  # noqa: E402
from comms.radio.payload import Footprint, LeaderPose, Payload  # noqa: E402
from comms.radio.client import NeighbourState, RadioConfig, RadioLink, RadioProtocol, UavState, link_budget  # noqa: E402
from comms.radio.reassembly import Reassembler  # noqa: E402
from comms.radio.shim_config import load_config  # noqa: E402
from comms.radio.shim_core import ShimCore  # noqa: E402


def _payload(image_id: int, n_real: int = 1024, bits: int = 8) -> Payload:
    values = np.random.default_rng(image_id).standard_normal(n_real) * 0.7
    return Payload.from_values(values, image_id=image_id, capture_time_us=image_id,
                               pose=LeaderPose(0, 0, -10, 0),
                               footprint=Footprint(((1, -1), (1, 1), (-1, 1), (-1, -1))),
                               bits_per_symbol=bits, scale=3.0)


def _rate(fn, min_s: float = 1.0) -> tuple[float, int]:
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= min_s:
            return n / dt, n


def bench_framing() -> None:
    payloads = [_payload(i) for i in range(64)]
    frames_per_image = len(encode_payload_frames(payloads[0], mavlink2.MAVLink(None, 1, 191)))
    mav = mavlink2.MAVLink(None, 1, 191)
    it = iter(range(10**9))
    r_frag, _ = _rate(lambda: fragment_payload(payloads[next(it) % 64]))
    r_frame, _ = _rate(lambda: encode_payload_frames(payloads[next(it) % 64], mav))
    streams = [b"".join(encode_payload_frames(p, mav)) for p in payloads]
    frags = [fragment_payload(p) for p in payloads]
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    state = {"r": Reassembler(), "i": 0}

    def fresh_every_cycle(i):
        if i % 64 == 0:  # a new receiver per cycle, so no id repeats look like late copies
            state["r"] = Reassembler()

    def reassemble_frames():
        i = state["i"] = state["i"] + 1
        fresh_every_cycle(i)
        for m in parser.parse_buffer(streams[i % 64]):
            if m.get_msgId() == mavlink2.MAVLINK_MSG_ID_ENCAPSULATED_DATA:
                state["r"].push(1, bytes(m.data), 0.0)

    def reassemble_fragments():
        i = state["i"] = state["i"] + 1
        fresh_every_cycle(i)
        for f in frags[i % 64]:
            state["r"].push(1, f, 0.0)

    r_rx, _ = _rate(reassemble_frames)
    r_rx_pure, _ = _rate(reassemble_fragments)
    # the last header copy of each image arrives after completion and is counted stale
    assert state["r"].stats.images_complete > 0 and set(state["r"].stats.dropped) <= {"stale"}, \
        "benchmark fed the reassembler something it refused; the figures would be wrong"
    print("== framing (1024 symbols x 8 bit = one default image, "
          f"{frames_per_image} MAVLink frames)")
    print(f"  fragment (bytes only)       {r_frag:9.0f} images/s")
    print(f"  frame (MAVLink 2 packed)    {r_frame:9.0f} images/s  "
          f"{r_frame * frames_per_image:9.0f} frames/s")
    print(f"  parse + reassemble          {r_rx:9.0f} images/s  "
          f"{r_rx * frames_per_image:9.0f} frames/s")
    print(f"  reassemble (fragments)      {r_rx_pure:9.0f} images/s")


def bench_core(n_agents: int = 16) -> None:
    """The shim's pure core without sockets: an upper bound for the process."""
    core = ShimCore(load_config(None, {"latency.latency_s": 0, "latency.jitter_s": 0,
                                       "bandwidth.rate_bps": 0, "stats_interval_s": 0}))
    protos = [RadioProtocol(s + 1) for s in range(n_agents)]
    addrs = [("127.0.0.1", 30000 + s) for s in range(n_agents)]
    for p, a in zip(protos, addrs):
        for f in p.due_frames(0.0, None):
            core.ingest(f, a, 0.0)
    frames = [p.encode_state(UavState(1.0, (1, 2, 3), (1, 1, 1))) for p in protos]
    n_in, t0 = 0, time.perf_counter()
    delivered = 0
    while time.perf_counter() - t0 < 1.5:
        for k in range(n_agents):
            core.ingest(frames[k], addrs[k], 0.0)
        n_in += n_agents
        for _, d in core.poll_due(0.0):
            delivered += _count_frames(d)
    dt = time.perf_counter() - t0
    print(f"== shim core, no sockets, {n_agents} agents: states {n_in / dt:9.0f} ingested/s  "
          f"{delivered / dt:9.0f} forwarded/s")
    # payload images: per receiver de-quantise, AWGN, re-quantise, re-frame (the costly path)
    leader = protos[0]
    # 200 distinct ids: more than the shim remembers (64), so none is taken for a late copy
    images = [b"".join(leader.encode_payload(_payload(i))) for i in range(200)]
    n_img, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 1.5:
        core.ingest(images[n_img % 200], addrs[0], 0.0)
        core.poll_due(0.0)
        n_img += 1
    dt = time.perf_counter() - t0
    print(f"   payload images through the AWGN channel to {n_agents - 1} receivers: "
          f"{n_img / dt:7.0f} images/s")


def _count_frames(d: bytes) -> int:
    i = n = 0
    while i + 3 <= len(d):
        i += 12 + d[i + 1] + (13 if d[i + 2] & 1 else 0)
        n += 1
    return n


def _start_shim(*sets: str) -> tuple[subprocess.Popen, int]:
    args = [sys.executable, "-m", "comms.radio.shim", "--port", "0"]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.Popen(args, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    if not line.startswith("comms-shim listening on"):
        proc.kill()
        raise RuntimeError(f"shim did not start: {line!r}")
    return proc, int(line.rsplit(":", 1)[1])


def bench_shim(n_agents: int = 16, seconds: float = 2.0,
               rates: tuple[int, ...] = (1000, 3000, 8000, 12000)) -> None:
    """Agents send LOCAL_POSITION_NED (one frame per datagram, as agents do) at an offered
    total rate; the shim forwards each to the 15 others. Forwarded = frames received by all
    agents per second; the capacity is the highest rate still delivered (>= 99 %). Frames due
    for the same agent at once share a datagram (max_datagram_bytes), as the shim always does."""
    proc, port = _start_shim("latency.latency_s=0", "latency.jitter_s=0", "bandwidth.rate_bps=0",
                             "stats_interval_s=0", "endpoint_timeout_s=60")
    socks = []
    try:
        for s in range(n_agents):
            sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sk.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            sk.bind(("127.0.0.1", 0))
            sk.connect(("127.0.0.1", port))
            sk.setblocking(False)
            socks.append(sk)
        protos = [RadioProtocol(s + 1, RadioConfig()) for s in range(n_agents)]
        for sk, p in zip(socks, protos):
            for f in p.due_frames(0.0, None):
                sk.send(f)
        time.sleep(0.5)
        _drain(socks)
        frames = [p.encode_state(UavState(1.0, (1, 2, 3), (1, 1, 1))) for p in protos]
        print(f"== shim process, {n_agents} agents on loopback, {seconds:g} s per rate "
              f"(no rate cap, no latency)")
        print(f"  {'offered in/s':>12} {'sent in/s':>10} {'forwarded/s':>12} {'delivered':>10}")
        best = 0.0
        for rate in rates:
            sent = got = 0
            tick_s = 0.002
            t0 = time.perf_counter()
            next_t = t0
            k = 0
            while (now := time.perf_counter()) - t0 < seconds:
                if now >= next_t:
                    due = int((now - t0) * rate) - sent
                    for _ in range(max(due, 0)):
                        socks[k].send(frames[k])
                        k = (k + 1) % n_agents
                        sent += 1
                    next_t += tick_s
                got += _drain(socks, wait_s=max(0.0, min(tick_s, next_t - time.perf_counter())))
            elapsed = time.perf_counter() - t0
            settle = time.perf_counter()
            while time.perf_counter() - settle < 0.5:
                got += _drain(socks, wait_s=0.05)
            expected = sent * (n_agents - 1)
            ratio = got / expected if expected else 0.0
            fwd = got / elapsed
            print(f"  {rate:12d} {sent / elapsed:10.0f} {fwd:12.0f} {100 * ratio:9.1f}%")
            if ratio >= 0.99:
                best = max(best, fwd)
        print(f"  capacity (>= 99 % delivered): {best:.0f} forwarded messages/s "
              f"(target >= 20000)")
    finally:
        for sk in socks:
            sk.close()
        proc.terminate()
        proc.wait(10)


def _drain(socks, wait_s: float = 0.0) -> int:
    n = 0
    r, _, _ = select.select(socks, [], [], wait_s)
    for sk in r:
        while True:
            try:
                n += _count_frames(sk.recv(65535))
            except (BlockingIOError, InterruptedError):
                break
    return n


def bench_budget() -> None:
    print("== link budget (57.6 kbit/s, MAVLink 2 bytes on air, 2 images/s, states 10 Hz, "
          "heartbeats 1 Hz)")
    print("  default: " + link_budget().describe())
    for n in (4, 8, 12, 16):
        b = link_budget(n_uavs=n)
        b5 = link_budget(n_uavs=n, config=RadioConfig(state_rate_hz=5.0))
        print(f"  N={n:2d}: {b.total_bytes_per_s:6.0f} B/s ({100 * b.utilisation:3.0f} %); "
              f"with states at 5 Hz {b5.total_bytes_per_s:6.0f} B/s ({100 * b5.utilisation:3.0f} %)")


def bench_timing(rate_bps: float = 16000.0, latency_s: float = 0.15, n: int = 40) -> None:
    """One burst of ``n`` state frames through a real shim process with a bandwidth cap and a
    fixed latency: the first frame's delay and the burst's spread, against what the settings
    imply (tests/test_shim.py checks the causal lower bounds; the excess over them is load)."""
    proc, port = _start_shim(f"bandwidth.rate_bps={rate_bps}", f"latency.latency_s={latency_s}",
                             "latency.jitter_s=0", "bandwidth.queue_limit_bytes=100000", "stats_interval_s=0")
    try:
        with RadioLink("127.0.0.1", port, sysid=1) as tx, RadioLink("127.0.0.1", port, sysid=2) as rx:
            end = time.monotonic() + 1.2
            while time.monotonic() < end:  # let the registration heartbeats drain
                tx.poll(0.01), rx.poll(0.01)
            frames = [tx.protocol.encode_state(UavState(i, (1, 2, 3), (1, 1, 1))) for i in range(n)]
            t0 = time.monotonic()
            tx._send_frames(frames)
            arrivals: list[float] = []
            while len(arrivals) < n and time.monotonic() < t0 + 10:
                arrivals += [time.monotonic() for e in rx.poll(0.005) if isinstance(e, NeighbourState) and e.sysid == 1]
    finally:
        proc.terminate()
        proc.wait(10)
    frame_s = len(frames[0]) * 8 / rate_bps
    print(f"== shim timing over UDP ({rate_bps:.0f} bit/s, latency {latency_s * 1000:.0f} ms, burst of {n}): "
          f"{len(arrivals)} of {n} arrived")
    if arrivals:
        print(f"  first delay {1000 * (arrivals[0] - t0):6.1f} ms (settings: {1000 * (latency_s + frame_s):6.1f} ms); "
              f"spread {1000 * (arrivals[-1] - arrivals[0]):6.1f} ms (settings: {1000 * (n - 1) * frame_s:6.1f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["framing", "core", "shim", "budget", "timing"])
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rates", type=lambda s: tuple(int(x) for x in s.split(",")),
                    default=(1000, 3000, 8000, 12000),
                    help="offered ingress rates (messages/s, all agents together)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 4 agents, 0.3 s at one rate")
    args = ap.parse_args()
    if args.quick:
        args.agents, args.seconds, args.rates = 4, 0.3, (1000,)
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")
    if args.only in (None, "budget"):
        bench_budget()
    if args.only in (None, "framing"):
        bench_framing()
    if args.only in (None, "core"):
        bench_core(args.agents)
    if args.only in (None, "shim"):
        bench_shim(args.agents, args.seconds, args.rates)
    if args.only in (None, "timing"):
        bench_timing()


if __name__ == "__main__":
    main()
