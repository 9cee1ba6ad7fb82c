"""The shim core's bookkeeping: one :class:`_Endpoint` per agent address, one :class:`_Link` per
(sender, receiver) with its :class:`_LinkStats`, and the :class:`_HeldImage` fragments the core holds.

Plain data, private to :mod:`comms.radio.shim_core` (which owns every change to it).
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.framing import DataFragment
from comms.radio.linkmodel import LatencyModel, LossModel, TxQueue
from comms.radio.payload import PayloadHeader

__all__ = ["Addr", "_LinkStats", "_Endpoint", "_Link", "_HeldImage"]

Addr = tuple[str, int]


@dataclass
class _LinkStats:
    packets: int = 0
    bytes: int = 0
    drops_loss: int = 0
    drops_queue: int = 0
    drops_overload: int = 0
    """Deliveries dropped because the shim's pending-delivery queue was full (ShimConfig caps)."""
    drops_collision: int = 0
    """Space: lost to an overlapping frame from a sender the link's sender could not hear."""
    out_of_range: int = 0
    """Space: frames the receiver was beyond the sender's range for."""
    relayed: int = 0
    """Space: leader payload frames that reached this receiver through a follower's relay."""
    unreached: int = 0
    """Space: leader payload frames that reached this receiver neither directly nor relayed."""
    images_noised: int = 0
    snr_db_sum: float = 0.0
    snr_db_last: float = math.nan
    snr_fallbacks: int = 0
    fade_db_sum: float = 0.0

    def as_dict(self) -> dict:
        n = self.images_noised
        return {"packets": self.packets, "bytes": self.bytes, "drops_loss": self.drops_loss,
                "drops_queue": self.drops_queue, "drops_overload": self.drops_overload,
                "drops_collision": self.drops_collision, "out_of_range": self.out_of_range,
                "relayed": self.relayed, "unreached": self.unreached,
                "images_noised": n,
                "snr_db_mean": self.snr_db_sum / n if n else None,
                "snr_db_last": None if math.isnan(self.snr_db_last) else self.snr_db_last,
                "snr_fallbacks": self.snr_fallbacks,
                "fade_db_mean": self.fade_db_sum / n if n else None}


@dataclass
class _Endpoint:
    addr: Addr
    sysid: int
    last_seen_s: float
    packer: mavlink2.MAVLink
    pos_ned_m: tuple[float, float, float] | None = None
    datagrams: int = 0
    frames: int = 0
    bytes: int = 0
    dropped: Counter = field(default_factory=Counter)
    # image ids already sent on -> their header (None if none came), the last 64
    released: OrderedDict = field(default_factory=OrderedDict)
    queue: TxQueue | None = None
    clock_s: float | None = None
    """This sender's own clock (its states' time stamps, moved forward in bounded steps)."""
    in_air: deque = field(default_factory=deque)
    """(end of transmission, bytes) of its frames still in the shared queue (fair share)."""
    in_air_bytes: int = 0
    # space (ShimConfig.space.range_m > 0): the air at this endpoint's place
    air_busy_until_s: float = -math.inf
    """Until when the air here is taken by frames this endpoint sends or hears (carrier sense)."""
    air_busy_s: float = 0.0
    """Seconds of air time heard or sent here (overlaps counted twice): its local utilisation."""
    rx_start_s: float = -math.inf
    rx_until_s: float = -math.inf
    rx_from: int = 0
    rx_entry: list | None = None
    """The last frame it receives: its interval, sender and pending delivery (for collisions)."""
    relayed: int = 0
    """Leader payload frames this endpoint relayed."""


@dataclass
class _Link:
    src: _Endpoint
    dst: _Endpoint
    loss: LossModel
    latency: LatencyModel
    channel_rng: np.random.Generator
    stats: _LinkStats = field(default_factory=_LinkStats)


@dataclass
class _HeldImage:
    first_s: float
    header: PayloadHeader | None = None
    # index -> (mavlink seq, seqnr, compid, fragment)
    data: dict[int, tuple[int, int, int, DataFragment]] = field(default_factory=dict)
    frame_bytes: dict[int, int] = field(default_factory=dict)
