"""What :class:`sitl.server.SimServer` counts and reports (a mixin): latency histograms, the
run's statistics, the control-step accounting (telemetry out, the setpoint answering it in: on
time, late or skipped), the status line and the JSON summary."""

from __future__ import annotations

import bisect
import math
import time
from collections import Counter
from dataclasses import asdict, dataclass, field

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["LatencyHist", "Stats", "ControlCounters", "StatsMixin"]

# log-spaced latency bins (s): 0.1 ms .. ~13 s, about 12 % wide; constant memory however long the run
_LAT_EDGES_S = [1e-4 * 1.12 ** k for k in range(104)]


class LatencyHist:
    """Counts of latencies in log-spaced bins, the exact maximum, and percentiles read off the bins
    (the upper edge of the bin the rank falls in: at most ~12 % high). Constant memory, so an
    hour's soak does not grow the simulator."""

    __slots__ = ("counts", "n", "max_s")

    def __init__(self) -> None:
        self.counts = [0] * (len(_LAT_EDGES_S) + 1)
        self.n = 0
        self.max_s = 0.0

    def add(self, x_s: float) -> None:
        self.counts[bisect.bisect_left(_LAT_EDGES_S, x_s)] += 1
        self.n += 1
        if x_s > self.max_s:
            self.max_s = x_s

    def percentile_s(self, q: float) -> float | None:
        if not self.n:
            return None
        rank, acc = q / 100.0 * self.n, 0
        for k, c in enumerate(self.counts):
            acc += c
            if acc >= rank and c:
                return min(_LAT_EDGES_S[k] if k < len(_LAT_EDGES_S) else self.max_s, self.max_s)
        return self.max_s

    def summary(self, coarse_ms=(1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)) -> dict:
        """p50/p90/p99/max (ms) and a coarse histogram: counts at or below each edge (ms), then over."""
        hist, k0 = {}, 0
        for e in coarse_ms:
            k1 = bisect.bisect_left(_LAT_EDGES_S, e * 1e-3 * (1 + 1e-9))
            hist[f"<={e}ms"] = sum(self.counts[k0:k1])
            k0 = k1
        hist[f">{coarse_ms[-1]}ms"] = sum(self.counts[k0:])
        r = (lambda x: None if x is None else round(1e3 * x, 3))
        return {"count": self.n, "p50_ms": r(self.percentile_s(50)), "p90_ms": r(self.percentile_s(90)),
                "p99_ms": r(self.percentile_s(99)), "max_ms": r(self.max_s) if self.n else None, "hist": hist}


@dataclass
class Stats:
    steps: int = 0
    late_ticks: int = 0
    """Real-time clock: physics ticks that started more than half a period after their schedule."""
    ticks: int = 0
    telemetry_ticks: int = 0
    """Real-time clock: ticks that sent LOCAL_POSITION_NED to some vehicle (with 50 Hz physics and
    10 Hz telemetry: every tick, each for a fifth of the swarm)."""
    late_telemetry_ticks: int = 0
    """Telemetry ticks whose telemetry had not all left more than half a physics period after the
    tick's schedule (the lateness a controller sees, the tick's own work included)."""
    lockstep_stalls: int = 0
    datagrams_in: int = 0
    datagrams_out: int = 0
    frames_out: int = 0
    """MAVLink frames sent (several share a datagram: ServerConfig.datagram_bytes)."""
    bad_datagrams: int = 0
    camera_frames: int = 0
    collisions_obstacle: int = 0
    collisions_uav: int = 0
    collisions_bounds: int = 0
    min_separation_m: float = float("inf")
    extra: dict = field(default_factory=dict)


@dataclass
class ControlCounters:
    """One vehicle's control steps as the simulator sees them: every LOCAL_POSITION_NED sent is a
    control step due; a SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms echoes that telemetry's
    (what the agent does, to the millisecond) answers it. Answered within one telemetry period
    (wall, speedup applied): on time; later: late; never, or only a newer tick answered: skipped."""

    telemetry_sent: int = 0
    on_time: int = 0
    late: int = 0
    skipped: int = 0
    latency_max_ms: float = 0.0


_LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_ANSWER_WAIT_S = 2.0
"""Wall s a control step may stay unanswered before it counts as skipped."""


