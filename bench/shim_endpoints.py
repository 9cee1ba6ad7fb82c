"""The shim with hundreds of would-be endpoints: its memory and whether genuine traffic flows.

A genuine leader and follower register first; then ``--endpoints`` sockets each send a
heartbeat and 2 states/s under system ids 3.. (unsigned, the worst case: with signing none
of them registers). Prints the shim's RSS, how many endpoints it holds, and the share of the
leader's states the follower received.

    .venv/bin/python bench/shim_endpoints.py --endpoints 300                 # default cap (64)
    .venv/bin/python bench/shim_endpoints.py --endpoints 300 --max-endpoints 300
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from comms.radio.client import NeighbourState, RadioLink, RadioProtocol, UavState  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench/shim_endpoints.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--endpoints", type=int, default=300)
    ap.add_argument("--max-endpoints", type=int, default=0, help="shim cap (0: its default)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds")
    a = ap.parse_args(argv)
    if not (1 <= a.endpoints <= 2000 and a.duration > 0):
        ap.error("need 1 <= --endpoints <= 2000 and --duration > 0")
    cmd = [sys.executable, "-m", "comms.radio.shim", "--port", "0", "--set", "stats_interval_s=10000"]  # one report, at exit
    if a.max_endpoints:
        cmd += ["--set", f"max_endpoints={a.max_endpoints}"]
    shim = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    port = int(shim.stdout.readline().strip().rsplit(":", 1)[-1])
    time.sleep(0.5)
    rss0 = rss_mb(shim.pid)
    leader, follower = RadioLink("127.0.0.1", port, sysid=1), RadioLink("127.0.0.1", port, sysid=2)
    crowd = []
    for k in range(a.endpoints):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        crowd.append((s, RadioProtocol(3 + k % 248)))
    t0 = time.monotonic()
    sent = 0
    got: set = set()
    next_state = next_crowd = t0
    peak = rss0
    try:
        while time.monotonic() - t0 < a.duration:
            now = time.monotonic()
            if now >= next_state:
                leader.send_state(UavState(round(now - t0, 3), (0.0, 0.0, -5.0), (0.0, 0.0, 0.0)))
                sent += 1
                next_state += 0.1
            if now >= next_crowd:
                for s, p in crowd:
                    try:
                        s.sendto(p.encode_heartbeat() + p.encode_state(UavState(now - t0, (1, 1, -5), (0, 0, 0))),
                                 ("127.0.0.1", port))
                        while True:
                            s.recv(65535)
                    except OSError:
                        pass
                next_crowd += 0.5
                peak = max(peak, rss_mb(shim.pid))
            leader.poll(0.0)
            got |= {e.state.time_s for e in follower.poll(0.005) if isinstance(e, NeighbourState) and e.sysid == 1}
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            got |= {e.state.time_s for e in follower.poll(0.05) if isinstance(e, NeighbourState) and e.sysid == 1}
        alive = shim.poll() is None
    finally:
        for s, _ in crowd:
            s.close()
        leader.close()
        follower.close()
        shim.terminate()
        try:
            out = shim.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            shim.kill()
            out = shim.communicate()[0]
    held = [ln.strip() for ln in out.splitlines() if "] endpoints" in ln]
    print(f"shim: {a.endpoints} would-be endpoints (cap {a.max_endpoints or 'default 64'}), alive {alive}, "
          f"RSS {rss0:.1f} MB at start, peak {peak:.1f} MB; leader states at the follower {len(got)}/{sent} "
          f"({100 * len(got) / max(sent, 1):.1f} %); last stats line: {held[-1] if held else '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
