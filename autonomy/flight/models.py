"""The models an agent flies with, loaded once per process and shared by the agents in it.

One ``swarm-agent`` flies one UAV and calls its models directly. An agent host
(:mod:`autonomy.flight.host`) flies K UAVs in one process: they share one copy of each
model (a policy, the codec and the detector cost ~300 MB of torch per process, most of a
per-UAV process's memory) and the calls that batch are batched across them — K followers
decoding the same broadcast image, the detector on those K reconstructions; the K control
steps of one telemetry tick are batched whole by the host (the same batcher over
:func:`autonomy.flight.control.control_batch`), which makes one actor pass (:meth:`Models.act_rows`).

Batching is by :class:`MicroBatcher`: the first caller of a round waits up to a short window
for the others (or until as many calls as there are agents that may call are queued), runs
the batch once and hands each caller its row. A caller never waits longer than the window,
so an agent whose neighbours in the host are slow, dead or not yet flying only pays that
window. Every batched function is row-independent, so a batch gives each caller what a call
of its own would (``tests/test_agent_host.py`` checks it).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from .config import resolve_model_path

__all__ = ["MicroBatcher", "Models"]


class _Slot:
    __slots__ = ("item", "result", "error", "done")

    def __init__(self, item) -> None:
        self.item = item
        self.result = None
        self.error: BaseException | None = None
        self.done = threading.Event()


class MicroBatcher:
    """``batcher(item) -> result``, safe to call from many threads: calls that arrive within
    ``window_s`` of the round's first run as one ``fn(items) -> results`` (same order).

    ``expected()`` says how many callers may take part; a round that has that many runs at
    once. A result that is an exception is raised in its own caller only (one agent's bad
    input must not fail the others'); ``fn`` raising fails every call of its round.
    """

    def __init__(self, fn: Callable[[list], list], *, window_s: float, expected: Callable[[], int] = lambda: 1) -> None:
        if window_s < 0:
            raise ValueError(f"window_s must be >= 0, got {window_s}")
        self.fn = fn
        self.window_s = float(window_s)
        self.expected = expected
        self._cv = threading.Condition()
        self._pending: list[_Slot] = []
        self._driving = False
        self.rounds = 0
        """Batches run (for the host's statistics and the tests)."""
        self.calls = 0

    def __call__(self, item):
        slot = _Slot(item)
        with self._cv:
            self._pending.append(slot)
            self.calls += 1
            drive = not self._driving
            if drive:
                self._driving = True
                deadline = time.monotonic() + self.window_s
                while len(self._pending) < max(1, self.expected()):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cv.wait(left)
                batch, self._pending, self._driving = self._pending, [], False
                self.rounds += 1
            else:
                self._cv.notify_all()  # the driver may be waiting for this one
        if drive:
            try:
                results = self.fn([s.item for s in batch])
                if len(results) != len(batch):
                    raise RuntimeError(f"batched function returned {len(results)} results for {len(batch)} items")
                for s, r in zip(batch, results):
                    s.result = r
            except BaseException as e:  # noqa: BLE001 - every caller of the round sees it
                for s in batch:
                    s.error = e
            for s in batch:
                s.done.set()
        slot.done.wait()
        if slot.error is not None:
            raise slot.error
        if isinstance(slot.result, BaseException):
            raise slot.result
        return slot.result


class Models:
    """Loaded models by path, and the calls an agent makes on them.

    ``window_s = 0`` (one agent in the process): every call runs alone, at once.
    ``window_s > 0`` (an agent host): calls batch across the host's agents; ``expected(kind)``
    says how many agents may make a call of ``kind`` (``"act"`` every flying agent, ``"decode"``
    the followers) — the host counts them.
    """

    def __init__(self, *, window_s: float = 0.0, expected: Callable[[str], int] | None = None) -> None:
        self.window_s = float(window_s)
        self._expected = expected or (lambda kind: 1)
        self._lock = threading.Lock()
        self._loaded: dict[tuple[str, str], object] = {}
        self._batchers: dict[tuple, MicroBatcher] = {}
        self._direct: dict[str, dict] = {}
        """Calls batched by the caller (act_rows): calls and batches, as a batcher counts them."""

    # -- loading (once per path) -----------------------------------------------------------

    def _load(self, kind: str, path: str, loader):
        key = (kind, resolve_model_path(path))
        with self._lock:
            if key not in self._loaded:
                self._loaded[key] = loader(key[1])
            return self._loaded[key]

    def policy(self, path: str):
        from ..policy.model import FormationPolicy
        return self._load("policy", path, FormationPolicy.load)

    def codec(self, path: str):
        from comms.codec.semantic import load_codec
        return self._load("codec", path, load_codec)

    def detector(self, path: str):
        from ..perception.detector import load_detector
        return self._load("detector", path, load_detector)

    @property
    def loaded(self) -> int:
        return len(self._loaded)

    def _batcher(self, key: tuple, kind: str, fn: Callable[[list], list]) -> MicroBatcher:
        with self._lock:
            b = self._batchers.get(key)
            if b is None:
                b = self._batchers[key] = MicroBatcher(fn, window_s=self.window_s, expected=lambda: self._expected(kind))
            return b

    def batch_stats(self) -> dict:
        """Per batched call: calls made and batches run (their ratio is the mean batch size)."""
        out: dict[str, dict] = {}
        with self._lock:
            for k, c in self._direct.items():
                d = out.setdefault(k, {"calls": 0, "batches": 0})
                d["calls"] += c["calls"]
                d["batches"] += c["batches"]
            for k, b in self._batchers.items():
                d = out.setdefault(k[0], {"calls": 0, "batches": 0})
                d["calls"] += b.calls
                d["batches"] += b.rounds
        return out

    # -- the calls -------------------------------------------------------------------------

    def act_parts(self, policy, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """One observation [obs_dim] -> (formation part, avoidance part, acceleration action,
        desired velocity), the parts in the actor's normalised units, the action in m/s^2, the
        desired velocity (after the action's separation layer; None for an 'accel' policy) in
        m/s, each [2]."""
        if self.window_s <= 0:
            return _act_rows(policy, [obs])[0]
        return self._batcher(("act", id(policy)), "act", lambda rows: _act_rows(policy, rows))(obs)

    def act_rows(self, policy, rows: list[np.ndarray]) -> list:
        """:meth:`act_parts` of several observations in one actor pass, at once (the caller,
        :func:`autonomy.flight.control.control_batch`, batched them): a result per row, or the
        exception its row raised (one bad row fails only its own)."""
        with self._lock:
            c = self._direct.setdefault("act", {"calls": 0, "batches": 0})
            c["calls"] += len(rows)
            c["batches"] += 1
        return _act_rows(policy, rows, isolate=True)

    def decode(self, codec, values: np.ndarray, receiver: int, erased: np.ndarray) -> np.ndarray:
        """One payload's received values [n_real] and erasure mask -> the image [H, W, 3]."""
        if self.window_s <= 0:
            return _decode_rows(codec, receiver, [(values, erased)])[0]
        return self._batcher(("decode", id(codec), receiver), "decode",
                             lambda rows: _decode_rows(codec, receiver, rows))((values, erased))

    def detect(self, detector, image: np.ndarray) -> np.ndarray:
        """One image [H, W, 3] -> detections [m, 4]."""
        if self.window_s <= 0:
            return detector.detect(image)
        a = np.asarray(image)
        # the leader's camera frames and the decoded images may differ in size: one batch per shape
        return self._batcher(("detect", id(detector), a.shape), "decode",
                             lambda rows: detector.detect_batch(np.stack(rows)))(a)


def _act_rows(policy, rows: list[np.ndarray], *, isolate: bool = False) -> list:
    """The actor on the rows at once; a bad row raises (alone) or, among others, becomes its
    own result's exception (``isolate``: a bad single row too)."""
    import torch

    from ..policy.observation import ObservationError
    actor = policy.actor
    try:
        o = policy.check(np.stack(rows))
    except (ObservationError, ValueError) as e:
        if len(rows) == 1:
            if isolate:
                return [e]
            raise
        # someone's row is bad: each caller gets its own result or its own error
        out = []
        for r in rows:
            try:
                out.append(_act_rows(policy, [r])[0])
            except (ObservationError, ValueError) as e:
                out.append(e)
        return out
    with torch.inference_mode():  # no autograd bookkeeping at all: ~20 % off a 7-row pass here, same numbers
        f, a = actor.parts(o)
        accel, v_des = actor.accel_and_velocity(f + a, o)
    f, a, accel = (x.numpy().astype(np.float64) for x in (f, a, accel))
    v_des = None if v_des is None else v_des.numpy().astype(np.float64)
    return [(f[i], a[i], accel[i], None if v_des is None else v_des[i]) for i in range(len(rows))]


def _decode_rows(codec, receiver: int, rows: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    values = np.stack([v for v, _ in rows])
    erased = np.stack([e for _, e in rows])
    images = codec.decode(values, receiver=receiver, erasure_mask=erased)
    return [images[i] for i in range(len(rows))]
