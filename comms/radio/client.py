"""An agent's swarm radio: the client side of the shim, and the link budget.

Owns what an agent (leader or follower) calls to use the swarm radio:

- :class:`RadioProtocol`, pure: frames out (payload fragments, the UAV's own state,
  heartbeats, each on its own rate timer) and events in (neighbour states, reassembled
  payloads), with counters. No sockets, so agents and tests can drive it with any clock.
- :class:`RadioLink`, the thin socket shell around it: one UDP socket connected to the shim.
- :func:`link_budget`: bytes per second the default traffic puts on the air, computed from
  the real frames this module emits.

The state broadcast is LOCAL_POSITION_NED (id 32) from the UAV's own system id, component
191 (companion computer). It carries exactly what a neighbour needs, NED position and
velocity in metres and m/s plus a time stamp, in 28 bytes; our whole stack is local NED, so
GLOBAL_POSITION_INT would add a lat/lon round trip and centimetre integers for nothing. The
sender is the frame's system id, which every MAVLink parser reports. ``time_boot_ms`` holds
the simulation time in milliseconds (it wraps after 49 days).

What a receiver believes (``RadioProtocol.receive``): each datagram is parsed on its own;
with a signing key only correctly signed, fresh frames count (``comms.radio.signing``); payload
fragments only from the leader's system id, states only from UAVs 1..``n_uavs`` and only
with finite, bounded fields. Everything else is counted in :class:`RadioStats` and dropped,
never raised.
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.datagram import new_parser, pack_datagrams, parse_datagram
from comms.radio.framing import encode_payload_frames
from comms.radio.payload import Footprint, LeaderPose, Payload, PayloadHeader, Scheme
from comms.radio.reassembly import ReassemblyConfig, Reassembler, ReceivedPayload
from comms.radio.signing import LINK_RADIO, Verifier, sign_outgoing, verified_messages

__all__ = [
    "COMPANION_COMPID",
    "RadioConfig",
    "state_rate_for",
    "UavState",
    "NeighbourState",
    "NeighbourStatus",
    "RadioStats",
    "RadioProtocol",
    "RadioLink",
    "LinkBudget",
    "link_budget",
]

COMPANION_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191


@dataclass(frozen=True)
class RadioConfig:
    """How an agent uses the swarm radio."""

    compid: int = COMPANION_COMPID
    state_rate_hz: float = 10.0
    """Own-state broadcast rate; the formation policy steps at 10 Hz (MPE dt 0.1 s)."""
    heartbeat_rate_hz: float = 1.0
    """Heartbeats keep the agent registered at the shim and visible to ground stations."""
    header_copies: int = 2
    """Payload header copies per image (first and last frame), so one loss costs no image."""
    max_datagram_bytes: int = 1472
    """A payload burst is sent as few datagrams up to this size (whole frames only)."""
    reassembly: ReassemblyConfig = field(default_factory=ReassemblyConfig)
    n_uavs: int = 0
    """The swarm's size: states only from system ids 1..n_uavs (0: any id)."""
    leader_sysid: int = 1
    """Payload fragments are accepted only from this system id."""
    max_position_m: float = 1.0e4
    max_speed_m_s: float = 100.0
    """States with a coordinate or speed beyond these (or non-finite) are dropped."""

    def __post_init__(self) -> None:
        if not 1 <= self.compid <= 255:
            raise ValueError(f"compid must be 1..255, got {self.compid}")
        if not (self.state_rate_hz >= 0 and self.heartbeat_rate_hz >= 0):
            raise ValueError("state_rate_hz and heartbeat_rate_hz must be >= 0 (0 = off)")
        if not 1 <= self.header_copies <= 4:
            raise ValueError(f"header_copies must be 1..4, got {self.header_copies}")
        if not 300 <= self.max_datagram_bytes <= 65507:
            raise ValueError("max_datagram_bytes must be in 300..65507")


@dataclass(frozen=True)
class UavState:
    """What a UAV tells its neighbours: NED position and velocity at a (simulation) time."""

    time_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True)
class NeighbourState:
    """A neighbour's state broadcast as received (values are float32 on the wire)."""

    sysid: int
    state: UavState
    received_s: float


@dataclass(frozen=True)
class NeighbourStatus:
    """A neighbour's radio heartbeat: whether a pilot has taken its vehicle over (its agent no
    longer flies it in the formation: the heartbeat's MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)."""

    sysid: int
    piloted: bool
    received_s: float


@dataclass
class RadioStats:
    datagrams_in: int = 0
    frames_in: int = 0
    bad_frames: int = 0
    states_in: int = 0
    heartbeats_in: int = 0
    handshakes_in: int = 0
    other_in: int = 0
    frames_out: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    refused: dict = field(default_factory=dict)
    """Frames dropped and why: unsigned, bad_signature, replayed, stale (signing),
    not_leader, unknown_sysid, bad_state."""


