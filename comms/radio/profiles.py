"""Radio profiles: the shim's air set from the published figures of real radio classes.

A :class:`RadioProfile` holds what a datasheet or a vendor's measurement says about one class of
radio (air rate, the share of it that carries data, the largest frame, per-frame overhead,
range, loss, latency); :func:`shim_overrides` turns it into the shim's config keys
(``comms-shim --set KEY=VALUE``), :func:`profile_budget` / :func:`profile_state_rate` give the
swarm's link budget on it (the same frames as :func:`comms.radio.client.link_budget`, with the
profile's radio framing), and :func:`choose_profile` picks the smallest profile that carries a
swarm of N UAVs, saying which and why. ``swarm-launch --radio-profile NAME`` uses them.

Each profile's docstring names its source; figures that are our estimates say so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from comms.radio.client import (MAX_UTILISATION, STATE_RATES_HZ, LinkBudget, RadioConfig, RadioProtocol,
                                UavState)
from comms.radio.payload import Footprint, LeaderPose, Payload, PayloadHeader, Scheme

__all__ = ["RadioProfile", "SikProfile", "EspNowProfile", "WifiMeshProfile", "PROFILES", "SIK", "ESPNOW", "WIFI_MESH", "get_profile", "shim_overrides",
           "profile_budget", "profile_state_rate", "choose_profile"]


@dataclass(frozen=True)
class RadioProfile:
    """One class of radio, as the shim models it."""

    name: str
    air_rate_bps: float
    """The radio's bit rate on air (PHY rate)."""
    usable_bps: float
    """Bit rate of frame bytes (payload plus ``frame_overhead_bytes`` per radio frame) the air
    carries in practice, after preambles, gaps, hopping and the radio's own protocol."""
    max_frame_bytes: int
    """Largest payload of one radio frame; a longer MAVLink frame takes several."""
    frame_overhead_bytes: int
    """Bytes each radio frame adds on air (headers the usable rate has to carry too)."""
    range_m: float
    """Nominal range: a frame is heard (and occupies the air) within it; 0 = the whole swarm."""
    loss_rate: float
    """Independent frame loss per link (broadcast frames are not acknowledged)."""
    latency_s: float
    jitter_s: float
    queue_s: float = 0.5
    """The radio's transmit buffer, in seconds of its usable rate (at least 8 KiB)."""
    source: str = ""

    @property
    def queue_limit_bytes(self) -> int:
        return max(8192, int(self.usable_bps / 8.0 * self.queue_s))

    def describe(self) -> str:
        return (f"{self.name}: {self.air_rate_bps / 1000:g} kbit/s air, {self.usable_bps / 1000:.1f} kbit/s "
                f"usable, {self.max_frame_bytes} B frames + {self.frame_overhead_bytes} B, range "
                f"{'whole swarm' if not self.range_m else f'{self.range_m:g} m'}, loss {100 * self.loss_rate:g} %")


@dataclass(frozen=True)
class SikProfile(RadioProfile):
    """SiK-class 433/915 MHz telemetry radio (3DR / Holybro / RFD900 firmware): 64 kbit/s air
    rate, ~90 % usable without ECC = 57.6 kbit/s of MAVLink bytes (the shim's historic default),
    252-byte packets (the 90 % covers their framing, so no per-frame overhead is added), one
    shared channel (TDM). Range is kilometres: every UAV of a swarm hears every frame
    (``range_m = 0``).

    Source: ArduPilot wiki, "SiK Radio - Advanced Configuration" (SiK Telemetry Radio): air speed
    (AIR_SPEED) up to 250 kbit/s, 64 kbit/s default; ECC halves the data rate, without it ~90 %
    of the air rate carries data; 252-byte maximum packet. Latency 20 ms + 5 ms jitter and the
    1.1 s buffer (8 KiB) are the shim's earlier defaults, our estimates."""

    name: str = "sik"
    air_rate_bps: float = 64_000.0
    usable_bps: float = 57_600.0
    max_frame_bytes: int = 252
    frame_overhead_bytes: int = 0
    range_m: float = 0.0
    loss_rate: float = 0.0
    latency_s: float = 0.02
    jitter_s: float = 0.005
    queue_s: float = 1.1
    source: str = "ArduPilot wiki, SiK Radio - Advanced Configuration"


