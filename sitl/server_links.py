"""The simulator's per-vehicle UDP links (a mixin of :class:`sitl.server.SimServer`): its peer
table, signing of what leaves, receiving and verifying datagrams, sender authorisation, handing
the messages to the vehicle and routing its replies (acknowledgements to the asking peer, the
rest to every peer)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from comms.radio.datagram import pack_datagrams, parse_datagram
from comms.radio.signing import verified_messages

from .authorise import sender_allowed

__all__ = ["LinksMixin"]

_MAX_PEERS = 16
"""Peers per vehicle link; a new address is taken only while there is room (live peers are
never evicted: a flood from many ports must not cut the ground station off)."""
_PEER_TIMEOUT_S = 10.0
# replies that belong to the link a request came from (COMMAND_ACK, TIMESYNC, FTP): never
# broadcast, so a station does not receive acknowledgements for commands it never sent
_REPLY_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_ACK, mavlink.MAVLINK_MSG_ID_TIMESYNC,
                            mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL})
_SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED


@dataclass
class _Peer:
    last_seen_wall_s: float


class LinksMixin:
    """Sending and receiving on :class:`sitl.server.SimServer`'s sockets, whose state it uses."""

    def _send(self, i: int, bufs: list[bytes], now_wall_s: float, *, pack: bool = True) -> None:
        """``bufs`` to every live peer of vehicle ``i``; ``pack``: several frames to a datagram."""
        if not bufs:
            return
        peers = self.peers[i]
        for addr in [a for a, p in peers.items() if now_wall_s - p.last_seen_wall_s > _PEER_TIMEOUT_S]:
            del peers[addr]
        if not peers:
            return
        wire = self._wire(i, bufs, pack=pack)  # once, in sending order: every peer gets the same stream
        for addr in list(peers):
            self._sendto(i, wire, addr)

    def _wire(self, i: int, bufs: list[bytes], *, pack: bool = True) -> list[bytes]:
        """``bufs`` as they leave: each frame signed (in this order), then packed into datagrams."""
        signer = self.signers[i]
        if signer is not None:
            bufs = [signer.sign(b) for b in bufs]
        self.stats.frames_out += len(bufs)
        return pack_datagrams(bufs, self.cfg.datagram_bytes) if pack else bufs

    def _send_to(self, i: int, bufs: list[bytes], addr) -> None:
        """``bufs`` to one peer only (the replies to its request)."""
        if bufs:
            self._sendto(i, self._wire(i, bufs), addr)

    def _sendto(self, i: int, wire: list[bytes], addr) -> None:
        sock = self.socks[i]
        for b in wire:
            try:
                sock.sendto(b, addr)
                self.stats.datagrams_out += 1
            except (BlockingIOError, ConnectionRefusedError, OSError):
                pass  # a full buffer or a vanished peer must not stop the simulator

    def _peer(self, i: int, addr, now: float) -> _Peer | None:
        """The peer for ``addr``, created if there is room; None (counted) if the table is full
        of live peers. Only called for a datagram that held a valid, authorised frame."""
        peers = self.peers[i]
        peer = peers.get(addr)
        if peer is not None:
            return peer
        if len(peers) >= _MAX_PEERS:
            for a in [a for a, p in peers.items() if now - p.last_seen_wall_s > _PEER_TIMEOUT_S]:
                del peers[a]
            if len(peers) >= _MAX_PEERS:
                self.security[i]["peers_refused"] += 1
                return None
        peer = peers[addr] = _Peer(now)
        return peer

    def poll(self, timeout_s: float) -> None:
        """Receive and handle every datagram that arrives within ``timeout_s``."""
        for key, _ in self.sel.select(max(timeout_s, 0.0)):
            i = key.data
            sock = key.fileobj
            for _ in range(256):  # bounded, so one flooded link cannot starve the clock
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self._datagram(i, data, addr)

    def _datagram(self, i: int, data: bytes, addr) -> None:
        now = time.monotonic()
        self.stats.datagrams_in += 1
        v = self.vehicles[i]
        verifier, sec = self.verifiers[i], self.security[i]
        if verifier is not None:  # signature and timestamp checked on the raw frames, before parsing
            before = dict(verifier.refused)
            msgs, bad, _ = verified_messages(self.parser, verifier, data)
            for k, n in verifier.refused.items():
                if n != before.get(k, 0):
                    sec[k] += n - before.get(k, 0)
        else:
            msgs, bad, _ = parse_datagram(self.parser, data)
        if bad or not msgs:
            self.stats.bad_datagrams += 1
            v.counters.bad_datagrams += 1
        good = []
        enforce = v.flavour.name == "ardupilot" and v.cfg.sysid_enforce >= 0.5
        for m in msgs:
            if m.get_srcSystem() == v.cfg.sysid:  # our own companion: count sequence gaps (lost frames)
                comp, seq = m.get_srcComponent(), m.get_seq()
                last = self.companion_seq[i].get(comp)
                if last is not None and (seq - last - 1) % 256:
                    sec["companion_seq_lost"] += (seq - last - 1) % 256
                self.companion_seq[i][comp] = seq
            if not sender_allowed(own_sysid=v.cfg.sysid, enforce=enforce, gcs_sysid=int(v.cfg.gcs_sysid), msg=m):
                sec["sysid_refused"] += 1
                continue
            good.append(m)
        if not good:
            return  # garbage, forgeries and refused senders keep neither the link nor the lockstep alive
        peer = self._peer(i, addr, now)
        if peer is None:
            return
        peer.last_seen_wall_s = now
        for m in good:
            if m.get_msgId() == _SETPOINT_ID:
                self._answered(i, int(m.time_boot_ms), now)
        kin = self.kin(i)
        out: list[bytes] = []
        for m in good:
            mode = v.mode
            try:
                out += v.handle(m, self.t_sim_s, now, kin)
            except Exception as e:  # a malformed field must never take the simulator down
                v.counters.bad_datagrams += 1
                self.stats.extra["handler_errors"] = self.stats.extra.get("handler_errors", 0) + 1
                self.stats.extra["last_handler_error"] = f"{m.get_type()}: {e!r}"
            if v.mode != mode and self.truth:  # who changed the mode: the truth log's record of take-overs
                self.mode_changes.append([i, round(self.t_sim_s, 3), v.mode, m.get_srcSystem(), m.get_srcComponent()])
        self.answered[i] = True
        replies = [b for b in out if _msg_id(b) in _REPLY_MSG_IDS]
        self._send_to(i, replies, addr)  # acknowledgements go back on the link the request came from
        self._send(i, [b for b in out if _msg_id(b) not in _REPLY_MSG_IDS], now)


def _msg_id(frame: bytes) -> int:
    """Message id of one packed MAVLink 2 frame (our own output: always v2)."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16) if len(frame) > 9 and frame[0] == 0xFD else -1
