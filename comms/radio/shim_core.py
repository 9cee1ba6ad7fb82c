"""The shim's air, without sockets: :class:`ShimCore` takes datagrams and ``now_s`` in and gives
datagrams out, through the transmit queue, per-link loss and latency, and the payload channel.
The socket loop and the ``comms-shim`` CLI that drive it are :mod:`comms.radio.shim`.

The shim forwards each agent's frames to every *other* agent it has heard from, through one
shared model of the air:

1. **Transmit queue** (:class:`comms.radio.linkmodel.TxQueue`): a bit-rate cap with a FIFO and
   tail drop, one for the whole air (``medium = "shared"``, a broadcast occupies the air
   once) or one per sender.
2. **Per link** (sender -> receiver): packet loss, then latency and jitter.
3. **Physical layer for payload symbols**: the shim holds an image's ENCAPSULATED_DATA
   fragments until all have arrived (or ``image_hold_s`` passes), then for each receiver
   de-quantises the symbols, applies AWGN or Rayleigh (one fade per image and receiver) at
   that link's SNR, re-quantises and re-frames them under the sender's system id. Header
   fragments, handshakes and all other messages cross unchanged.

:class:`ShimCore` is pure (datagrams and ``now_s`` in, datagrams out), so tests can drive it
with a fake clock; :func:`comms.radio.shim.serve` is the socket shell, on wall-clock time
(``time.monotonic``): latency and bandwidth are real seconds. Every link draws from its own generator seeded from
``(seed, sender sysid, receiver sysid)``, so a run is reproducible whatever order the OS
delivers datagrams from different agents in. Bad input (garbage, bad CRCs, malformed
fragments) is counted per sender and dropped; the shim never stops for it.

Trust (the shim believes nobody it does not have to):

- With a signing key (``--signing-key``) only correctly signed, fresh frames count at all
  (``comms.radio.signing``); payload symbols it re-frames are signed again with link id
  ``LINK_SHIM``, so each receiver sees two monotonic streams per sender.
- Parsing is per datagram; an address registers only with a valid frame, keeps the first
  system id it used (a frame under another id is refused, as is a second live address
  claiming a bound id), and only ids 1..``n_uavs`` register when the run's size is known.
- Payload traffic (handshakes and ENCAPSULATED_DATA) is accepted only from the leader's
  system id; states only with finite, bounded fields.
- The sim clock follows the median of the live endpoints' own clocks, each of which moves
  only forward and by at most ``max_clock_step_s`` per state: one forged time stamp cannot
  stop the air, nor can one sender alone drive the clock.
- At most ``max_endpoints`` endpoints (silent ones time out; live ones are never evicted);
  links are built incrementally (no rebuild of every pair per newcomer).
- Fair share of the shared air: the leader (whose payload is about half the air's traffic
  by design, comms/RADIO.md) may hold half of the transmit queue, the other live senders
  share the other half equally, so neither one flooder nor a crowd
  of endpoints can tail-drop the leader's payload or another UAV's states.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter, defaultdict, deque
from typing import Any, Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.signing import LINK_SHIM, FrameSigner, Keyring, Verifier, as_keyring, sign_outgoing, verified_messages

from comms.radio.framing import (DataFragment, HeaderFragment, build_data_fragment,
                           encapsulated_frame, fragment_symbol_range, parse_fragment)
from comms.radio.linkmodel import LatencyModel, LossModel, TxQueue
from comms.radio.payload import PayloadError, PayloadHeader, pack_codes, unpack_codes
from comms.radio.shim_config import ShimConfig
from comms.radio.shim_state import Addr, _Endpoint, _HeldImage, _Link, _LinkStats

__all__ = ["ShimCore"]

_MSG_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_MSG_ENCAPSULATED_DATA = mavlink2.MAVLINK_MSG_ID_ENCAPSULATED_DATA
_MSG_HANDSHAKE = mavlink2.MAVLINK_MSG_ID_DATA_TRANSMISSION_HANDSHAKE
_MAX_POSITION_M = 1.0e5
_MAX_SPEED_M_S = 1.0e3
_STATE, _OTHER, _PAYLOAD = 0, 1, 2
"""Kinds of pending delivery: overload evicts states first (the stalest), then other frames
(heartbeats), never a payload frame (handshake, header or data fragment) while either is left."""
_KIND_NAMES = ("stale_state_overload", "overload", "payload_overload")


class ShimCore:
    """The shim without sockets: :meth:`ingest` datagrams, :meth:`poll_due` what to send."""

    def __init__(self, config: ShimConfig, *, signing_key: bytes | Keyring | None = None) -> None:
        """``signing_key``: one run key (every frame signed with it; relayed frames keep their
        sender's signature), or a keyring of per-vehicle ``radio`` keys: a frame from system
        id s counts only under UAV s - 1's key, and every frame delivered to UAV k is re-signed
        with UAV k's key (comms.radio.signing), so no UAV can speak as another."""
        from comms.channel import apply_channel_np  # noqa: F401  (fail at start, not mid-run)

        self.config = config
        ring = as_keyring(signing_key)
        self._per_vehicle = ring is not None and ring.per_vehicle_keys
        self._radio_keys = ring.by_sysid("radio") if self._per_vehicle else {}
        if self._per_vehicle and not self._radio_keys:
            raise ValueError("the shim's keyring holds no radio key")
        self._key = None if ring is None or self._per_vehicle else ring.run
        self._verifier = (Verifier(None, sender_keys=self._radio_keys) if self._per_vehicle
                          else Verifier(self._key) if self._key else None)
        self._egress_signers: dict[Addr, FrameSigner] = {}
        """Per-vehicle keys: each receiver's signer (its own radio key, link id LINK_SHIM)."""
        self._by_sysid: dict[int, Addr] = {}
        self._parser = new_parser()
        self._endpoints: dict[Addr, _Endpoint] = {}
        self._links: dict[tuple[Addr, Addr], _Link] = {}
        self._retired_links: list[tuple[int, int, _LinkStats]] = []
        self._out_links: dict[Addr, list[_Link]] = {}
        self._shared_queue = TxQueue(config.bandwidth)
        self._heap: list[list] = []
        """Pending deliveries due later: entries ``[due_s, counter, dst_addr, frame, kind, link]``
        (``frame`` None once delivered or evicted); ``_outbox`` holds those due now."""
        self._heap_counter = 0
        self._outbox: dict[Addr, list[list]] = defaultdict(list)
        self._pending_frames = 0
        self._pending_bytes = 0
        self._outbox_entries = 0
        self._space_air_bytes = 0
        self._evictable: list[deque] = [deque(), deque()]
        """Pending entries of kind STATE and OTHER in the order they were queued (oldest left),
        dead ones removed lazily: overload evicts from the left of the first, then the second."""
        self._evictable_live = [0, 0]
        self.dropped_overload: Counter = Counter()
        self._held: dict[tuple[Addr, int], _HeldImage] = {}
        self._last_expiry_s = -math.inf
        self.sim_time_s = 0.0
        """Latest simulation time seen in a state broadcast (LOCAL_POSITION_NED.time_boot_ms):
        the clock of ``serve(..., clock_mode="sim")``, so that latency and the bandwidth cap act
        in simulated time when the simulator runs faster (or slower) than real time."""
        self.garbage_unknown_source = 0  # datagrams from unregistered addresses with no valid frame
        self.garbage_reasons: Counter = Counter()
        self.ingest_errors = 0

    @staticmethod
    def _new_parser() -> mavlink2.MAVLink:
        p = mavlink2.MAVLink(None)
        p.robust_parsing = True  # bad frames come back as MAVLink_bad_data, not exceptions
        return p

    # ---- ingress -------------------------------------------------------------------------

    def ingest(self, datagram: bytes, addr: Addr, now_s: float) -> None:
        """Take one datagram from ``addr``; nothing it contains can make this raise."""
        ep = self._endpoints.get(addr)
        known = ep is not None
        if known:
            ep.datagrams += 1
            ep.bytes += len(datagram)
        if self._verifier is not None:  # signed air: signatures checked on raw frames, before parsing
            before = dict(self._verifier.refused)
            msgs, bad, truncated = verified_messages(self._parser, self._verifier, datagram)
            for reason, n in self._verifier.refused.items():
                for _ in range(n - before.get(reason, 0)):
                    self._count_bad(ep, reason)
        else:
            msgs, bad, truncated = parse_datagram(self._parser, datagram)  # whole frames only, nothing carried over
        if truncated:
            self._count_bad(ep, "truncated_frame")
        for _ in range(bad - truncated):
            self._count_bad(ep, "bad_frame")
        for msg in msgs:
            try:
                ep = self._handle(msg, addr, ep, now_s)
            except Exception:  # defensive: one bad message must never stop the air
                self.ingest_errors += 1
                self._count_bad(ep, "handler_error")
        if not known:
            if ep is None:  # nothing valid in it: a stranger's garbage, never an agent
                self.garbage_unknown_source += 1
            else:  # registered by this datagram
                ep.datagrams, ep.bytes = 1, len(datagram)

    def _count_bad(self, ep: _Endpoint | None, reason: str) -> None:
        (self.garbage_reasons if ep is None else ep.dropped)[reason] += 1

    def _handle(self, msg: Any, addr: Addr, ep: _Endpoint | None, now_s: float) -> _Endpoint | None:
        sysid = msg.get_srcSystem()
        if ep is None:
            ep = self._register(addr, sysid, now_s)
            if ep is None:
                return None
        elif ep.sysid != sysid:
            ep.dropped["sysid_changed"] += 1  # one address, one system id: the first one
            return ep
        ep.last_seen_s = now_s
        ep.frames += 1
        msgid = msg.get_msgId()
        if msgid in (_MSG_ENCAPSULATED_DATA, _MSG_HANDSHAKE) and sysid != self.config.leader_sysid:
            ep.dropped["not_leader"] += 1  # only the leader broadcasts payloads
            return ep
        frame = bytes(msg.get_msgbuf())
        if msgid == _MSG_ENCAPSULATED_DATA and self.config.channel.kind != "none":
            self._on_fragment(ep, msg, frame, now_s)
            return ep
        if msgid == _MSG_LOCAL_POSITION_NED:
            pos, vel = (float(msg.x), float(msg.y), float(msg.z)), (float(msg.vx), float(msg.vy), float(msg.vz))
            if not (all(math.isfinite(v) and abs(v) <= _MAX_POSITION_M for v in pos)
                    and all(math.isfinite(v) and abs(v) <= _MAX_SPEED_M_S for v in vel)):
                ep.dropped["bad_state"] += 1  # non-finite or absurd: never on air, never a clock
                return ep
            ep.pos_ned_m = pos
            self._advance_clock(ep, msg.time_boot_ms / 1000.0)
        elif msgid == _MSG_ENCAPSULATED_DATA:  # channel "none": still refuse malformed fragments
            try:
                parse_fragment(bytes(msg.data))
            except PayloadError as err:
                ep.dropped[err.reason] += 1
                return ep
        kind = (_STATE if msgid == _MSG_LOCAL_POSITION_NED
                else _PAYLOAD if msgid in (_MSG_ENCAPSULATED_DATA, _MSG_HANDSHAKE) else _OTHER)
        self._transmit(ep, frame, len(frame), now_s, kind)
        return ep

    def _register(self, addr: Addr, sysid: int, now_s: float) -> _Endpoint | None:
        """A new endpoint for ``addr`` under ``sysid``, or None (counted) if that is refused."""
        n = self.config.n_uavs
        if not (1 <= sysid <= (n or 250)):
            self.garbage_reasons["unknown_sysid"] += 1
            return None
        holder = self._endpoints.get(self._by_sysid.get(sysid))
        if holder is not None and now_s - holder.last_seen_s <= self.config.endpoint_timeout_s:
            self.garbage_reasons["sysid_taken"] += 1  # a live address already flies this id
            return None
        if holder is not None:
            self._remove([holder.addr])
        if len(self._endpoints) >= self.config.max_endpoints:
            self._expire(now_s)
            if len(self._endpoints) >= self.config.max_endpoints:
                self.garbage_reasons["endpoints_full"] += 1
                return None
        packer = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=0)
        if self._key:
            sign_outgoing(packer, self._key, LINK_SHIM)
        if self._per_vehicle:  # re-framed fragments go out unsigned here, signed per receiver at egress
            self._egress_signers[addr] = FrameSigner(self._radio_keys[sysid], LINK_SHIM)
        ep = _Endpoint(addr=addr, sysid=sysid, last_seen_s=now_s, packer=packer)
        if self.config.bandwidth.medium == "per_sender":
            ep.queue = TxQueue(self.config.bandwidth)
        self._endpoints[addr] = ep
        self._by_sysid[sysid] = addr
        self._add_links(ep)
        return ep

    def _new_link(self, src: _Endpoint, dst: _Endpoint) -> _Link:
        # one stream per (sender, receiver, purpose): reproducible per link
        ss = np.random.SeedSequence([self.config.seed, src.sysid, dst.sysid])
        r_loss, r_lat, r_chan = (np.random.default_rng(s) for s in ss.spawn(3))
        link = _Link(src, dst, LossModel(self.config.loss, r_loss), LatencyModel(self.config.latency, r_lat), r_chan)
        self._links[(src.addr, dst.addr)] = link
        return link

    def _add_links(self, ep: _Endpoint) -> None:
        """Links from and to a newcomer only: O(N) per registration, not a rebuild of all pairs."""
        out = []
        for other in self._endpoints.values():
            if other is ep:
                continue
            out.append(self._new_link(ep, other))
            self._out_links.setdefault(other.addr, []).append(self._new_link(other, ep))
        self._out_links[ep.addr] = out

    def _remove(self, gone: list[Addr]) -> None:
        gone_set = set(gone)
        for a in gone:
            ep = self._endpoints.pop(a)
            if self._by_sysid.get(ep.sysid) == a:
                del self._by_sysid[ep.sysid]
            self._out_links.pop(a, None)
            self._egress_signers.pop(a, None)
        for a in self._out_links:
            self._out_links[a] = [l for l in self._out_links[a] if l.dst.addr not in gone_set]
        for key in [k for k in self._links if k[0] in gone_set or k[1] in gone_set]:
            link = self._links.pop(key)
            self._retired_links.append((link.src.sysid, link.dst.sysid, link.stats))
        del self._retired_links[:-1024]  # bounded: statistics of the last links gone

    def _advance_clock(self, ep: _Endpoint, t_s: float) -> None:
        """The sender's clock moves only forward, by at most max_clock_step_s per state; the sim
        clock is the median of the live senders' clocks and never goes back."""
        if not math.isfinite(t_s):
            return
        if ep.clock_s is None:
            ep.clock_s = t_s
        elif t_s > ep.clock_s:
            ep.clock_s = min(t_s, ep.clock_s + self.config.max_clock_step_s)
        clocks = sorted(e.clock_s for e in self._endpoints.values() if e.clock_s is not None)
        median = clocks[(len(clocks) - 1) // 2]  # the lower median: a single sender cannot lead
        self.sim_time_s = max(self.sim_time_s, median)

    # ---- payload fragments -----------------------------------------------------------------

    def _on_fragment(self, ep: _Endpoint, msg: Any, frame: bytes, now_s: float) -> None:
        try:
            frag = parse_fragment(bytes(msg.data))
        except PayloadError as err:
            ep.dropped[err.reason] += 1
            return
        released = ep.released.get(frag.image_id, False)
        if isinstance(frag, HeaderFragment) and released and released != frag.header:
            del ep.released[frag.image_id]  # a new image under an old id: the sender restarted
            released = False
        if released is not False and isinstance(frag, DataFragment):
            ep.dropped["stale"] += 1
            return
        key = (ep.addr, frag.image_id)
        held = self._held.get(key)
        if isinstance(frag, HeaderFragment):
            if held is None and released is False:
                held = self._held[key] = _HeldImage(first_s=now_s)
            if held is not None:
                if held.header is None:
                    held.header = frag.header
                elif held.header != frag.header:
                    ep.dropped["header_conflict"] += 1
                    return
            self._transmit(ep, frame, len(frame), now_s, _PAYLOAD)  # headers cross unchanged
        else:
            if held is None:
                held = self._held[key] = _HeldImage(first_s=now_s)
            if frag.index in held.data:
                ep.dropped["duplicate"] += 1
                return
            if len(held.data) >= 4096:
                ep.dropped["no_header_overflow"] += 1
                return
            hdr = msg.get_header()
            held.data[frag.index] = (hdr.seq, msg.seqnr, msg.get_srcComponent(), frag)
            held.frame_bytes[frag.index] = len(frame)
        if held is not None and held.header is not None and len(held.data) >= held.header.n_fragments:
            self._release(key, now_s)

    def _release(self, key: tuple[Addr, int], now_s: float) -> None:
        held = self._held.pop(key)
        ep = self._endpoints.get(key[0])
        if ep is None:
            return
        h = held.header
        ep.released[key[1]] = h
        while len(ep.released) > 64:
            ep.released.popitem(last=False)
        if h is None:
            ep.dropped["no_header"] += len(held.data)
            return
        good = []
        for index in sorted(held.data):
            frag = held.data[index][3]
            if index >= h.n_fragments:
                ep.dropped["bad_index"] += 1
                continue
            start, stop = fragment_symbol_range(index, h.symbol_count, h.bits_per_symbol)
            if len(frag.body) != ((stop - start) * h.bits_per_symbol + 7) // 8:
                ep.dropped["bad_length"] += 1
                continue
            good.append((index, start, stop))
        if not good:
            return
        codes = np.concatenate([unpack_codes(held.data[i][3].body, h.bits_per_symbol, b - a)
                                for i, a, b in good])
        per_receiver = self._channel_per_receiver(ep, h, codes)
        offsets = np.cumsum([0] + [b - a for _, a, b in good])
        for k, (index, _, _) in enumerate(good):
            seq, seqnr, compid, _frag = held.data[index]
            frames = {}
            for dst_addr, rx_codes in per_receiver.items():
                body = pack_codes(rx_codes[offsets[k]:offsets[k + 1]], h.bits_per_symbol)
                ep.packer.seq, ep.packer.srcComponent = seq, compid
                frames[dst_addr] = encapsulated_frame(
                    ep.packer, seqnr, build_data_fragment(h.image_id, index, body))
            self._transmit(ep, frames, held.frame_bytes[index], now_s, _PAYLOAD)

    def _channel_per_receiver(self, ep: _Endpoint, h: PayloadHeader,
                              codes: np.ndarray) -> dict[Addr, np.ndarray]:
        from comms.channel import apply_channel_np, complex_to_real, real_to_complex
        from comms.quantize import dequantize, quantize

        z = real_to_complex(dequantize(codes, h.bits_per_symbol, h.scale))
        out = {}
        for link in self._out_links.get(ep.addr, []):
            distance_m = None
            if link.src.pos_ned_m is not None and link.dst.pos_ned_m is not None:
                distance_m = math.dist(link.src.pos_ned_m, link.dst.pos_ned_m)
            snr_db, modelled = self.config.snr.link_snr_db(receiver_sysid=link.dst.sysid,
                                                           distance_m=distance_m)
            y, fade = apply_channel_np(z, kind=self.config.channel.kind, snr_db=snr_db,
                                       rng=link.channel_rng, csi=self.config.channel.csi)
            out[link.dst.addr] = quantize(complex_to_real(y), h.bits_per_symbol, h.scale)
            s = link.stats
            s.images_noised += 1
            s.snr_db_sum += snr_db
            s.snr_db_last = snr_db
            s.snr_fallbacks += not modelled
            s.fade_db_sum += 10.0 * math.log10(max(abs(fade) ** 2, 1e-30))
        return out

    # ---- the air -------------------------------------------------------------------------

    def _fair_share_ok(self, ep: _Endpoint, air_bytes: int, now_s: float,
                       among: list[_Endpoint] | None = None) -> bool:
        """Whether ``ep`` may queue another frame on the shared air (module docstring): the
        leader may hold half the queue, the other live senders share the other half equally;
        a sender alone on the air may use the whole queue."""
        limit = self.config.bandwidth.queue_limit_bytes
        leader_live, others, others_bytes = False, 0, 0
        for e in self._endpoints.values() if among is None else among:
            while e.in_air and e.in_air[0][0] <= now_s:
                e.in_air_bytes -= e.in_air.popleft()[1]
            if e.sysid == self.config.leader_sysid:
                leader_live = leader_live or now_s - e.last_seen_s <= 1.0 or e is ep
            else:
                others += e is ep or now_s - e.last_seen_s <= 1.0
                others_bytes += e.in_air_bytes
        if ep.sysid == self.config.leader_sysid:
            return ep.in_air_bytes + air_bytes <= (limit / 2 if others else limit)
        pool = limit / 2 if leader_live else limit
        return ep.in_air_bytes + air_bytes <= pool / max(others, 1) and others_bytes + air_bytes <= pool

    def _transmit(self, ep: _Endpoint, frames: bytes | Mapping[Addr, bytes], air_bytes: int,
                  now_s: float, kind: int = _OTHER) -> None:
        if self.config.space.range_m > 0 and ep.queue is None:
            self._transmit_space(ep, frames, air_bytes, now_s, kind)
            return
        queue = ep.queue or self._shared_queue
        links = self._out_links.get(ep.addr, [])
        shared_air = ep.queue is None and self.config.bandwidth.rate_bps > 0
        if shared_air and not self._fair_share_ok(ep, air_bytes, now_s):
            cfg = self.config.bandwidth
            full = queue.backlog_bytes(now_s) + cfg.air_bytes(air_bytes) > cfg.queue_limit_bytes
            ep.dropped["queue_full" if full else "air_share"] += 1
            for link in links:
                link.stats.drops_queue += 1
            return
        sent_s = queue.admit(now_s, air_bytes)
        if sent_s is not None and shared_air:
            ep.in_air.append((sent_s, air_bytes))
            ep.in_air_bytes += air_bytes
        if sent_s is None:
            ep.dropped["queue_full"] += 1
            for link in links:
                link.stats.drops_queue += 1
            return
        shared = frames if isinstance(frames, bytes) else None
        for link in links:
            if link.loss.lost():
                link.stats.drops_loss += 1
                continue
            data = shared if shared is not None else frames.get(link.dst.addr)
            if data is None:  # a receiver that joined between hold and release
                continue
            self._schedule(link, data, link.latency.delivery_s(sent_s), now_s, kind)
        if len(self._heap) + self._outbox_entries > 2 * self._pending_frames + 4096:
            self._compact()

    def _schedule(self, link: _Link, data: bytes, t: float, now_s: float, kind: int) -> list | None:
        """Queue one delivery of ``data`` over ``link`` at ``t``; the entry, or None if overload
        refused it (counted)."""
        if not self._make_room(len(data), kind):
            self._count_overload(link, kind)  # only payload behind payload, or a full queue of it
            return None
        link.stats.packets += 1
        link.stats.bytes += len(data)
        self._heap_counter += 1
        entry = [t, self._heap_counter, link.dst.addr, data, kind, link]
        self._pending_frames += 1
        self._pending_bytes += len(data)
        if kind != _PAYLOAD:
            self._evictable[kind].append(entry)
            self._evictable_live[kind] += 1
        if t <= now_s:
            self._outbox[link.dst.addr].append(entry)
            self._outbox_entries += 1
        else:
            heapq.heappush(self._heap, entry)
        return entry

    # ---- space: range-limited reception, spatial reuse, relay ----------------------------

    def _in_range(self, a: _Endpoint, b: _Endpoint) -> bool:
        """Whether b hears a (and a's frames occupy the air at b); unknown positions: yes."""
        if a.pos_ned_m is None or b.pos_ned_m is None:
            return True
        return math.dist(a.pos_ned_m, b.pos_ned_m) <= self.config.space.range_m

    def _air_slot(self, ep: _Endpoint, near: list[_Endpoint], air_bytes: int,
                  not_before_s: float, now_s: float) -> tuple[float, float] | None:
        """Carrier sense: ``ep`` sends when the air at its place is free; the frame occupies the air
        of every endpoint in range until it ends. (start, end), or None when ``ep``'s buffer is full."""
        cfg = self.config.bandwidth
        size = cfg.air_bytes(air_bytes)
        start = max(not_before_s, ep.air_busy_until_s)
        if cfg.rate_bps > 0:
            if (start - now_s) * cfg.rate_bps / 8.0 + size > cfg.queue_limit_bytes + 1e-9:
                return None
            end = start + size * 8.0 / cfg.rate_bps
        else:
            end = start
        self._space_air_bytes += size
        for e in near:
            e.air_busy_until_s = max(e.air_busy_until_s, end)
            e.air_busy_s += end - start
        ep.air_busy_until_s = max(ep.air_busy_until_s, end)
        ep.air_busy_s += end - start
        return start, end

    def _hear(self, link: _Link, radio: _Link, frames: bytes | Mapping[Addr, bytes], start: float,
              end: float, now_s: float, kind: int) -> bool:
        """One receiver (``radio.dst``) hears a frame sent over ``radio`` in [start, end): lost when
        it overlaps another frame at that receiver from a sender ``radio.src`` could not hear (a
        hidden terminal: both copies are lost), or to the link's loss; else delivered after the
        link's latency. ``link`` is the (original sender, receiver) link that counts it and whose
        frame this receiver gets (the two differ for relayed copies)."""
        dst = radio.dst
        if start < dst.rx_until_s and end > dst.rx_start_s and dst.rx_from != radio.src.sysid:
            link.stats.drops_collision += 1
            other = dst.rx_entry
            if other is not None and other[3] is not None:  # the frame it collided with is lost too
                self._pending_frames -= 1
                self._pending_bytes -= len(other[3])
                if other[4] != _PAYLOAD:
                    self._evictable_live[other[4]] -= 1
                other[3] = None
                other[5].stats.packets -= 1
                other[5].stats.drops_collision += 1
            dst.rx_entry = None
            dst.rx_start_s, dst.rx_until_s = min(dst.rx_start_s, start), max(dst.rx_until_s, end)
            return False
        dst.rx_start_s, dst.rx_until_s, dst.rx_from, dst.rx_entry = start, end, radio.src.sysid, None
        if radio.loss.lost():
            link.stats.drops_loss += 1
            return False
        data = frames if isinstance(frames, bytes) else frames.get(dst.addr)
        if data is None:
            return False
        dst.rx_entry = self._schedule(link, data, radio.latency.delivery_s(end), now_s, kind)
        return dst.rx_entry is not None

    def _transmit_space(self, ep: _Endpoint, frames: bytes | Mapping[Addr, bytes], air_bytes: int,
                        now_s: float, kind: int) -> None:
        """The air with space in it (``space.range_m`` > 0, comms/RADIO.md): heard only in range,
        air occupied only there, and the leader's payload relayed to those out of its range."""
        links = self._out_links.get(ep.addr, [])
        near = [l.dst for l in links if self._in_range(ep, l.dst)]
        if self.config.bandwidth.rate_bps > 0 and not self._fair_share_ok(ep, air_bytes, now_s, among=near + [ep]):
            ep.dropped["air_share"] += 1
            for link in links:
                link.stats.drops_queue += 1
            return
        slot = self._air_slot(ep, near, air_bytes, now_s, now_s)
        if slot is None:
            ep.dropped["queue_full"] += 1
            for link in links:
                link.stats.drops_queue += 1
            return
        start, end = slot
        if self.config.bandwidth.rate_bps > 0:
            ep.in_air.append((end, air_bytes))
            ep.in_air_bytes += air_bytes
        near_set = {e.addr for e in near}
        heard: dict[Addr, float] = {}
        for link in links:
            if link.dst.addr not in near_set:
                link.stats.out_of_range += 1
            elif self._hear(link, link, frames, start, end, now_s, kind):
                heard[link.dst.addr] = end
        if kind == _PAYLOAD and ep.sysid == self.config.leader_sysid and self.config.space.relay_hops > 0:
            self._relay(ep, links, frames, air_bytes, heard, now_s)
        if len(self._heap) + self._outbox_entries > 2 * self._pending_frames + 4096:
            self._compact()

    def _relay(self, leader: _Endpoint, links: list[_Link], frames: bytes | Mapping[Addr, bytes],
               air_bytes: int, heard: dict[Addr, float], now_s: float) -> None:
        """Followers re-broadcast one leader payload frame so that it reaches those that did not hear
        it (out of range, lost, collided): greedily, the follower that heard it and is in range of
        most of the rest sends it once, up to ``space.relay_hops`` relays from the leader. Every
        UAV knows its neighbours' positions from their states, so each can run the same rule."""
        by_addr = {l.dst.addr: l for l in links}
        hops = {a: 1 for a in heard}
        missing = [l.dst for l in links if l.dst.addr not in heard]
        sent: set[Addr] = set()
        while missing:
            best, cover = None, []
            for a, h in hops.items():
                if a in sent or h > self.config.space.relay_hops or a not in self._endpoints:
                    continue
                relay = self._endpoints[a]
                c = [m for m in missing if self._in_range(relay, m)]
                if len(c) > len(cover):
                    best, cover = relay, c
            if best is None:
                break
            sent.add(best.addr)
            near = [l.dst for l in self._out_links.get(best.addr, []) if self._in_range(best, l.dst)]
            slot = self._air_slot(best, near, air_bytes, heard[best.addr], now_s)
            if slot is None:
                best.dropped["relay_queue_full"] += 1
                continue
            best.relayed += 1
            for m in cover:
                radio = self._links.get((best.addr, m.addr))
                link = by_addr[m.addr]
                if radio is not None and self._hear(link, radio, frames, *slot, now_s, _PAYLOAD):
                    link.stats.relayed += 1
                    heard[m.addr], hops[m.addr] = slot[1], hops[best.addr] + 1
            missing = [m for m in missing if m.addr not in heard]
        for m in missing:
            by_addr[m.addr].stats.unreached += 1

    def _compact(self) -> None:
        """Forget evicted entries (the heap keeps them until their due time otherwise), so that
        memory follows the live pending deliveries, not the traffic offered."""
        self._heap = [e for e in self._heap if e[3] is not None]
        heapq.heapify(self._heap)
        for addr in list(self._outbox):
            self._outbox[addr] = [e for e in self._outbox[addr] if e[3] is not None]
        self._outbox_entries = sum(map(len, self._outbox.values()))
        for k in (_STATE, _OTHER):
            self._evictable[k] = deque(e for e in self._evictable[k] if e[3] is not None)

    # ---- bounded pending deliveries ------------------------------------------------------

    def _make_room(self, size: int, kind: int) -> bool:
        """Evict pending deliveries until one more frame of ``size`` bytes fits both caps
        (``max_pending_frames``, ``max_pending_bytes``): the stalest state first, then the
        oldest other non-payload frame; False when only payload is left to evict (then the
        new frame is dropped, never an older payload fragment or state of the other kind)."""
        cfg = self.config
        while (self._pending_frames + 1 > cfg.max_pending_frames
               or self._pending_bytes + size > cfg.max_pending_bytes):
            if not self._evict_one():
                return False
        return True

    def _evict_one(self) -> bool:
        for k in (_STATE, _OTHER):
            q = self._evictable[k]
            while q:
                entry = q.popleft()
                if entry[3] is None:
                    continue  # delivered already
                self._pending_frames -= 1
                self._pending_bytes -= len(entry[3])
                self._evictable_live[k] -= 1
                entry[3] = None  # the heap / outbox skips it
                self._count_overload(entry[5], k)
                return True
        return False

    def _count_overload(self, link: _Link, kind: int) -> None:
        name = _KIND_NAMES[kind]
        link.src.dropped[name] += 1
        link.stats.drops_overload += 1
        self.dropped_overload[name] += 1

    def _delivered(self, entry: list) -> bytes | None:
        """Take an entry's frame for sending (None if it was evicted); keeps the counts."""
        data = entry[3]
        if data is None:
            return None
        entry[3] = None
        self._pending_frames -= 1
        self._pending_bytes -= len(data)
        kind = entry[4]
        if kind != _PAYLOAD:
            self._evictable_live[kind] -= 1
            q = self._evictable[kind]
            if len(q) > 2 * self._evictable_live[kind] + 1024:  # drop delivered entries in bulk
                self._evictable[kind] = deque(e for e in q if e[3] is not None)
        return data

    # ---- egress --------------------------------------------------------------------------

    def next_deadline_s(self) -> float | None:
        """When :meth:`poll_due` next has work (a delivery or a held image's timeout)."""
        times = [self._heap[0][0]] if self._heap else []
        if self._held:
            times.append(min(h.first_s for h in self._held.values()) + self.config.image_hold_s)
        return min(times) if times else None

    def poll_due(self, now_s: float) -> list[tuple[Addr, bytes]]:
        """Datagrams to send now, frames to one agent coalesced up to ``max_datagram_bytes``."""
        for key in [k for k, h in self._held.items()
                    if now_s - h.first_s >= self.config.image_hold_s]:
            self._release(key, now_s)
        heap, outbox = self._heap, self._outbox
        while heap and heap[0][0] <= now_s:
            entry = heapq.heappop(heap)
            if entry[3] is not None:  # evicted under overload: gone
                outbox[entry[2]].append(entry)
                self._outbox_entries += 1
        if now_s - self._last_expiry_s >= 1.0:
            self._expire(now_s)
        if not outbox:
            return []
        out = []
        limit = self.config.max_datagram_bytes
        for addr, entries in outbox.items():
            frames = [f for f in map(self._delivered, entries) if f is not None]
            if addr not in self._endpoints or not frames:
                continue
            signer = self._egress_signers.get(addr)
            if signer is not None:  # per-vehicle keys: the receiver's own key, in delivery order
                frames = [signer.sign(f, resign=True) for f in frames]
            buf, size = [], 0
            for f in frames:
                if size + len(f) > limit and buf:
                    out.append((addr, b"".join(buf)))
                    buf, size = [], 0
                buf.append(f)
                size += len(f)
            if buf:
                out.append((addr, b"".join(buf)))
        outbox.clear()
        self._outbox_entries = 0
        return out

    def _expire(self, now_s: float) -> None:
        self._last_expiry_s = now_s
        gone = [a for a, ep in self._endpoints.items()
                if now_s - ep.last_seen_s > self.config.endpoint_timeout_s]
        if gone:
            self._remove(gone)

    # ---- statistics ----------------------------------------------------------------------

    def stats(self) -> dict:
        """Plain-data statistics: per endpoint (what it sent and what was refused) and per
        link (``packets``/``bytes`` scheduled for delivery after loss, drops, SNR applied)."""
        links = [{"src": l.src.sysid, "dst": l.dst.sysid, **l.stats.as_dict()}
                 for l in self._links.values()]
        for l in links:  # per-link delivery: copies scheduled over copies offered to the link
            offered = (l["packets"] + l["drops_loss"] + l["drops_queue"] + l["drops_overload"]
                       + l["drops_collision"] + l["out_of_range"] - l["relayed"])
            l["delivery"] = round(l["packets"] / offered, 4) if offered else None
        links += [{"src": s, "dst": d, "retired": True, **st.as_dict()}
                  for s, d, st in self._retired_links]
        endpoints = [{"sysid": ep.sysid, "addr": f"{ep.addr[0]}:{ep.addr[1]}",
                      "datagrams": ep.datagrams, "frames": ep.frames, "bytes": ep.bytes,
                      "dropped": dict(ep.dropped), "relayed": ep.relayed,
                      "air_busy_s": round(ep.air_busy_s, 4)} for ep in self._endpoints.values()]
        return {"endpoints": endpoints, "links": links, "signing": self._verifier is not None, "per_vehicle_keys": self._per_vehicle,
                "signing_counters": self._verifier.counters() if self._verifier else None,
                "garbage_unknown_source": self.garbage_unknown_source,
                "garbage_reasons": dict(self.garbage_reasons),
                "ingest_errors": self.ingest_errors,
                "air_bytes": self._shared_queue.sent_bytes + self._space_air_bytes + sum(
                    ep.queue.sent_bytes for ep in self._endpoints.values() if ep.queue),
                "held_images": len(self._held), "queued_deliveries": self._pending_frames,
                "pending_bytes": self._pending_bytes, "dropped_overload": dict(self.dropped_overload)}