def _period_s(rate_hz: float) -> float:
    return 1.0 / rate_hz if rate_hz > 0 else float("inf")


class _Timer:
    """Fires at a fixed rate; tolerant of a loop that ticks at the same rate with jitter."""

    def __init__(self, rate_hz: float) -> None:
        self.period_s = _period_s(rate_hz)
        self.next_s: float | None = None

    def due(self, now_s: float) -> bool:
        if self.period_s == float("inf"):
            return False
        if self.next_s is not None and now_s < self.next_s - 2.0 * self.period_s:
            self.next_s = None  # the clock went back (an autopilot rebooted under the agent): start over
        if self.next_s is None or now_s >= self.next_s - 0.1 * self.period_s:
            base = now_s if self.next_s is None or now_s - self.next_s > self.period_s else self.next_s
            self.next_s = base + self.period_s
            return True
        return False


class RadioProtocol:
    """The radio without a socket: :meth:`due_frames` and :meth:`encode_payload` give bytes to
    send, :meth:`receive` turns received datagrams into events, :meth:`poll_timeouts` delivers
    images whose fragments stopped coming."""

    def __init__(self, sysid: int, config: RadioConfig = RadioConfig(), *, signing_key: bytes | None = None) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        self.sysid = sysid
        self.config = config
        self.stats = RadioStats()
        self.reassembler = Reassembler(config.reassembly)
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=config.compid)
        self._verifier = Verifier(signing_key) if signing_key else None
        if signing_key:
            sign_outgoing(self._mav, signing_key, LINK_RADIO)
        self._parser = new_parser()
        self._state_timer = _Timer(config.state_rate_hz)
        self._heartbeat_timer = _Timer(config.heartbeat_rate_hz)
        self.piloted = False
        """A pilot has this UAV (taken over from its agent): its heartbeats say so."""

    def set_piloted(self, piloted: bool = True) -> None:
        """Say in the heartbeats that a pilot has (or no longer has) this UAV; the next
        :meth:`due_frames` sends a heartbeat at once."""
        self.piloted = bool(piloted)
        self._heartbeat_timer.next_s = None

    @staticmethod
    def _new_parser() -> mavlink2.MAVLink:
        p = mavlink2.MAVLink(None)
        p.robust_parsing = True
        return p

    def _pack(self, msg) -> bytes:
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame

    # ---- out -----------------------------------------------------------------------------

    def encode_payload(self, payload: Payload) -> list[bytes]:
        return encode_payload_frames(payload, self._mav, header_copies=self.config.header_copies)

    def encode_state(self, state: UavState) -> bytes:
        n, e, d = state.pos_ned_m
        vn, ve, vd = state.vel_ned_m_s
        t_ms = int(round(state.time_s * 1000.0)) & 0xFFFFFFFF
        return self._pack(mavlink2.MAVLink_local_position_ned_message(t_ms, n, e, d, vn, ve, vd))

    def encode_heartbeat(self) -> bytes:
        base_mode = mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED if self.piloted else 0
        return self._pack(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, base_mode, 0,
            mavlink2.MAV_STATE_ACTIVE, 3))

    def due_frames(self, now_s: float, own_state: UavState | None) -> list[bytes]:
        """Heartbeat and own state, each when its rate says so (state only if known)."""
        out = []
        if self._heartbeat_timer.due(now_s):
            out.append(self.encode_heartbeat())
        if own_state is not None and self._state_timer.due(now_s):
            out.append(self.encode_state(own_state))
        return out

    # ---- in ------------------------------------------------------------------------------

    def receive(self, datagram: bytes, now_s: float) -> list[NeighbourState | NeighbourStatus | ReceivedPayload]:
        """Events in one datagram from the shim; bad frames are counted, never raised."""
        self.stats.datagrams_in += 1
        cfg, refused = self.config, self.stats.refused
        if self._verifier is not None:  # signatures checked on the raw frames, before parsing
            before = dict(self._verifier.refused)
            msgs, bad, _ = verified_messages(self._parser, self._verifier, datagram)
            for reason, n in self._verifier.refused.items():
                if n != before.get(reason, 0):
                    refused[reason] = refused.get(reason, 0) + n - before.get(reason, 0)
        else:
            msgs, bad, _ = parse_datagram(self._parser, datagram)  # a frame never spans two datagrams
        self.stats.bad_frames += bad
        events: list[NeighbourState | NeighbourStatus | ReceivedPayload] = []
        for msg in msgs:
            sysid = msg.get_srcSystem()
            if sysid == self.sysid:
                continue
            self.stats.frames_in += 1
            msgid = msg.get_msgId()
            if msgid == mavlink2.MAVLINK_MSG_ID_ENCAPSULATED_DATA:
                if sysid != cfg.leader_sysid:
                    refused["not_leader"] = refused.get("not_leader", 0) + 1
                    continue
                events.extend(self.reassembler.push(sysid, bytes(msg.data), now_s))
            elif msgid == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                if cfg.n_uavs and not 1 <= sysid <= cfg.n_uavs:
                    refused["unknown_sysid"] = refused.get("unknown_sysid", 0) + 1
                    continue
                pos, vel = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
                if not (all(math.isfinite(v) and abs(v) <= cfg.max_position_m for v in pos)
                        and all(math.isfinite(v) and abs(v) <= cfg.max_speed_m_s for v in vel)):
                    refused["bad_state"] = refused.get("bad_state", 0) + 1
                    continue
                self.stats.states_in += 1
                events.append(NeighbourState(sysid, UavState(msg.time_boot_ms / 1000.0, pos, vel), now_s))
            elif msgid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
                self.stats.heartbeats_in += 1
                if not cfg.n_uavs or 1 <= sysid <= cfg.n_uavs:
                    events.append(NeighbourStatus(
                        sysid, bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED), now_s))
            elif msgid == mavlink2.MAVLINK_MSG_ID_DATA_TRANSMISSION_HANDSHAKE:
                self.stats.handshakes_in += 1  # fragments name their image; nothing to do
            else:
                self.stats.other_in += 1
        return events

    def poll_timeouts(self, now_s: float) -> list[ReceivedPayload]:
        return self.reassembler.poll(now_s)


