"""Link impairment models of the swarm radio: SNR per link, packet loss, latency, bandwidth.

Owns the configs (frozen dataclasses, loaded from plain mappings with unknown keys refused)
and the small stateful models the shim keeps per link or per transmitter:

- :class:`SnrConfig`: the SNR of a link, fixed, per receiver, or log-distance path loss.
- :class:`LossModel`: independent (Bernoulli) or bursty (two-state Gilbert-Elliott) loss.
- :class:`LatencyModel`: fixed latency plus uniform jitter, optionally order preserving.
- :class:`TxQueue`: a bit-rate cap with a byte-limited FIFO (tail drop), as a telemetry
  radio's serial link and buffer behave.

Pure: every model takes ``now_s`` and a seeded ``np.random.Generator`` from its caller; the
shim gives each link its own generator so that a link's draws do not depend on how traffic
of other links interleaves with it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..dataclass_config import dataclass_from_mapping

__all__ = [
    "ChannelConfig",
    "SnrConfig",
    "LossConfig",
    "LatencyConfig",
    "BandwidthConfig",
    "SpaceConfig",
    "LossModel",
    "LatencyModel",
    "TxQueue",
    "path_loss_snr_db",
    "config_from_mapping",
    "config_to_mapping",
]

CHANNEL_KINDS = ("awgn", "rayleigh", "none")
SNR_KINDS = ("fixed", "per_receiver", "path_loss")
LOSS_KINDS = ("none", "bernoulli", "gilbert_elliott")
MEDIA = ("shared", "per_sender")


def _one_of(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} = {value!r} is not known; choose one of {allowed}")


@dataclass(frozen=True)
class ChannelConfig:
    """The physical layer applied to payload symbols on each link."""

    kind: str = "awgn"
    """'awgn', 'rayleigh' (one fade per image and receiver) or 'none' (symbols untouched)."""
    csi: bool = True
    """Receiver knows the fade and equalises (Rayleigh only)."""

    def __post_init__(self) -> None:
        _one_of("channel.kind", self.kind, CHANNEL_KINDS)


@dataclass(frozen=True)
class SnrConfig:
    """Es/N0 of each link in dB."""

    kind: str = "fixed"
    """'fixed' (snr_db everywhere), 'per_receiver' (per_receiver_db, else snr_db) or
    'path_loss' (log-distance from the UAV positions in the state broadcasts)."""
    snr_db: float = 10.0
    """Fixed SNR, and the fallback for receivers not listed or positions not yet known;
    10 dB sits mid-range of the SNR grids such codecs are trained and evaluated on."""
    per_receiver_db: Mapping[int, float] = field(default_factory=dict)
    """Receiver system id -> SNR in dB (keys may be strings in TOML/JSON)."""
    ref_snr_db: float = 25.0
    """Path loss: SNR at ref_distance_m."""
    ref_distance_m: float = 1.0
    path_loss_exponent: float = 2.0
    """2 is free space; 2.7-3.5 for cluttered low-altitude links."""
    min_distance_m: float = 0.1
    """Distances below this are clamped, so co-located UAVs do not get infinite SNR."""

    def __post_init__(self) -> None:
        _one_of("snr.kind", self.kind, SNR_KINDS)
        try:
            table = {int(k): float(v) for k, v in dict(self.per_receiver_db).items()}
        except (TypeError, ValueError):
            raise ValueError("snr.per_receiver_db maps receiver system ids (1..255) to dB, "
                             f"got {self.per_receiver_db!r}") from None
        if not all(1 <= k <= 255 and math.isfinite(v) for k, v in table.items()):
            raise ValueError(f"snr.per_receiver_db needs ids 1..255 and finite dB, got {table}")
        object.__setattr__(self, "per_receiver_db", table)
        for name in ("snr_db", "ref_snr_db"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"snr.{name} must be finite")
        if not (self.ref_distance_m > 0 and self.min_distance_m > 0 and self.path_loss_exponent >= 0):
            raise ValueError("snr: ref_distance_m and min_distance_m must be > 0 and "
                             "path_loss_exponent >= 0")

    def link_snr_db(self, *, receiver_sysid: int, distance_m: float | None) -> tuple[float, bool]:
        """SNR for one link, and whether it came from the model (False = fell back)."""
        if self.kind == "fixed":
            return self.snr_db, True
        if self.kind == "per_receiver":
            if receiver_sysid in self.per_receiver_db:
                return self.per_receiver_db[receiver_sysid], True
            return self.snr_db, False
        if distance_m is None:
            return self.snr_db, False
        return path_loss_snr_db(distance_m, ref_snr_db=self.ref_snr_db,
                                ref_distance_m=self.ref_distance_m,
                                exponent=self.path_loss_exponent,
                                min_distance_m=self.min_distance_m), True


def path_loss_snr_db(distance_m: float, *, ref_snr_db: float, ref_distance_m: float,
                     exponent: float, min_distance_m: float) -> float:
    """Log-distance model: ``ref_snr_db - 10 n log10(d / d0)``."""
    d = max(float(distance_m), min_distance_m)
    return ref_snr_db - 10.0 * exponent * math.log10(d / ref_distance_m)


@dataclass(frozen=True)
class LossConfig:
    """Packet loss on each link (after the transmit queue, before latency)."""

    kind: str = "none"
    """'none', 'bernoulli' (independent) or 'gilbert_elliott' (bursty)."""
    loss_rate: float = 0.0
    """Long-run fraction of packets lost."""
    mean_burst_len: float = 1.0
    """Gilbert-Elliott: mean number of packets in a loss burst (1 = no memory)."""

    def __post_init__(self) -> None:
        _one_of("loss.kind", self.kind, LOSS_KINDS)
        if not 0.0 <= self.loss_rate < 1.0:
            raise ValueError(f"loss.loss_rate must be in [0, 1), got {self.loss_rate}")
        if not self.mean_burst_len >= 1.0:
            raise ValueError(f"loss.mean_burst_len is in packets and must be >= 1, "
                             f"got {self.mean_burst_len}")
        if self.kind == "gilbert_elliott" and self._p_good_to_bad() > 1.0:
            raise ValueError(f"loss: rate {self.loss_rate} with bursts of {self.mean_burst_len} "
                             "packets is impossible; lower the rate or lengthen the bursts")

    def _p_bad_to_good(self) -> float:
        return 1.0 / self.mean_burst_len

    def _p_good_to_bad(self) -> float:
        # stationary P(bad) = p_gb / (p_gb + p_bg) = loss_rate
        return self.loss_rate * self._p_bad_to_good() / (1.0 - self.loss_rate)


@dataclass(frozen=True)
class LatencyConfig:
    """Delay from the end of a packet's transmission to its delivery."""

    latency_s: float = 0.02
    """Fixed part; tens of ms is typical of a SiK-class telemetry radio."""
    jitter_s: float = 0.005
    """Extra delay drawn uniformly in [0, jitter_s)."""
    preserve_order: bool = True
    """A radio link is FIFO: jitter delays packets but never reorders those of one link."""

    def __post_init__(self) -> None:
        if not (self.latency_s >= 0 and self.jitter_s >= 0):
            raise ValueError("latency.latency_s and latency.jitter_s must be >= 0 (seconds)")


