"""Free UDP ports for the simulator's vehicle links (tests and experiments run several at once)."""

from __future__ import annotations

import socket

__all__ = ["free_port_block"]


def free_port_block(n: int) -> int:
    """A base port with n consecutive free UDP ports (best effort, loopback only)."""
    for _ in range(200):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1]
        s.close()
        if base + n >= 65000:
            continue
        socks = []
        try:
            for i in range(n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free port block")