class RadioLink:
    """An agent's connection to the shim: one UDP socket, events out of :meth:`poll`.

    Typical agent loop::

        radio = RadioLink("127.0.0.1", 14600, sysid=3)
        while flying:
            for ev in radio.poll(own_state=UavState(t, pos, vel)):   # sends state when due
                if isinstance(ev, NeighbourState): ...               # ev.sysid, ev.state
                elif isinstance(ev, ReceivedPayload): ...            # ev.values, ev.received_mask
            radio.send_payload(payload)                              # leader only
    """

    def __init__(self, shim_host: str, shim_port: int, *, sysid: int,
                 config: RadioConfig = RadioConfig(),
                 clock: Callable[[], float] = time.monotonic, bind_host: str = "127.0.0.1",
                 signing_key: bytes | None = None) -> None:
        self.protocol = RadioProtocol(sysid, config, signing_key=signing_key)
        self.config = config
        self._clock = clock
        self._own_state: UavState | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind((bind_host, 0))
        self._sock.connect((shim_host, shim_port))  # only the shim's datagrams reach us
        self._sock.setblocking(False)
        # register at the shim now, so we hear others before our first state is due
        self._send_frames(self.protocol.due_frames(clock(), None))

    @property
    def sysid(self) -> int:
        return self.protocol.sysid

    @property
    def stats(self) -> RadioStats:
        return self.protocol.stats

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def _send_frames(self, frames: list[bytes]) -> int:
        for datagram in pack_datagrams(frames, self.config.max_datagram_bytes):
            try:
                self._sock.send(datagram)
                self.protocol.stats.bytes_out += len(datagram)
            except OSError:  # shim not up yet (ICMP refused) or buffer full: that send is lost
                self.protocol.stats.send_errors += 1
        self.protocol.stats.frames_out += len(frames)
        return len(frames)

    def send_payload(self, payload: Payload) -> int:
        """Broadcast one image's payload; returns the number of MAVLink frames sent."""
        return self._send_frames(self.protocol.encode_payload(payload))

    def send_state(self, state: UavState) -> None:
        """Broadcast a state now (normally :meth:`poll` does it at ``state_rate_hz``)."""
        self._own_state = state
        self._send_frames([self.protocol.encode_state(state)])

    def poll(self, timeout_s: float = 0.0, *,
             own_state: UavState | None = None) -> list[NeighbourState | ReceivedPayload]:
        """Send what is due (heartbeat; ``own_state`` at its rate), then return every event
        received, waiting up to ``timeout_s`` for the first datagram."""
        if own_state is not None:
            self._own_state = own_state
        self._send_frames(self.protocol.due_frames(self._clock(), self._own_state))
        events: list[NeighbourState | NeighbourStatus | ReceivedPayload] = []
        if timeout_s > 0:
            select.select([self._sock], [], [], timeout_s)
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP "refused" from an earlier send while the shim was down
                self.protocol.stats.send_errors += 1
                continue
            events.extend(self.protocol.receive(data, self._clock()))
        events.extend(self.protocol.poll_timeouts(self._clock()))
        return events

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "RadioLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class LinkBudget:
    """Air bytes per second of one swarm's radio traffic (MAVLink 2 frames as sent)."""

    n_uavs: int
    image_rate_hz: float
    symbol_count: int
    bits_per_symbol: int
    frames_per_image: int
    bytes_per_image: int
    state_frame_bytes: int
    heartbeat_frame_bytes: int
    payload_bytes_per_s: float
    state_bytes_per_s: float
    heartbeat_bytes_per_s: float
    total_bytes_per_s: float
    capacity_bytes_per_s: float

    @property
    def utilisation(self) -> float:
        return self.total_bytes_per_s / self.capacity_bytes_per_s

    @property
    def fits(self) -> bool:
        return self.total_bytes_per_s <= self.capacity_bytes_per_s

    def describe(self) -> str:
        return (f"{self.n_uavs} UAVs, {self.image_rate_hz:g} image/s of {self.symbol_count} "
                f"symbols x {self.bits_per_symbol} bit: payload {self.payload_bytes_per_s:.0f} B/s "
                f"({self.frames_per_image} frames, {self.bytes_per_image} B per image), states "
                f"{self.state_bytes_per_s:.0f} B/s, heartbeats {self.heartbeat_bytes_per_s:.0f} B/s"
                f" -> total {self.total_bytes_per_s:.0f} B/s = "
                f"{8 * self.total_bytes_per_s / 1000:.1f} kbit/s of "
                f"{8 * self.capacity_bytes_per_s / 1000:.1f} ({100 * self.utilisation:.0f} %)")