@dataclass(frozen=True)
class BandwidthConfig:
    """The air's capacity: a bit-rate cap with a FIFO queue."""

    rate_bps: float = 57600.0
    """Bits per second of MAVLink bytes on air (57.6 kbit/s telemetry radio); 0 = no cap."""
    queue_limit_bytes: int = 8192
    """Bytes waiting for the air before new packets are tail-dropped (~1.1 s at 57.6k)."""
    medium: str = "shared"
    """'shared': one air for all (a broadcast occupies it once, every sender waits its turn);
    'per_sender': each radio has its own rate (FDMA-like)."""
    frame_overhead_bytes: int = 0
    """Extra bytes on air per radio frame (radio framing, FEC); 0 counts MAVLink only."""
    max_frame_bytes: int = 0
    """Largest radio frame payload: a longer MAVLink frame takes ceil(len / max) radio frames,
    each with ``frame_overhead_bytes`` (ESP-NOW: 250). 0: one radio frame per MAVLink frame."""

    def __post_init__(self) -> None:
        _one_of("bandwidth.medium", self.medium, MEDIA)
        if not (self.rate_bps >= 0 and self.queue_limit_bytes >= 0 and self.frame_overhead_bytes >= 0
                and self.max_frame_bytes >= 0):
            raise ValueError("bandwidth: rate_bps, queue_limit_bytes, frame_overhead_bytes, "
                             "max_frame_bytes >= 0")

    def air_bytes(self, frame_bytes: int) -> int:
        """Bytes one MAVLink frame of ``frame_bytes`` occupies on air, radio framing included."""
        frames = -(-frame_bytes // self.max_frame_bytes) if self.max_frame_bytes else 1
        return frame_bytes + self.frame_overhead_bytes * max(frames, 1)


@dataclass(frozen=True)
class SpaceConfig:
    """Where a frame is heard and whose air it occupies (comms/RADIO.md, *Space*)."""

    range_m: float = 0.0
    """A frame is heard only within this distance of its sender (positions from the state
    broadcasts) and occupies the air only there; 0 = everyone hears everyone (one air)."""
    relay_hops: int = 0
    """Followers re-broadcast each leader payload frame they receive, once, up to this many
    hops from the leader, so that it reaches followers out of the leader's range; 0 = no relay."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.range_m) and self.range_m >= 0):
            raise ValueError(f"space.range_m must be >= 0 (0 = unlimited), got {self.range_m}")
        if not (isinstance(self.relay_hops, int) and 0 <= self.relay_hops <= 8):
            raise ValueError(f"space.relay_hops must be an integer in 0..8, got {self.relay_hops!r}")


class _Uniforms:
    """Uniform [0, 1) draws from one generator, fetched in blocks (one numpy call per block).

    Blocks start at 16 draws and double up to ``block``, held as a float64 array: the shim
    keeps one of these per link and purpose (N^2 of them), and 512 Python floats each made
    64 endpoints cost 165 MB. The stream of draws does not depend on the block sizes."""

    def __init__(self, rng: np.random.Generator, block: int = 512) -> None:
        self._rng, self._block = rng, block
        self._buf = np.empty(0)
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.random(min(max(2 * len(self._buf), 16), self._block))
            self._i = 0
        self._i += 1
        return float(self._buf[self._i - 1])


class LossModel:
    """One link's loss process."""

    def __init__(self, config: LossConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._u = _Uniforms(rng)
        self._bad = False
        self._p_gb = config._p_good_to_bad()
        self._p_bg = config._p_bad_to_good()

    def lost(self) -> bool:
        kind = self.config.kind
        if kind == "none" or self.config.loss_rate == 0.0:
            return False
        if kind == "bernoulli":
            return self._u.next() < self.config.loss_rate
        # Gilbert: move between states first, then the packet is lost iff the state is bad
        u = self._u.next()
        self._bad = (u >= self._p_bg) if self._bad else (u < self._p_gb)
        return self._bad


class LatencyModel:
    """One link's delay process; FIFO order kept when the config asks for it."""

    def __init__(self, config: LatencyConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._u = _Uniforms(rng)
        self._last_delivery_s = -math.inf

    def delivery_s(self, sent_s: float) -> float:
        t = sent_s + self.config.latency_s
        if self.config.jitter_s > 0:
            t += self.config.jitter_s * self._u.next()
        if self.config.preserve_order:
            t = max(t, self._last_delivery_s)
            self._last_delivery_s = t
        return t


class TxQueue:
    """Serialises packets at ``rate_bps`` behind a FIFO of at most ``queue_limit_bytes``."""

    def __init__(self, config: BandwidthConfig) -> None:
        self.config = config
        self._busy_until_s = -math.inf
        self.dropped_packets = 0
        self.sent_bytes = 0

    def backlog_bytes(self, now_s: float) -> float:
        if self.config.rate_bps <= 0:
            return 0.0
        return max(0.0, self._busy_until_s - now_s) * self.config.rate_bps / 8.0

    def admit(self, now_s: float, frame_bytes: int) -> float | None:
        """Time the packet has left the air (end of its transmission), or None if tail-dropped."""
        size = self.config.air_bytes(frame_bytes)
        if self.config.rate_bps <= 0:
            self.sent_bytes += size
            return now_s
        # the packet being serialised counts as queued: a full buffer refuses new ones
        if self.backlog_bytes(now_s) + size > self.config.queue_limit_bytes + 1e-9:
            self.dropped_packets += 1
            return None
        self._busy_until_s = max(now_s, self._busy_until_s) + size * 8.0 / self.config.rate_bps
        self.sent_bytes += size
        return self._busy_until_s


def config_from_mapping(cls: type, mapping: Mapping[str, Any] | None, where: str = "") -> Any:
    """Build a (nested) frozen config dataclass from a plain mapping (TOML/JSON), strictly:
    unknown keys fail loudly with the list of allowed ones (``comms.dataclass_config``), so a
    typo never silently falls back to a default."""
    return dataclass_from_mapping(cls, mapping or {}, where or cls.__name__)


def config_to_mapping(config: Any) -> dict:
    """A config as plain data (for logging the exact settings of a run)."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            v = config_to_mapping(v)
        elif isinstance(v, Mapping):
            v = {str(k): val for k, val in v.items()}
        out[f.name] = v
    return out