@dataclass(frozen=True)
class EspNowProfile(RadioProfile):
    """ESP-NOW-class broadcast radio (ESP32, 2.4 GHz vendor action frames): 1 Mbit/s PHY,
    **214 kbit/s measured** one-to-one throughput in open air, 250-byte frame body, 43 bytes of
    frame around it. The shim charges 43 B per radio frame at 214 x 293 / 250 = 250.8 kbit/s, so
    full 250-byte frames cross at exactly the measured 214 kbit/s and small frames (states) pay
    their header; a 266-byte ENCAPSULATED_DATA frame takes two ESP-NOW frames.

    Sources: Espressif ESP-FAQ, "ESP-NOW: What is the one-to-one bit rate for ESP32 in ESP-NOW
    mode?" (ESP32-DevKitC V4, station mode, PHY rate 1 Mbps by default: around 214 kbps in an
    open environment, around 555 kbps in a shielding box); ESP-IDF API reference "ESP-NOW"
    (frame format: MAC header 24, category code 1, organisation identifier 3, random values 4,
    vendor specific element 7 + body 0..250, FCS 4 bytes; 1 Mbps default bit rate).
    Estimates (not in the sources): range 150 m (PCB antenna, line of sight), 1 % loss of
    unacknowledged broadcasts, 3 ms + 2 ms latency, a 0.5 s transmit buffer."""

    name: str = "espnow"
    air_rate_bps: float = 1_000_000.0
    usable_bps: float = 214_000.0 * (250 + 43) / 250
    max_frame_bytes: int = 250
    frame_overhead_bytes: int = 43
    range_m: float = 150.0
    loss_rate: float = 0.01
    latency_s: float = 0.003
    jitter_s: float = 0.002
    queue_s: float = 0.5
    source: str = "Espressif ESP-FAQ (ESP-NOW bit rate, measured) and ESP-IDF ESP-NOW reference"


@dataclass(frozen=True)
class WifiMeshProfile(RadioProfile):
    """Wi-Fi mesh class (802.11s, 2.4/5 GHz): broadcasts go unacknowledged at a basic rate,
    6 Mbit/s (the lowest mandatory OFDM rate), of which we take half as usable (contention,
    preambles, beacons, mesh path management), one UDP datagram per MAVLink frame with ~70 B of
    802.11 + mesh control + LLC/SNAP + IP/UDP headers, 3 % loss of unacknowledged group frames.

    Source: IEEE Std 802.11-2016 (mesh BSS, clause 14; group-addressed frames are not
    acknowledged; 6 Mbit/s mandatory OFDM rate). The usable share, overhead, loss, 100 m range
    and 5 ms + 5 ms latency are **our estimates**, not measured figures."""

    name: str = "wifi-mesh"
    air_rate_bps: float = 6_000_000.0
    usable_bps: float = 3_000_000.0
    max_frame_bytes: int = 1472
    frame_overhead_bytes: int = 70
    range_m: float = 100.0
    loss_rate: float = 0.03
    latency_s: float = 0.005
    jitter_s: float = 0.005
    queue_s: float = 0.2
    source: str = "IEEE Std 802.11-2016 (rates); usable share, loss, range: estimates"


SIK, ESPNOW, WIFI_MESH = SikProfile(), EspNowProfile(), WifiMeshProfile()

RELAY_HOPS = 3
"""Relays of the leader's payload on profiles with a range (comms/RADIO.md, *Space*)."""

PROFILES: dict[str, RadioProfile] = {p.name: p for p in (SIK, ESPNOW, WIFI_MESH)}
"""Known profiles, smallest usable rate first (the order :func:`choose_profile` tries them in)."""


def get_profile(name: str) -> RadioProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"radio profile {name!r} is not known; choose one of {sorted(PROFILES)}") from None


def shim_overrides(profile: RadioProfile) -> dict[str, object]:
    """The shim config keys (``comms-shim --set KEY=VALUE``) that make its air this profile."""
    out: dict[str, object] = {
        "bandwidth.rate_bps": round(profile.usable_bps, 1),
        "bandwidth.frame_overhead_bytes": profile.frame_overhead_bytes,
        "bandwidth.max_frame_bytes": profile.max_frame_bytes if profile.frame_overhead_bytes else 0,
        "bandwidth.queue_limit_bytes": profile.queue_limit_bytes,
        "bandwidth.medium": "shared",
        "latency.latency_s": profile.latency_s, "latency.jitter_s": profile.jitter_s,
        "space.range_m": profile.range_m,
    }
    if profile.range_m > 0:  # measured (bench/bench_radio_space.py): relays also repair lost frames
        out["space.relay_hops"] = RELAY_HOPS
    if profile.loss_rate > 0:
        out["loss.kind"], out["loss.loss_rate"] = "bernoulli", profile.loss_rate
    return out


