"""What the agent hears from the rest of the swarm: the leader's payload headers, checked, and
the neighbours' state broadcasts, dead-reckoned from when they were sampled, on our clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .autopilot import MAX_POSITION_M, _finite

__all__ = ["payload_header_ok"]


def payload_header_ok(h) -> bool:
    """The leader pose and footprint a payload carries must be finite and bounded."""
    pose = (h.pose.north_m, h.pose.east_m, h.pose.down_m, h.pose.yaw_rad)
    corners = [c for xy in h.footprint.corners_ne_m for c in xy] if hasattr(h.footprint, "corners_ne_m") else []
    return _finite(*pose, *corners, bound=MAX_POSITION_M) and -MAX_POSITION_M < h.pose.down_m < 0.0



@dataclass
class _Neighbour:
    pos: np.ndarray
    vel: np.ndarray
    t_s: float
    down_m: float = 0.0
    sent_s: float | None = None
    """When the sender sampled this state, on our clock (:class:`_SenderClock`); None: unknown."""

    def pos_at(self, t_s: float, max_age_s: float = 1.0) -> np.ndarray:
        """Dead reckoning from the time the state was sampled. Its age is the time since it
        arrived plus the time it spent on the air: states come at 5-10 Hz through a shared
        57.6 kbit/s radio that the leader's payload keeps busy, and queueing held them there
        0.3-0.4 s in an N = 8 flight (0.35 m of error at 1 m/s, from a receive-time-only
        reckoning that made the swarm compress into contacts)."""
        since = self.t_s if self.sent_s is None else min(self.sent_s, self.t_s)
        return self.pos + self.vel * min(max(t_s - since, 0.0), max_age_s)


class _SenderClock:
    """A neighbour's state stamps (its autopilot's time since boot) mapped onto our clock.

    Companion computers' clocks are not synchronised, so the offset is estimated: the
    smallest (receive time - stamp) seen is the clock offset plus the fastest delivery, and
    every state's time on the air beyond that fastest one is then known. The minimum is
    kept over two windows of ``window_s`` (so a drifting clock is followed) and restarts when
    the stamps go backwards (the sender rebooted)."""

    def __init__(self, window_s: float = 30.0) -> None:
        self.window_s = window_s
        self.last_stamp: float | None = None
        self.cur: float = math.inf
        self.prev: float = math.inf
        self.window_start: float | None = None

    def sent_at(self, stamp_s: float, received_s: float) -> float:
        if self.last_stamp is not None and stamp_s < self.last_stamp - 1.0:
            self.cur = self.prev = math.inf  # a reboot: the old offset means nothing
            self.window_start = None
        self.last_stamp = stamp_s
        if self.window_start is None or received_s - self.window_start > self.window_s:
            self.prev, self.cur, self.window_start = self.cur, math.inf, received_s
        self.cur = min(self.cur, received_s - stamp_s)
        return stamp_s + min(self.cur, self.prev)
