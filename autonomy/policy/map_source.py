"""What a follower knows of the obstacles in training and evaluation: the leader's footprint map.

Owns the ``footprint`` obstacle source of the batched formation environment: it reproduces
the knowledge a follower has in flight, not the world's truth.

- The leader (UAV 0, as in SITL) captures its nadir image every ``camera_period_s`` (the
  simulator's 2 Hz); the image covers the square footprint of half width
  ``altitude x tan(hfov / 2)`` round it (10 m x 10 m at 5 m, north-up).
- Each true obstacle whose centre lies in the footprint is detected with the measured
  recall of the chosen (scheme, channel, SNR); detections carry the measured centre and
  radius error; false positives appear at the measured rate per image, uniformly in the
  footprint. A whole image is lost with the scheme's image-loss probability (the digital
  baseline below its cliff; 0 for the semantic codecs, which always decode something).
- The detections reach the followers ``latency_s`` later and go through the flying agent's
  obstacle map (Kalman tracks, gating, M-of-N birth, aging by in-view misses, lost frames
  predicted), one map per world since every follower decodes the same broadcast: every
  world's frames of a step in one pass of
  :class:`autonomy.perception.obstacle_map_batched.BatchedObstacleMaps`, whose twin test holds
  it to :class:`autonomy.perception.obstacle_map.ObstacleMap` (the same tracks, states within 1e-9).

Numbers come from ``models/perception_error.json`` (``perception-eval``: the shipped detector
behind each codec, per channel and SNR; linear in SNR between rows, clamped outside) and, for
the digital baseline, the image-loss fraction from ``models/digital_link.json`` (the fallback
counts of ``codec-eval``). A digital image that does decode is judged by the table's
``degraded`` row (HEVC at the link's bit budget; the detector has not been measured on it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the map (filterpy, scipy: ~0.6 s) loads with the first FootprintMaps, so that
    # FALLBACK_S reaches swarm-agent's config without it
    from ..perception.obstacle_map import ObstacleMapConfig

ROUTE_MOVE_TOL_M = 0.1
"""A map's :attr:`FootprintMaps.route_version` moves when a confirmed disc appears or goes, or
one has moved or changed radius by more than this since the version last moved. 0.1 m is a
fifth of the planner's 0.5 m cell: a disc's inflated edge that shifts by d re-labels only
cells whose centres lie within d of it, so the route the stale field gives is within ~d of
the fresh one, below the map's own error (the codec's detections scatter by ~0.1 m, and the
Kalman tracks still jitter by centimetres frame to frame, which would otherwise force a new
field at every frame). The query side always reads the map as it is now: a route target is
checked against the current discs (line of sight), only the distance field may be stale."""

_NEVER = np.iinfo(np.int64).max

FALLBACK_S = 3.0
"""Seconds without an image reaching the map (in flight: a decoded payload) after which a follower
flies its policy's fallback: policy-eval's rule and swarm-agent's --fallback default."""

__all__ = ["SCHEMES", "CHANNELS", "PerceptionRates", "perception_rates", "FootprintMaps", "MODELS_DIR"]

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
SCHEMES = ("codec_ppo", "codec_mse", "digital", "clean")
CHANNELS = ("awgn", "rayleigh")


@dataclass(frozen=True)
class PerceptionRates:
    """Per-image perception rates of one (scheme, channel, SNR) condition."""

    recall: float
    false_positives_per_image: float
    position_std_m: float
    radius_std_m: float
    image_loss: float = 0.0

    def __post_init__(self) -> None:
        for n in ("recall", "image_loss"):
            if not 0.0 <= getattr(self, n) <= 1.0:
                raise ValueError(f"PerceptionRates.{n} must be in [0, 1], got {getattr(self, n)!r}")
        for n in ("false_positives_per_image", "position_std_m", "radius_std_m"):
            if not (np.isfinite(getattr(self, n)) and getattr(self, n) >= 0):
                raise ValueError(f"PerceptionRates.{n} must be >= 0, got {getattr(self, n)!r}")