class StatsMixin:
    """Control-step accounting and reports of :class:`sitl.server.SimServer`, whose state it uses."""

    # ---- control steps: telemetry out, the setpoint answering it in --------------------------

    def _control_due(self, i: int, now: float) -> None:
        pend = self.unanswered[i]
        while pend:
            ms, (sent, t_s) = next(iter(pend.items()))
            if now - sent <= _ANSWER_WAIT_S:
                break
            pend.popitem(last=False)
            self._skipped(i, t_s, None)
        pend[int(self.t_sim_s * 1000) & 0xFFFFFFFF] = (now, self.t_sim_s)
        self.control[i].telemetry_sent += 1

    def _skipped(self, i: int, t_s: float, waited_s: float | None) -> None:
        self.control[i].skipped += 1
        if self.truth:
            self.resolved.append([i, round(t_s, 3), None, None if waited_s is None else round(1e3 * waited_s, 2)])

    def _answered(self, i: int, time_boot_ms: int, now: float) -> None:
        """A setpoint echoing ``time_boot_ms`` came in: it answers that telemetry (the agent's
        float round trip may give the millisecond below); older unanswered steps are skipped."""
        pend = self.unanswered[i]
        key = time_boot_ms if time_boot_ms in pend else time_boot_ms + 1
        hit = pend.pop(key, None)
        if hit is None:
            return  # a repeat answer, or a setpoint not answering our telemetry
        while pend:
            ms, (sent, t_s) = next(iter(pend.items()))
            if ms > key:
                break
            pend.popitem(last=False)
            self._skipped(i, t_s, now - sent)
        sent, t_s = hit
        lat = now - sent
        c = self.control[i]
        interval = self.vehicles[i].intervals_s.get(_LPN_ID, 0.0) or 1.0 / self.cfg.telemetry_hz
        period = interval / self.cfg.speedup if self.cfg.clock == "realtime" else interval
        if lat <= period:
            c.on_time += 1
        else:
            c.late += 1
        c.latency_max_ms = max(c.latency_max_ms, round(1e3 * lat, 3))
        self.answer_latency.add(lat)
        if self.truth:
            self.resolved.append([i, round(t_s, 3), round(1e3 * lat, 2), None])

    def status_line(self) -> str:
        wall = time.monotonic() - self.start_wall_s
        armed = sum(v.armed for v in self.vehicles)
        air = sum(v.airborne for v in self.vehicles)
        links = sum(bool(p) for p in self.peers)
        s = self.stats
        coll = s.collisions_obstacle + s.collisions_uav + s.collisions_bounds
        return (f"t_sim {self.t_sim_s:8.2f} s  x{self.t_sim_s / max(wall, 1e-9):5.2f} real time  links {links}/"
                f"{len(self.vehicles)}  armed {armed}  airborne {air}  collisions {coll}  in {s.datagrams_in}  "
                f"out {s.datagrams_out}  bad {s.bad_datagrams}  late {s.late_ticks}/{s.ticks}  "
                f"late telemetry {s.late_telemetry_ticks}/{s.telemetry_ticks}  stalls {s.lockstep_stalls}")

    def summary(self) -> dict:
        d = asdict(self.stats)
        d["t_sim_s"] = self.t_sim_s
        d["wall_s"] = round(time.monotonic() - self.start_wall_s, 3)
        d["cpu_s"] = round(time.process_time() - self.start_cpu_s, 3)  # this process, since start-up
        d["tick_lateness"] = self.tick_lateness.summary()
        d["telemetry_lateness"] = self.telemetry_lateness.summary()
        ctl = [asdict(c) for c in self.control]
        d["control_steps"] = {
            "definition": "a LOCAL_POSITION_NED sent is a control step due; the setpoint echoing its time_boot_ms "
                          "answers it: on time within one telemetry period (wall), late after, skipped if never "
                          "answered (or only a newer one was)",
            **{k: sum(c[k] for c in ctl) for k in ("telemetry_sent", "on_time", "late", "skipped")},
            "pending": sum(len(p) for p in self.unanswered),
            "latency": self.answer_latency.summary()}
        d["vehicles"] = [{"sysid": v.cfg.sysid, "armed": v.armed, "mode": v.mode, "collided": v.collided,
                          **asdict(v.counters), "refused": dict(self.security[i]), "peers": len(self.peers[i]),
                          "control": ctl[i]}
                         for i, v in enumerate(self.vehicles)]
        d["signing"] = bool(self.cfg.signing_key)
        d["refused"] = dict(sum(self.security, Counter()))
        if not math.isfinite(d["min_separation_m"]):
            d["min_separation_m"] = None  # strict JSON has no Infinity
        return d
