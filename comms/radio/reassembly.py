"""Reassembly of payload fragments into images with erasures, tolerant of a lossy radio.

Owns the receiver side of :mod:`comms.radio.framing`: fragments arrive lost, duplicated,
reordered, interleaved across images and senders, late (stale) or corrupt. Each image is
delivered at most once, as a :class:`ReceivedPayload` holding the codes it got, a mask of
the symbols that arrived, and dequantised values with erased symbols set to 0 (the
decoder's neutral input). Delivery happens when every data fragment is in, or when the image
times out (``timeout_s`` after its first fragment), or when too many images are in flight.
Nothing here raises on bad input: every refusal increments a counter in
:class:`ReassemblyStats`.

Pure: time comes in as ``now_s`` (any monotonic clock, wall or simulated).
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass, field

import numpy as np

from comms.radio.framing import (DataFragment, HeaderFragment, fragment_symbol_range, parse_fragment)
from comms.radio.payload import PayloadError, PayloadHeader, unpack_codes

__all__ = [
    "ReassemblyConfig",
    "ReceivedPayload",
    "ReassemblyStats",
    "Reassembler",
    "serial_diff",
]


@dataclass(frozen=True)
class ReassemblyConfig:
    """How long and how much a receiver waits for the fragments of an image."""

    timeout_s: float = 1.0
    """Deliver (with erasures) this long after an image's first fragment; at 57.6 kbit/s a
    1 kB image takes ~0.2 s on air, so 1 s leaves room for queueing."""
    max_images_in_flight: int = 4
    """Per sender; a newer image beyond this flushes the oldest (delivered partial)."""
    restart_gap: int = 256
    """An image id this far *behind* the newest one means the sender restarted its count."""
    recent_window: int = 64
    """Delivered image ids remembered per sender, to recognise late duplicates as stale."""
    max_fragments_before_header: int = 256
    """Data fragments held for an image whose header has not arrived yet (memory bound)."""
    max_symbol_count: int = 1 << 16
    """Largest image a header may announce (real values). An image is assembled into arrays of
    its announced size (codes, mask and values, ~12 bytes a symbol): the format's own limit
    (2^24) let one forged header cost ~200 MB at delivery (found by tests/fuzz_cov). Ours send
    1024 (2304 at the paper's 1152 channel uses); 65536 leaves 28x room."""

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        for name in ("max_images_in_flight", "restart_gap", "recent_window",
                     "max_fragments_before_header", "max_symbol_count"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class ReceivedPayload:
    """One image as a receiver got it.

    ``codes`` are the received codes (0 where erased), ``received_mask`` is True where the
    symbol arrived, ``values`` the dequantised reals with erasures set to 0.0 (float32).
    """

    source_sysid: int
    header: PayloadHeader
    codes: np.ndarray
    received_mask: np.ndarray
    values: np.ndarray
    fragments_received: int
    first_fragment_s: float
    delivered_s: float

    @property
    def complete(self) -> bool:
        return self.fragments_received == self.header.n_fragments

    @property
    def erased_symbols(self) -> int:
        return int(self.received_mask.size - np.count_nonzero(self.received_mask))


@dataclass
class ReassemblyStats:
    """Counters; ``dropped`` is keyed by reason (``bad_fragment_crc``, ``stale``, ...)."""

    fragments: int = 0
    duplicates: int = 0
    images_complete: int = 0
    images_partial: int = 0
    images_lost_header: int = 0
    fragments_erased: int = 0
    dropped: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "dropped"}
        d["dropped"] = dict(self.dropped)
        return d


def serial_diff(a: int, b: int) -> int:
    """``a - b`` for 16-bit ids that wrap (RFC 1982 serial arithmetic): in -32768..32767."""
    return ((a - b + 0x8000) & 0xFFFF) - 0x8000


@dataclass
class _Image:
    first_s: float
    header: PayloadHeader | None = None
    bodies: dict[int, bytes] = field(default_factory=dict)


@dataclass
class _Source:
    newest_id: int | None = None
    images: OrderedDict = field(default_factory=OrderedDict)  # image_id -> _Image, by arrival
    # delivered or expired ids -> their header (None if it never came), oldest first
    recent: OrderedDict = field(default_factory=OrderedDict)


class Reassembler:
    """Turn fragments from any number of senders into :class:`ReceivedPayload` objects."""

    def __init__(self, config: ReassemblyConfig = ReassemblyConfig()) -> None:
        self.config = config
        self.stats = ReassemblyStats()
        self._sources: dict[int, _Source] = {}

    def push(self, source_sysid: int, data: bytes, now_s: float) -> list[ReceivedPayload]:
        """Feed one ENCAPSULATED_DATA ``data`` field; returns images this completed or evicted."""
        self.stats.fragments += 1
        try:
            frag = parse_fragment(data)
        except PayloadError as err:
            self.stats.dropped[err.reason] += 1
            return []
        if isinstance(frag, HeaderFragment) and frag.header.symbol_count > self.config.max_symbol_count:
            self.stats.dropped["oversize_header"] += 1  # bounded memory: never assembled
            return []
        src = self._sources.setdefault(source_sysid, _Source())
        out: list[ReceivedPayload] = []
        image_id = frag.image_id
        behind = 0 if src.newest_id is None else -serial_diff(image_id, src.newest_id)
        restarted = (isinstance(frag, HeaderFragment) and src.recent.get(image_id) is not None
                     and src.recent[image_id] != frag.header)
        if behind > self.config.restart_gap or restarted:
            # far behind the newest id, or a new header under a delivered id: the sender
            # restarted its count; flush what we hold and start afresh
            out.extend(self._flush_source(source_sysid, src, now_s))
            src.recent.clear()
            src.newest_id, behind = None, 0
        if image_id in src.recent or (image_id not in src.images
                                      and behind > self.config.max_images_in_flight):
            # delivered or expired already, or too old to open: a late straggler
            self.stats.dropped["stale"] += 1
            return out
        if src.newest_id is None or serial_diff(image_id, src.newest_id) > 0:
            src.newest_id = image_id
        img = src.images.get(image_id)
        if img is None:
            img = src.images[image_id] = _Image(first_s=now_s)
            while len(src.images) > self.config.max_images_in_flight:
                old_id = next(iter(src.images))
                out.extend(self._finish(source_sysid, src, old_id, now_s))
        if isinstance(frag, HeaderFragment):
            if img.header is None:
                self._drop_misfits(img, frag.header)
                img.header = frag.header
            elif img.header != frag.header:
                # the same id with another header: corrupt beyond the CRCs, or a restart
                self.stats.dropped["header_conflict"] += 1
                return out
            else:
                self.stats.duplicates += 1
        else:
            if frag.index in img.bodies:
                self.stats.duplicates += 1
                return out
            if img.header is not None and not self._body_fits(img.header, frag):
                return out
            if img.header is None and len(img.bodies) >= self.config.max_fragments_before_header:
                # bounded memory when a flood of data arrives for a header we never get
                self.stats.dropped["no_header_overflow"] += 1
                return out
            img.bodies[frag.index] = frag.body
        if img.header is not None and len(img.bodies) == img.header.n_fragments:
            out.extend(self._finish(source_sysid, src, image_id, now_s))
        return out

    def poll(self, now_s: float) -> list[ReceivedPayload]:
        """Deliver images whose ``timeout_s`` has passed (call it from the receive loop)."""
        out: list[ReceivedPayload] = []
        for sysid, src in self._sources.items():
            expired = [i for i, img in src.images.items()
                       if now_s - img.first_s >= self.config.timeout_s]
            for image_id in expired:
                out.extend(self._finish(sysid, src, image_id, now_s))
        return out

    def _body_fits(self, header: PayloadHeader, frag: DataFragment) -> bool:
        if frag.index >= header.n_fragments:
            self.stats.dropped["bad_index"] += 1
            return False
        start, stop = fragment_symbol_range(frag.index, header.symbol_count,
                                            header.bits_per_symbol)
        need = ((stop - start) * header.bits_per_symbol + 7) // 8
        if len(frag.body) != need:
            self.stats.dropped["bad_length"] += 1
            return False
        return True

    def _drop_misfits(self, img: _Image, header: PayloadHeader) -> None:
        """A header that came after some data: drop (and count) data that does not fit it."""
        for index in list(img.bodies):
            if not self._body_fits(header, DataFragment(0, index, img.bodies[index])):
                del img.bodies[index]

    def _flush_source(self, sysid: int, src: _Source, now_s: float) -> list[ReceivedPayload]:
        out: list[ReceivedPayload] = []
        for image_id in list(src.images):
            out.extend(self._finish(sysid, src, image_id, now_s))
        return out

    def _finish(self, sysid: int, src: _Source, image_id: int,
                now_s: float) -> list[ReceivedPayload]:
        img = src.images.pop(image_id)
        h = img.header
        src.recent[image_id] = h
        while len(src.recent) > self.config.recent_window:
            src.recent.popitem(last=False)
        if h is None:
            self.stats.images_lost_header += 1
            return []
        codes = np.zeros(h.symbol_count, dtype=np.uint16)
        mask = np.zeros(h.symbol_count, dtype=bool)
        for index, body in img.bodies.items():
            start, stop = fragment_symbol_range(index, h.symbol_count, h.bits_per_symbol)
            codes[start:stop] = unpack_codes(body, h.bits_per_symbol, stop - start)
            mask[start:stop] = True
        values = _dequantize(codes, h.bits_per_symbol, h.scale)
        values[~mask] = 0.0
        missing = h.n_fragments - len(img.bodies)
        if missing:
            self.stats.images_partial += 1
            self.stats.fragments_erased += missing
        else:
            self.stats.images_complete += 1
        return [ReceivedPayload(sysid, h, codes, mask, values, len(img.bodies), img.first_s, now_s)]


def _dequantize(codes: np.ndarray, bits: int, scale: float) -> np.ndarray:
    from comms.quantize import dequantize  # the lead's quantiser is the one definition

    return dequantize(codes, bits, scale)
