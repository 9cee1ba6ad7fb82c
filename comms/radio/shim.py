"""The ``comms-shim`` process: :func:`serve`, the UDP socket loop around
:class:`comms.radio.shim_core.ShimCore` (what the air does, and whom the shim trusts), and
:func:`main`, its CLI (``comms-shim`` / ``python -m comms.radio.shim``).

Every agent sends its MAVLink frames to the shim's single UDP port; the shim forwards each
frame to every *other* agent it has heard from. :func:`serve` runs on wall-clock time
(``time.monotonic``: latency and bandwidth are real seconds) or, with ``clock_mode="sim"``,
on the simulation clock the agents' state broadcasts carry. The configuration is
:mod:`comms.radio.shim_config`.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import socket
import sys
import time
from typing import Any, Callable

from comms.radio.linkmodel import config_to_mapping
from comms.radio.shim_config import DEFAULT_PORT, MAX_UDP_BYTES, ShimConfig, load_config
from comms.radio.shim_core import ShimCore
from comms.radio.shim_state import Addr
from comms.radio.signing import KeyError_, load_keyring

__all__ = ["format_stats", "serve", "main"]


def format_stats(stats: dict, elapsed_s: float) -> str:
    """A compact human-readable table of :meth:`ShimCore.stats`."""
    lines = [f"[comms-shim {elapsed_s:8.1f} s] endpoints {len(stats['endpoints'])}  "
             f"air {stats['air_bytes']} B  garbage {stats['garbage_unknown_source']}  "
             f"queued {stats['queued_deliveries']}  utilisation {stats.get('air_utilisation')}"]
    for ep in sorted(stats["endpoints"], key=lambda e: e["sysid"]):
        dropped = " ".join(f"{k}={v}" for k, v in sorted(ep["dropped"].items())) or "-"
        lines.append(f"  sys {ep['sysid']:3d} in: {ep['frames']} frames {ep['bytes']} B  "
                     f"refused: {dropped}")
    for l in sorted(stats["links"], key=lambda l: (l["src"], l["dst"])):
        snr = "-" if l["snr_db_mean"] is None else f"{l['snr_db_mean']:.1f}"
        lines.append(f"  link {l['src']:3d}->{l['dst']:<3d} pkts {l['packets']} bytes "
                     f"{l['bytes']} drop_loss {l['drops_loss']} drop_queue {l['drops_queue']} "
                     f"snr_db {snr}")
    return "\n".join(lines)


# ---- the process -------------------------------------------------------------------------

def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # bare words such as rayleigh


def serve(config: ShimConfig, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
          duration_s: float | None = None, stats_jsonl: str | None = None,
          on_ready: Callable[[Addr], None] | None = None,
          clock: Callable[[], float] = time.monotonic, clock_mode: str = "wall",
          signing_key=None) -> dict:
    """Run the shim on a UDP socket until SIGINT/SIGTERM or ``duration_s``; returns stats.

    ``clock_mode="sim"`` runs latency, the bandwidth cap and hold times on the simulation
    clock carried by the agents' state broadcasts (SITL in lockstep or with a speed-up);
    ``"wall"`` (default, real radios) on ``clock``.
    """
    if clock_mode not in ("wall", "sim"):
        raise ValueError(f"clock_mode must be 'wall' or 'sim', got {clock_mode!r}")
    core = ShimCore(config, signing_key=signing_key)
    if clock_mode == "sim":
        clock = lambda: core.sim_time_s  # noqa: E731  (advances as state broadcasts arrive)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
        sock.setsockopt(socket.SOL_SOCKET, opt, 4 << 20)  # bursts of 16 agents at full rate
    try:
        sock.bind((host, port))
    except (OSError, OverflowError) as e:
        sock.close()
        raise OSError(f"cannot bind {host}:{port} ({getattr(e, 'strerror', None) or e}); choose another --port") from None
    sock.setblocking(False)
    bound = sock.getsockname()
    running = [True]

    def stop(*_: Any) -> None:
        running[0] = False

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop)
    if on_ready:
        on_ready(bound)
    stats_file = open(stats_jsonl, "a") if stats_jsonl else None
    start = clock()
    next_stats = start + config.stats_interval_s if config.stats_interval_s else math.inf
    send_errors = 0

    def utilisation(st: dict, elapsed_s: float) -> float | None:
        """Air bytes sent over what the rate cap could carry in the time (None without a cap)."""
        rate = config.bandwidth.rate_bps
        return round(8.0 * st["air_bytes"] / (rate * elapsed_s), 4) if rate > 0 and elapsed_s > 0 else None

    def report(now: float) -> None:
        snap = core.stats() | {"elapsed_s": now - start, "send_errors": send_errors}
        snap["air_utilisation"] = utilisation(snap, now - start)
        print(format_stats(snap, now - start), file=sys.stderr, flush=True)
        if stats_file:
            stats_file.write(json.dumps(snap) + "\n")
            stats_file.flush()

    try:
        while running[0]:
            now = clock()
            if duration_s is not None and now - start >= duration_s:
                break
            deadline = core.next_deadline_s()
            wait = min(0.2, next_stats - now, math.inf if deadline is None else deadline - now)
            if clock_mode == "sim":
                wait = min(wait, 0.01)  # sim time moves only with arrivals; poll often
            if wait > 0:
                try:
                    select.select([sock], [], [], wait)
                except InterruptedError:
                    continue
            for _ in range(4096):  # drain, but come up for air to deliver what is due
                try:
                    data, addr = sock.recvfrom(MAX_UDP_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    send_errors += 1  # ICMP errors surface here on some systems
                    continue
                core.ingest(data, addr, clock())
            for addr, datagram in core.poll_due(clock()):
                try:
                    sock.sendto(datagram, addr)
                except OSError:
                    send_errors += 1  # a full buffer or a vanished agent: that copy is lost
            if clock() >= next_stats:
                report(clock())
                # from now, not from the missed slot: a clock that jumped must not make this spin
                next_stats = max(next_stats + config.stats_interval_s, clock() + config.stats_interval_s)
    finally:
        final = core.stats() | {"elapsed_s": clock() - start, "send_errors": send_errors}
        final["air_utilisation"] = utilisation(final, final["elapsed_s"])
        if config.stats_interval_s:
            report(clock())
        if stats_file:
            stats_file.close()
        sock.close()
    return final


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="comms-shim",
        description="Swarm radio shim: forwards every agent's MAVLink to every other agent "
                    "through per-link loss, latency, bandwidth and (for payload symbols) "
                    "an AWGN/Rayleigh channel. Ports and formats: comms/RADIO.md.")
    ap.add_argument("--config", help="TOML or JSON file with ShimConfig keys")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT,
                    help=f"UDP port agents send to (default {DEFAULT_PORT}; 0 = any free port)")
    ap.add_argument("--seed", type=int, help="overrides the config's seed")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set snr.snr_db=5 --set channel.kind=rayleigh")
    ap.add_argument("--stats-jsonl", help="append a statistics record per interval to this file")
    ap.add_argument("--duration-s", type=float, help="exit after this many seconds")
    ap.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing key (64 hex digits or 32 bytes, or a keyring of per-vehicle radio keys; "
                         "/dev/fd/N for an inherited pipe): only "
                         "correctly signed, fresh frames go on air")
    ap.add_argument("--n-uavs", type=int, help="the run's swarm size: only system ids 1..N register (config n_uavs)")
    ap.add_argument("--clock", choices=("wall", "sim"), default="wall",
                    help="wall: real time (real radios); sim: the simulation time in the agents' state "
                         "broadcasts (SITL in lockstep or sped up)")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set wants KEY=VALUE, got {item!r}")
        overrides[key.strip()] = _parse_value(value.strip())
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.n_uavs is not None:
        overrides["n_uavs"] = args.n_uavs
    if not 0 <= args.port <= 65535:
        ap.error(f"--port must be in 0..65535, got {args.port}")
    try:
        config = load_config(args.config, overrides)
        key = load_keyring(args.signing_key) if args.signing_key else None
    except KeyError_ as err:
        print(f"comms-shim: error: {err}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as err:
        print(f"comms-shim: bad configuration: {err}", file=sys.stderr)
        return 2

    def ready(addr: Addr) -> None:
        print(f"comms-shim listening on {addr[0]}:{addr[1]}", flush=True)
        print(f"comms-shim signing {('per-vehicle keys' if key.per_vehicle_keys else 'on') if key else 'off'}", flush=True)
        print(f"comms-shim config {json.dumps(config_to_mapping(config))}", flush=True)

    try:
        serve(config, host=args.host, port=args.port, duration_s=args.duration_s,
              stats_jsonl=args.stats_jsonl, on_ready=ready, clock_mode=args.clock, signing_key=key)
    except OSError as err:
        print(f"comms-shim: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