@lru_cache(maxsize=4)
def _table(path: str) -> list[dict]:
    return json.loads(Path(path).read_text())["raw"]


@lru_cache(maxsize=4)
def _digital(path: str) -> dict:
    return json.loads(Path(path).read_text())


def _interp(rows: list[dict], snr_db: float, key: str) -> float:
    xs = np.array([r["condition"]["snr_db"] for r in rows], np.float64)
    ys = np.array([r[key] for r in rows], np.float64)
    o = np.argsort(xs)
    return float(np.interp(snr_db, xs[o], ys[o]))


def _rates_of(row: dict) -> PerceptionRates:
    return PerceptionRates(recall=float(row["recall"]), false_positives_per_image=float(row["false_positives_per_image"]),
                           position_std_m=float(row["position_error_std_m"]), radius_std_m=float(row["radius_error_std_m"]))


def perception_rates(scheme: str, channel: str = "awgn", snr_db: float = 10.0, *,
                     table: str | Path | None = None, digital_table: str | Path | None = None) -> PerceptionRates:
    """The measured rates of ``scheme`` over ``channel`` at ``snr_db``."""
    if scheme not in SCHEMES:
        raise ValueError(f"perception scheme must be one of {SCHEMES}, got {scheme!r}")
    if channel not in CHANNELS:
        raise ValueError(f"channel must be one of {CHANNELS}, got {channel!r}")
    if not np.isfinite(snr_db):
        raise ValueError(f"snr_db must be finite, got {snr_db!r}")
    rows = _table(str(table or MODELS_DIR / "perception_error.json"))
    by_name = {r["condition"]["name"]: r for r in rows if r["condition"]["channel"] is None}
    if scheme == "clean":
        return _rates_of(by_name["clean"])
    if scheme == "digital":
        d = _digital(str(digital_table or MODELS_DIR / "digital_link.json"))
        pts = d["image_loss"][channel]
        loss = float(np.interp(snr_db, [p[0] for p in pts], [p[1] for p in pts]))
        base = _rates_of(by_name["degraded"])
        return PerceptionRates(base.recall, base.false_positives_per_image, base.position_std_m, base.radius_std_m,
                               image_loss=min(max(loss, 0.0), 1.0))
    sel = [r for r in rows if r["condition"]["name"] == scheme and r["condition"]["channel"] == channel]
    if not sel:
        raise ValueError(f"no measured perception rows for {scheme} over {channel} in the table")
    return PerceptionRates(recall=min(max(_interp(sel, snr_db, "recall"), 0.0), 1.0),
                           false_positives_per_image=max(_interp(sel, snr_db, "false_positives_per_image"), 0.0),
                           position_std_m=max(_interp(sel, snr_db, "position_error_std_m"), 0.0),
                           radius_std_m=max(_interp(sel, snr_db, "radius_error_std_m"), 0.0))


