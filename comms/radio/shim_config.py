"""The shim's configuration: :class:`ShimConfig` and :func:`load_config` (TOML/JSON plus
dotted overrides), with the shim's default port and the largest UDP datagram.

The link-model sub-tables (``[channel]``, ``[snr]``, ...) are :mod:`comms.radio.linkmodel`'s.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from comms.radio.linkmodel import (BandwidthConfig, ChannelConfig, LatencyConfig, LossConfig, SnrConfig,
                                   SpaceConfig, config_from_mapping)

__all__ = ["DEFAULT_PORT", "MAX_UDP_BYTES", "ShimConfig", "load_config"]

DEFAULT_PORT = 14600
MAX_UDP_BYTES = 65507


@dataclass(frozen=True)
class ShimConfig:
    """One shim run. Sub-tables ``[channel]``, ``[snr]``, ``[loss]``, ``[latency]``,
    ``[bandwidth]``, ``[space]`` in the config file; see :mod:`comms.radio.linkmodel` for their keys."""

    seed: int = 0
    image_hold_s: float = 0.25
    """How long the shim waits for the rest of an image's fragments before sending on what
    it has; senders emit an image as one burst, so this only matters if frames go missing
    on their way *into* the shim."""
    endpoint_timeout_s: float = 10.0
    """An agent silent this long is forgotten (agents send a heartbeat at 1 Hz)."""
    max_datagram_bytes: int = 1472
    """Frames due for the same agent at once share a datagram up to this size (Ethernet
    MTU payload), which saves system calls without changing what arrives."""
    stats_interval_s: float = 5.0
    """Period of the statistics printout and JSONL record; 0 turns both off."""
    n_uavs: int = 0
    """The run's swarm size: only system ids 1..n_uavs register. 0 = any id 1..250 (unknown size)."""
    leader_sysid: int = 1
    """The only system id whose payload traffic (handshake, ENCAPSULATED_DATA) goes on air."""
    max_endpoints: int = 64
    """Endpoints at most; newcomers beyond are refused until a silent one times out."""
    max_pending_frames: int = 65536
    """Deliveries (frame copies, one per receiver) the shim holds for latency at most; beyond,
    overload evicts the stalest state first (``stale_state_overload``), then other non-payload
    frames, and drops a payload frame only when nothing else is left. 64 endpoints at 64 kbit/s
    with 0.1 s latency need ~10 000."""
    max_pending_bytes: int = 8 << 20
    """Bytes of pending deliveries at most (same eviction order); 8 MiB."""
    max_clock_step_s: float = 1.0
    """Largest step one state broadcast may move its sender's clock (sim clock mode)."""
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    snr: SnrConfig = field(default_factory=SnrConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    bandwidth: BandwidthConfig = field(default_factory=BandwidthConfig)
    space: SpaceConfig = field(default_factory=SpaceConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (self.image_hold_s > 0 and self.endpoint_timeout_s > 0):
            raise ValueError("image_hold_s and endpoint_timeout_s must be > 0 (seconds)")
        if not 300 <= self.max_datagram_bytes <= MAX_UDP_BYTES:
            raise ValueError(f"max_datagram_bytes must be in 300..{MAX_UDP_BYTES}")
        if self.stats_interval_s < 0:
            raise ValueError("stats_interval_s must be >= 0 (0 = off)")
        if not (0 <= self.n_uavs <= 250 and 1 <= self.leader_sysid <= 250):
            raise ValueError("n_uavs must be in 0..250 and leader_sysid in 1..250")
        if not 2 <= self.max_endpoints <= 4096:
            raise ValueError("max_endpoints must be in 2..4096")
        if not (isinstance(self.max_pending_frames, int) and self.max_pending_frames >= 64
                and isinstance(self.max_pending_bytes, int) and self.max_pending_bytes >= 1 << 14):
            raise ValueError("max_pending_frames must be an integer >= 64 and max_pending_bytes >= 16384")
        if not self.max_clock_step_s > 0:
            raise ValueError("max_clock_step_s must be > 0")


def load_config(path: str | os.PathLike | None = None,
                overrides: Mapping[str, Any] | None = None) -> ShimConfig:
    """A :class:`ShimConfig` from a TOML or JSON file plus dotted overrides
    (``{"snr.snr_db": 5}``); unknown keys fail with the list of known ones."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        text = p.read_text()
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import tomllib

            data = tomllib.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"shim config {path}: expected a table of keys at the top level")
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"shim config override {dotted}: {part} is not a table")
        node[leaf] = value
    return config_from_mapping(ShimConfig, data, "shim")