def _air_bytes(profile: RadioProfile, frame_bytes: int) -> int:
    if not profile.frame_overhead_bytes:
        return frame_bytes
    return frame_bytes + profile.frame_overhead_bytes * max(1, math.ceil(frame_bytes / profile.max_frame_bytes))


def profile_budget(profile: RadioProfile, n_uavs: int, *, state_rate_hz: float, image_rate_hz: float = 2.0,
                   symbol_count: int = 1024, bits_per_symbol: int = 8) -> LinkBudget:
    """The swarm's air bytes per second on ``profile``: the frames of
    :func:`comms.radio.client.link_budget` (real frames, no trailing zeros), each charged its
    radio framing; ``capacity_bytes_per_s`` is the profile's usable rate."""
    import numpy as np

    config = RadioConfig(state_rate_hz=state_rate_hz)
    proto = RadioProtocol(1, config)
    codes = np.full(symbol_count, (1 << bits_per_symbol) - 1, dtype=np.uint16)
    header = PayloadHeader(image_id=1, capture_time_us=1, pose=LeaderPose(1, 1, -10, 1),
                           footprint=Footprint(((1, 1), (1, 2), (2, 2), (2, 1))), scheme=Scheme.SEMANTIC,
                           symbol_count=symbol_count, bits_per_symbol=bits_per_symbol, scale=3.0)
    image = proto.encode_payload(Payload(header, codes))
    per_image = sum(_air_bytes(profile, len(f)) for f in image)
    state = _air_bytes(profile, len(proto.encode_state(UavState(1.0, (1.0, 1.0, -10.0), (0.5, 0.5, 0.5)))))
    heartbeat = _air_bytes(profile, len(proto.encode_heartbeat()))
    payload_s = per_image * image_rate_hz
    state_s = state * state_rate_hz * n_uavs
    heartbeat_s = heartbeat * config.heartbeat_rate_hz * n_uavs
    return LinkBudget(n_uavs, image_rate_hz, symbol_count, bits_per_symbol, len(image), per_image, state,
                      heartbeat, payload_s, state_s, heartbeat_s, payload_s + state_s + heartbeat_s,
                      profile.usable_bps / 8.0)


def profile_state_rate(profile: RadioProfile, n_uavs: int, *, image_rate_hz: float = 2.0,
                       max_utilisation: float = MAX_UTILISATION) -> tuple[float, LinkBudget]:
    """The highest of :data:`comms.radio.client.STATE_RATES_HZ` whose budget on ``profile``
    stays within ``max_utilisation`` (as :func:`comms.radio.client.state_rate_for` does for
    the 57.6 kbit/s radio), else the lowest; with its budget."""
    budget = None
    for rate in sorted(STATE_RATES_HZ, reverse=True):
        budget = profile_budget(profile, n_uavs, state_rate_hz=rate, image_rate_hz=image_rate_hz)
        if budget.utilisation <= max_utilisation:
            return float(rate), budget
    return float(min(STATE_RATES_HZ)), budget


def choose_profile(n_uavs: int, *, image_rate_hz: float = 2.0,
                   max_utilisation: float = MAX_UTILISATION) -> tuple[RadioProfile, str]:
    """The smallest profile (by usable rate) that carries ``n_uavs`` within ``max_utilisation``
    at some state rate of STATE_RATES_HZ, and a sentence saying which and why (the largest
    profile, said to be short, when none does)."""
    if n_uavs < 1:
        raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
    refused = []
    for p in sorted(PROFILES.values(), key=lambda p: p.usable_bps):
        rate, b = profile_state_rate(p, n_uavs, image_rate_hz=image_rate_hz, max_utilisation=max_utilisation)
        if b.utilisation <= max_utilisation:
            why = f" ({'; '.join(refused)})" if refused else ""
            return p, (f"radio profile {p.name}: {n_uavs} UAVs at {rate:g} Hz states take "
                       f"{100 * b.utilisation:.0f} % of {p.usable_bps / 1000:.1f} kbit/s, within "
                       f"{100 * max_utilisation:.0f} %{why}")
        refused.append(f"{p.name} would need {100 * b.utilisation:.0f} % at {rate:g} Hz")
    return p, (f"radio profile {p.name}: no profile carries {n_uavs} UAVs within "
               f"{100 * max_utilisation:.0f} % ({'; '.join(refused)}); the largest is used")