def _draw_detections(rng, inside, ctr, rad, image_loss, recall, pos_std, rad_std, fp_rate, half, centre, fp_lo, fp_hi):
    """The detections of C images, drawn from ``rng`` image by image in the order the per-image
    code drew them (loss, recall, the (m, 2) and (m,) noise, the false-positive count, their
    positions, their radii), so the stream and the values are the same. ``inside`` [C, K]: true
    discs in each footprint, ``ctr`` [C, K, 2] / ``rad`` [C, K] the world's discs, ``centre``
    [C, 2] the footprint centres. Returns (z [sum m, 3] of (n, e, r) rows, offsets [C + 1], lost [C])."""
    c_n, k = inside.shape
    z = np.empty((max(c_n * (k + 4), 16), 3))
    off = np.zeros(c_n + 1, np.int64)
    lost = np.zeros(c_n, np.bool_)
    used = 0
    for i in range(c_n):
        off[i] = used
        if rng.random() < image_loss:
            lost[i] = True
            continue
        u = rng.random(k)
        m = 0
        for j in range(k):
            if inside[i, j] and u[j] < recall:
                m += 1
        g = rng.standard_normal(3 * m)
        nfp = rng.poisson(fp_rate)
        if used + m + nfp > len(z):
            grown = np.empty((2 * len(z) + m + nfp, 3))
            grown[:used] = z[:used]
            z = grown
        q = 0
        for j in range(k):
            if inside[i, j] and u[j] < recall:
                z[used + q, 0] = ctr[i, j, 0] + pos_std * g[2 * q]
                z[used + q, 1] = ctr[i, j, 1] + pos_std * g[2 * q + 1]
                r = rad[i, j] + rad_std * g[2 * m + q]
                z[used + q, 2] = r if r >= 0.05 or r != r else 0.05  # np.maximum(r, 0.05)
                q += 1
        if nfp:
            fp = rng.uniform(-half, half, (nfp, 2))
            fr = rng.uniform(fp_lo, fp_hi, nfp)
            for q in range(nfp):
                z[used + m + q, 0] = centre[i, 0] + fp[q, 0]
                z[used + m + q, 1] = centre[i, 1] + fp[q, 1]
                z[used + m + q, 2] = fr[q]
        used += m + nfp
    off[c_n] = used
    return z[:used], off, lost


_draw_compiled = None


def _draw(*args):
    """:func:`_draw_detections`, compiled by numba (``cache=True``; numba draws from a NumPy
    Generator with NumPy's algorithms) on first use; the plain function without numba."""
    global _draw_compiled
    if _draw_compiled is None:
        from .field_kernel import COMPILED

        if COMPILED:
            from numba import njit

            _draw_compiled = njit(cache=True)(_draw_detections)
        else:
            _draw_compiled = _draw_detections
    return _draw_compiled(*args)


def _route_change_loop(worlds, ctr, rad, val, route_ctr, route_rad, route_n, route_version, tol):
    """:meth:`FootprintMaps._note_route_change` for each of ``worlds``, in loops: the valid discs
    against those of the last move (nearest of the last move for each, first on a tie)."""
    k_max = ctr.shape[1]
    c = np.empty((k_max, 2))
    r = np.empty(k_max)
    taken = np.zeros(k_max, np.bool_)
    for w in worlds:
        n = 0
        for i in range(k_max):
            if val[w, i]:
                c[n, 0], c[n, 1], r[n] = ctr[w, i, 0], ctr[w, i, 1], rad[w, i]
                n += 1
        n0 = route_n[w]
        same = n == n0
        if same and n:
            taken[:n0] = False
            for i in range(n):
                best, j = np.inf, 0
                for q in range(n0):
                    dn, de = c[i, 0] - route_ctr[w, q, 0], c[i, 1] - route_ctr[w, q, 1]
                    d2 = dn * dn + de * de
                    if d2 < best:
                        best, j = d2, q
                if taken[j] or not best <= tol * tol or not abs(r[i] - route_rad[w, j]) <= tol:
                    same = False
                    break
                taken[j] = True
        if not same:
            route_version[w] += 1
            for i in range(n):
                route_ctr[w, i, 0], route_ctr[w, i, 1], route_rad[w, i] = c[i, 0], c[i, 1], r[i]
            route_n[w] = n


_route_compiled = None


def _route_changes():
    """:func:`_route_change_loop`, compiled (``cache=True``) on first use; plain without numba."""
    global _route_compiled
    if _route_compiled is None:
        from .field_kernel import COMPILED

        _route_compiled = _route_change_loop
        if COMPILED:
            from numba import njit

            _route_compiled = njit(cache=True)(_route_change_loop)
    return _route_compiled