def link_budget(*, n_uavs: int = 8, image_rate_hz: float = 2.0, symbol_count: int = 1024,
                bits_per_symbol: int = 8, config: RadioConfig = RadioConfig(),
                rate_bps: float = 57600.0, frame_overhead_bytes: int = 0) -> LinkBudget:
    """Bytes/s that one leader's payload stream plus every UAV's state and heartbeat put on
    the air. Defaults match the codec (64x64 image, 512 channel uses = 1024 reals at 8 bits,
    two images per second) and the paper's analogue swarm of 8.

    Frames are built for real, with codes and states that have no trailing zero bytes, so
    MAVLink 2 truncation cannot make the figure optimistic.
    """
    import numpy as np

    proto = RadioProtocol(1, config)
    codes = np.full(symbol_count, (1 << bits_per_symbol) - 1, dtype=np.uint16)
    header = PayloadHeader(image_id=1, capture_time_us=1, pose=LeaderPose(1, 1, -10, 1),
                           footprint=Footprint(((1, 1), (1, 2), (2, 2), (2, 1))),
                           scheme=Scheme.SEMANTIC, symbol_count=symbol_count,
                           bits_per_symbol=bits_per_symbol, scale=3.0)
    image_frames = proto.encode_payload(Payload(header, codes))
    per_image = sum(len(f) + frame_overhead_bytes for f in image_frames)
    state = len(proto.encode_state(UavState(1.0, (1.0, 1.0, -10.0), (0.5, 0.5, 0.5)))) + frame_overhead_bytes
    heartbeat = len(proto.encode_heartbeat()) + frame_overhead_bytes
    payload_s = per_image * image_rate_hz
    state_s = state * config.state_rate_hz * n_uavs
    heartbeat_s = heartbeat * config.heartbeat_rate_hz * n_uavs
    return LinkBudget(n_uavs, image_rate_hz, symbol_count, bits_per_symbol, len(image_frames),
                      per_image, state, heartbeat, payload_s, state_s, heartbeat_s,
                      payload_s + state_s + heartbeat_s, rate_bps / 8.0)


STATE_RATES_HZ = (10.0, 5.0, 4.0, 3.0, 2.0)

MAX_UTILISATION = 0.7
"""The share of the air the swarm's traffic may take. A shared radio near saturation queues:
at 10 Hz states an N = 8 swarm needs 84 % on paper (93 % measured through the shim), and
states spent 0.3-0.4 s queued behind the leader's payload bursts, too old for the policy to
see a neighbour brake in front of it (UAV-UAV contacts in SITL); 70 % leaves the queue short."""


def state_rate_for(n_uavs: int, *, image_rate_hz: float = 2.0, max_utilisation: float = MAX_UTILISATION,
                   rates_hz: tuple[float, ...] = STATE_RATES_HZ, **budget) -> float:
    """The highest state rate of ``rates_hz`` whose :func:`link_budget` for this swarm stays
    within ``max_utilisation`` of the radio (the lowest rate when none does). With the
    defaults: 10 Hz up to 4 UAVs (61 %), 5 Hz up to 10, 4 Hz for 12, 3 Hz for 16 (69 %)."""
    if n_uavs < 1:
        raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
    for rate in sorted(rates_hz, reverse=True):
        b = link_budget(n_uavs=n_uavs, image_rate_hz=image_rate_hz, config=RadioConfig(state_rate_hz=rate), **budget)
        if b.utilisation <= max_utilisation:
            return float(rate)
    return float(min(rates_hz))