def _warm_up(map_config) -> None:
    """Load the compiled kernels now (~0.1 s from numba's cache) rather than in the first
    step that captures, on scratch state: the env's generator and maps are not touched."""
    from ..perception.obstacle_map_batched import BatchedObstacleMaps

    _draw(np.random.default_rng(0), np.ones((1, 1), bool), np.zeros((1, 1, 2)), np.ones((1, 1)), 0.0, 1.0, 0.1, 0.1,
          0.0, 5.0, np.zeros((1, 2)), 0.45, 0.9)
    scratch = BatchedObstacleMaps(1, map_config)
    scratch.fold_packed(np.zeros(1, np.int64), np.zeros(1), np.ones(1, bool), np.zeros((1, 1, 3)) + 0.5,
                        np.ones(1, np.int64), np.eye(3) * 0.01, np.zeros((1, 4, 2)))
    scratch.write_arrays(np.zeros(1, np.int64), np.zeros((1, 1, 2)), np.zeros((1, 1)), np.zeros((1, 1), bool))
    _route_changes()(np.zeros(1, np.int64), np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1), bool),
                     np.zeros((1, 1, 2)), np.zeros((1, 1)), np.zeros(1, np.int64), np.zeros(1, np.int64), 0.1)


class FootprintMaps:
    """B worlds' broadcast maps, fed by the leader's footprint at the camera rate.

    ``capture(step, leader_ne [B, 2], obstacles)`` at every environment step (it acts at
    capture steps and delivers frames after the latency); ``arrays()`` gives the confirmed
    tracks as fixed-size arrays; ``covered`` [B, K] marks true obstacles whose centre has
    been inside a captured footprint (nothing else can ever be in a map but false positives).
    ``version`` [B] moves with every change of a map (a frame delivered, a reset);
    ``route_version`` [B] only with a change that can move a route (:data:`ROUTE_MOVE_TOL_M`).
    """

    def __init__(self, batch: int, k_true: int, rates: PerceptionRates, rng: np.random.Generator, *,
                 half_width_m: float, dt_s: float, camera_period_s: float = 0.5, latency_s: float = 0.2,
                 radius_range_m: tuple[float, float] = (0.45, 0.9), k_max: int = 64,
                 map_config: ObstacleMapConfig | None = None):
        self.b, self.k_true, self.rates, self.rng = batch, k_true, rates, rng
        self.half = float(half_width_m)
        self.dt = float(dt_s)
        self.period = max(int(round(camera_period_s / dt_s)), 1)
        self.latency = max(int(round(latency_s / dt_s)), 0)
        self.radius_range = radius_range_m
        self.k_max = k_max
        from ..perception.obstacle_map import ObstacleMapConfig
        from ..perception.obstacle_map_batched import BatchedObstacleMaps

        self.map_config = map_config or ObstacleMapConfig()
        self.maps = BatchedObstacleMaps(batch, self.map_config)
        _warm_up(self.map_config)
        self.covered = np.zeros((batch, k_true), bool)
        self.version = np.zeros(batch, np.int64)
        self.route_version = np.zeros(batch, np.int64)
        self._pending: list[list[tuple[int, tuple | None, np.ndarray, float]]] = [[] for _ in range(batch)]
        self._next_due = np.full(batch, _NEVER, np.int64)  # each world's earliest pending delivery step
        self._ctr = np.zeros((batch, k_max, 2))
        self._rad = np.zeros((batch, k_max))
        self._val = np.zeros((batch, k_max), bool)
        # each world's confirmed discs when its route_version last moved
        self._route_ctr = np.zeros((batch, k_max, 2))
        self._route_rad = np.zeros((batch, k_max))
        self._route_n = np.zeros(batch, np.int64)
        self.frames = 0
        self.lost_frames = 0
        self.last_delivery = np.zeros(batch, np.int64)
        """Each world's step of its last image that reached the map (0 at reset: the episode's
        start counts as one, the grace a flying follower has before its first payload)."""

    def reset(self, idx: np.ndarray) -> None:
        idx = np.asarray(idx, np.int64).reshape(-1)
        self.maps.reset(idx)
        for w in idx:
            self._pending[w] = []
            self._next_due[w] = _NEVER
            self.covered[w] = False
            self._val[w] = False
            self.version[w] += 1
            self.route_version[w] += 1
            self._route_n[w] = 0
            self.last_delivery[w] = 0

    def _corners(self, c: np.ndarray) -> np.ndarray:
        h = self.half
        return np.array([[c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h], [c[0] - h, c[1] - h]])

    def capture(self, steps: np.ndarray, leader_ne: np.ndarray, ctr: np.ndarray, rad: np.ndarray, valid: np.ndarray,
                active: np.ndarray | None = None) -> None:
        """One environment step for every world: images at capture steps, deliveries after latency.

        ``steps`` [B] is each world's step count (its episode clock), ``leader_ne`` [B, 2]."""
        r = self.rates
        R = np.diag([r.position_std_m ** 2, r.position_std_m ** 2, r.radius_std_m ** 2]) + np.eye(3) * 1e-6
        steps = np.asarray(steps)
        due = (steps % self.period == 0) | (self._next_due <= steps)  # a capture or a delivery: the rest wait
        if active is not None:
            due &= active
        cap = due & (steps % self.period == 0)
        cw = np.flatnonzero(cap)
        if len(cw):  # what each image covers, for all at once; the draws below stay per world, in order
            c_all = leader_ne[cw]
            inside_all = valid[cw] & (np.abs(ctr[cw] - c_all[:, None]) <= self.half).all(-1)
            self.covered[cw] |= inside_all
            self.frames += len(cw)
        if len(cw):
            lo_fp, hi_fp = self.radius_range
            z, off, lost = _draw(self.rng, inside_all, np.ascontiguousarray(ctr[cw], np.float64),
                                 np.ascontiguousarray(rad[cw], np.float64), float(r.image_loss), float(r.recall),
                                 float(r.position_std_m), float(r.radius_std_m), float(r.false_positives_per_image),
                                 self.half, np.ascontiguousarray(c_all, np.float64), float(lo_fp), float(hi_fp))
            self.lost_frames += int(lost.sum())
            if self.map_config.min_score > 1.0:
                off[:] = 0  # the simulated detector's score is 1: a map that wants more keeps none
            for i, w in enumerate(cw):
                s = int(steps[w])
                self._pending[w].append((s + self.latency, None if lost[i] else z[off[i]:off[i + 1]], c_all[i],
                                         s * self.dt))
        # the frames due, folded into every world's map in one pass: round j takes each world's
        # j-th frame (almost always one), so a world sees its frames in order
        rounds: list[list[tuple[int, np.ndarray | None, np.ndarray, float]]] = []
        for w in np.flatnonzero(due):
            s, q, j = int(steps[w]), self._pending[w], 0
            while q and q[0][0] <= s:
                _, z, c, t_cap = q.pop(0)
                if j == len(rounds):
                    rounds.append([])
                rounds[j].append((int(w), z, c, t_cap))
                j += 1
            self._next_due[w] = q[0][0] if q else _NEVER
        h = self.half
        for frames in rounds:
            worlds = np.array([f[0] for f in frames], np.int64)
            t_cap = np.array([f[3] for f in frames])
            got = np.array([f[1] is not None for f in frames])
            m = np.array([0 if f[1] is None else len(f[1]) for f in frames], np.int64)
            z = np.zeros((len(frames), max(int(m.max()), 1), 3))
            for i, f in enumerate(frames):
                if m[i]:
                    z[i, :m[i]] = f[1]
            c = np.array([f[2] for f in frames])
            corners = c[:, None, :] + np.array([[h, -h], [h, h], [-h, h], [-h, -h]])  # as _corners
            # a lost frame predicts to its capture time (never back); a received one may be late
            t_map = np.nan_to_num(self.maps.t_map[worlds], nan=0.0)
            self.maps.fold_packed(worlds, np.maximum(t_cap, t_map), got, z, m, R, corners)
            self.maps.write_arrays(worlds, self._ctr, self._rad, self._val)
            self.last_delivery[worlds[got]] = steps[worlds[got]]
            self.version[worlds] += 1
            _route_changes()(worlds, self._ctr, self._rad, self._val, self._route_ctr, self._route_rad, self._route_n,
                             self.route_version, ROUTE_MOVE_TOL_M)

    def _note_route_change(self, w: int) -> None:
        """Move world ``w``'s route_version if its discs now differ from those of the last move
        by a disc more or less, or one moved or resized beyond :data:`ROUTE_MOVE_TOL_M`: the
        readable form of :func:`_route_change_loop`, which capture runs (the twin test holds
        the two together)."""
        v = self._val[w]
        c, r = self._ctr[w][v], self._rad[w][v]
        n0 = self._route_n[w]
        c0, r0 = self._route_ctr[w, :n0], self._route_rad[w, :n0]
        same = len(c) == len(c0)
        if same and len(c):
            d = c[:, None] - c0[None]
            j = (d * d).sum(-1).argmin(1)  # each disc's nearest disc of the last move
            same = (len(np.unique(j)) == len(j) and bool((((c - c0[j]) ** 2).sum(-1) <= ROUTE_MOVE_TOL_M ** 2).all())
                    and bool((np.abs(r - r0[j]) <= ROUTE_MOVE_TOL_M).all()))
        if not same:
            self.route_version[w] += 1
            self._route_ctr[w, :len(c)], self._route_rad[w, :len(c)], self._route_n[w] = c, r, len(c)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Confirmed tracks of every world: centres [B, k_max, 2], radii [B, k_max], valid [B, k_max]."""
        return self._ctr, self._rad, self._val


def build_digital_link_table(results_csv: str | Path, *, scheme: str = "ldpc23_16qam", channel_uses: int = 512) -> dict:
    """``models/digital_link.json`` from ``codec-eval``'s results: per channel, (SNR, fraction of
    images the digital link failed to deliver, so the receiver fell back) for one digital scheme."""
    import csv

    out: dict = {"what": "image loss of the digital baseline (HEVC + 5G LDPC + QAM) per channel and SNR",
                 "source": "docs/eval/results.csv (codec-eval): n_fallback / n_images",
                 "command": f"python -m autonomy.policy.map_source --digital-from docs/eval/results.csv --scheme {scheme} "
                            f"--channel-uses {channel_uses}",
                 "scheme": scheme, "channel_uses": channel_uses, "image_loss": {}}
    with open(results_csv, newline="") as f:
        for row in csv.DictReader(f):
            if row["scheme"] == scheme and int(row["channel_uses"]) == channel_uses:
                out["image_loss"].setdefault(row["channel"], []).append(
                    [float(row["snr_db"]), int(row["n_fallback"]) / max(int(row["n_images"]), 1)])
    if not out["image_loss"]:
        raise ValueError(f"{results_csv}: no rows for {scheme} at {channel_uses} channel uses")
    for v in out["image_loss"].values():
        v.sort()
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m autonomy.policy.map_source",
                                description="Write models/digital_link.json from codec-eval's results.csv.")
    p.add_argument("--digital-from", required=True, help="codec-eval results.csv")
    p.add_argument("--scheme", default="ldpc23_16qam", help="digital scheme (the launcher's default)")
    p.add_argument("--channel-uses", type=int, default=512)
    p.add_argument("--out", default=str(MODELS_DIR / "digital_link.json"))
    a = p.parse_args(argv)
    try:
        table = build_digital_link_table(a.digital_from, scheme=a.scheme, channel_uses=a.channel_uses)
    except (OSError, ValueError, KeyError) as e:
        p.exit(2, f"error: {e}\n")
    Path(a.out).write_text(json.dumps(table, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
