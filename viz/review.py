"""``swarm-review RUN_DIR [RUN_DIR ...]``: merge and verify a run's Rerun recordings, print its
summary, plot it; with several runs, compare them.

Writes into each run folder:

- ``run.rrd``: every process's recording merged and compacted (``rerun rrd optimize``: a few
  large chunks load many times faster in the viewer than thousands of small ones) and verified
  (``rerun rrd verify``); open it with ``rerun RUN_DIR/run.rrd``;
- ``plots/trajectories.png``: the flight from above: obstacles, arena, the target and its
  formation, every UAV's path, contacts, the ground the leader's camera covered, the maps;
- ``plots/formation.png``: formation error, centroid distance to target, minimum separation;
- ``plots/map_error.png``: each agent's obstacle-map error against the true obstacles;
- ``plots/links.png``: radio bytes and drops per link from the shim's statistics;
- ``plots/per_uav.csv``: one row per UAV (contacts, closest approach, final map error and
  tracks, payloads received, deadline misses), worst first; the CLI prints it, cut to the worst
  few above 8 UAVs.

Above 8 UAVs (``viz.rerun_log.GROUP_SIZE``; issue 27's swarms of up to 64) the per-UAV plots
stay readable: the trajectories draw every path thin and highlight the leader and the worst
few UAVs (contacts, then closest approach), the map error is a band over the agents (median,
10-90th percentile, min-max) with the worst few agents drawn, links are src x dst matrices of
bytes and drops instead of one bar per link, and no legend holds more than 14 entries.

With several runs it also writes ``comparison.md``, ``comparison.csv`` and ``comparison.png``
(success, time to target, minimum separation, map error per run, and each run's distance to
the target over mission time) into ``--out`` (default ``runs/comparison``): the form to
compare, say, semantic broadcast against DecAF on the same seeds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from .rerun_log import GROUP_SIZE

__all__ = ["review", "main", "per_uav_rows", "format_per_uav"]

WORST_K = 5
"""How many UAVs (or agents) the large-swarm plots and the printed table single out."""
LEGEND_MAX = 14
"""The most entries a legend holds above ``GROUP_SIZE`` UAVs."""


def _many(n_uavs: int) -> bool:
    return n_uavs > GROUP_SIZE


def _legend(ax, *, cap: int | None = None, **kw) -> None:
    """``ax.legend(**kw)``, with at most ``cap`` entries (the last says how many were left out)."""
    handles, labels = ax.get_legend_handles_labels()
    if cap is not None and len(handles) > cap:
        from matplotlib.lines import Line2D
        rest = len(handles) - (cap - 1)
        handles, labels = handles[:cap - 1] + [Line2D([], [], ls="none")], labels[:cap - 1] + [f"... {rest} more"]
    ax.legend(handles, labels, **kw)


def _rerun_cli() -> str | None:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else shutil.which("rerun")


def merge_and_verify(run: Path) -> dict:
    parts = sorted((run / "rrd").glob("*.rrd"))
    out = {"recordings": [p.name for p in parts], "merged": None, "verified": False}
    cli = _rerun_cli()
    if not parts or cli is None:
        out["error"] = "no recordings" if not parts else "the rerun CLI is not installed"
        return out
    merged = run / "run.rrd"
    merged.unlink(missing_ok=True)
    r = subprocess.run([cli, "rrd", "optimize", *map(str, parts), "-o", str(merged)], capture_output=True, text=True)
    if r.returncode != 0:
        out["error"] = f"rerun rrd optimize (merge) failed: {r.stderr.strip()[-300:]}"
        return out
    out["merged"] = str(merged)
    v = subprocess.run([cli, "rrd", "verify", str(merged)], capture_output=True, text=True)
    out["verified"] = v.returncode == 0
    if v.returncode != 0:
        out["error"] = f"rerun rrd verify failed: {v.stderr.strip()[-300:]}"
    return out


def _truth_series(run: Path, cfg: dict):
    from autonomy.policy.env_config import EnvConfig
    from autonomy.flight.run_summary import Mission
    from sitl.world import generate_worlds, scenario_by_name

    scen = scenario_by_name(cfg["scenario"])
    world = generate_worlds(scen, 1, np.random.default_rng(cfg["seed"]), n_uavs=cfg["n_uavs"])
    env = EnvConfig()
    m = Mission(world.target_ne_m[0], env.formation_spacing_m, env.success_radius_m, env.formation_tolerance_m,
                cfg["n_uavs"], scen.altitude_m)
    sep_t, sep = [], []
    for line in (run / "truth.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        m.feed(row)
        pos = np.asarray(row["pos_ned_m"])
        if (pos[:, 2] < -0.5).all():
            d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + np.eye(len(pos)) * 1e9
            sep_t.append(row["t_s"])
            sep.append(d.min())
    return m, np.array(sep_t), np.array(sep), world


def _map_errors(run: Path, obstacles: np.ndarray) -> dict[str, tuple[list, list]]:
    out = {}
    for f in sorted((run / "agents").glob("agent_*.jsonl")):
        ts, errs = [], []
        for line in f.read_text().splitlines():
            if not (line.startswith('{"t_s"') and '"map": [' in line):
                continue
            rec = json.loads(line)
            ne = np.array([t["ne_m"] for t in rec["map"]]).reshape(-1, 2)
            if len(ne) and len(obstacles):
                ts.append(rec["t_s"])
                errs.append(float(np.linalg.norm(ne[:, None] - obstacles[None], axis=-1).min(1).mean()))
        out[f.stem] = (ts, errs)
    return out


def _truth_rows(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "truth.jsonl").read_text().splitlines() if x.strip()]


def _last_maps(run: Path) -> dict[int, np.ndarray]:
    """Each agent's last obstacle-map snapshot, ``{uav: [K, 2]}``."""
    out = {}
    for f in sorted((run / "agents").glob("agent_*.jsonl")):
        last = None
        for line in f.read_text().splitlines():
            if line.startswith('{"t_s"') and '"map": [' in line:
                last = line
        if last is not None:
            out[int(f.stem.split("_")[1])] = np.array([t["ne_m"] for t in json.loads(last)["map"]]).reshape(-1, 2)
    return out


def _per_uav_closest_m(pos: np.ndarray) -> np.ndarray:
    """[N]: each UAV's closest approach to another UAV while the whole swarm is airborne
    (what ``min_separation_m`` takes the minimum of); NaN where never airborne."""
    n = pos.shape[1]
    out = np.full(n, np.inf)
    up = (pos[:, :, 2] < -0.5).all(1)
    for k in range(0, len(pos), 256):  # [T, N, N] in chunks: 64 UAVs x minutes of truth
        p = pos[k:k + 256][up[k:k + 256], :, :2]
        if len(p):
            d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + np.eye(n) * 1e9
            out = np.minimum(out, d.min(axis=(0, 2)))
    return np.where(np.isfinite(out), out, np.nan)


def per_uav_rows(run: Path, obstacles: np.ndarray, rows: list[dict] | None = None) -> list[dict]:
    """One dict per UAV (id order): contacts, closest approach (m), final map error (m) and
    tracks, payloads received, deadline misses, from truth.jsonl and agents/agent_<i>.jsonl."""
    from autonomy.flight.run_summary import read_agent_summaries

    rows = _truth_rows(run) if rows is None else rows
    pos = np.array([r["pos_ned_m"] for r in rows])
    n = pos.shape[1]
    closest = _per_uav_closest_m(pos)
    contacts = np.zeros(n, int)
    for r in rows:
        for i in r.get("contacts", []):
            contacts[i] += 1
    maps = _last_maps(run)
    summaries = read_agent_summaries(sorted((run / "agents").glob("agent_*.jsonl")))
    out = []
    for i in range(n):
        ne = maps.get(i)
        err = None
        if ne is not None and len(ne) and len(obstacles):
            err = float(np.linalg.norm(ne[:, None] - obstacles[None], axis=-1).min(1).mean())
        s = summaries.get(f"agent_{i}", {})
        out.append({"uav": i, "contacts": int(contacts[i]),
                    "closest_m": None if np.isnan(closest[i]) else round(float(closest[i]), 3),
                    "map_error_m": None if err is None else round(err, 3),
                    "map_tracks": None if ne is None else len(ne),
                    "payloads_received": s.get("payloads_received"), "deadline_misses": s.get("deadline_misses")})
    return out


def worst_first(rows: list[dict]) -> list[dict]:
    """UAVs ordered worst first: most contacts, then closest approach, then largest map error."""
    def key(r):
        return (-r["contacts"], np.inf if r["closest_m"] is None else r["closest_m"],
                -(r["map_error_m"] if r["map_error_m"] is not None else -np.inf))
    return sorted(rows, key=key)


PER_UAV_COLUMNS = [("UAV", "uav"), ("contacts", "contacts"), ("closest (m)", "closest_m"),
                   ("map error (m)", "map_error_m"), ("map tracks", "map_tracks"),
                   ("payloads received", "payloads_received"), ("deadline misses", "deadline_misses")]


def format_per_uav(rows: list[dict], *, k: int = WORST_K, where: str = "plots/per_uav.csv") -> str:
    """The per-UAV table, worst first; above ``GROUP_SIZE`` UAVs only the worst ``k`` and a count
    of the rest (all of them are in ``where``)."""
    from .rerun_log import uav_name

    ranked = worst_first(rows)
    shown = ranked if not _many(len(rows)) else ranked[:k]

    def cell(key, v):
        return uav_name(v) if key == "uav" else "-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)
    head = [h for h, _ in PER_UAV_COLUMNS]
    table = [head] + [[cell(key, r[key]) for _, key in PER_UAV_COLUMNS] for r in shown]
    widths = [max(len(row[c]) for row in table) for c in range(len(head))]
    lines = [f"per UAV, worst first (contacts, then closest approach)"
             + (f": the worst {len(shown)} of {len(rows)}" if len(shown) < len(rows) else "")]
    lines += ["  " + "  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in table]
    if len(shown) < len(rows):
        lines.append(f"  ... and {len(rows) - len(shown)} more UAVs (all in {where})")
    return "\n".join(lines)


def _band(ax, series: dict, *, worst: list, colour_of, label_of, n_grid: int = 300) -> None:
    """Per-agent series ``{key: (t, y)}`` as a band (median, 10-90th percentile, min-max on a
    common time grid; an agent counts between its first and last sample) and the ``worst`` drawn."""
    import warnings

    live = {k: (np.asarray(t, float), np.asarray(y, float)) for k, (t, y) in series.items() if len(t)}
    if not live:
        return
    grid = np.linspace(min(t[0] for t, _ in live.values()), max(t[-1] for t, _ in live.values()), n_grid)
    ys = np.array([np.interp(grid, t, y, left=np.nan, right=np.nan) for t, y in live.values()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns before the first map
        lo, hi = np.nanmin(ys, 0), np.nanmax(ys, 0)
        p10, med, p90 = np.nanpercentile(ys, [10, 50, 90], axis=0)
    ax.fill_between(grid, lo, hi, color="tab:blue", alpha=0.13, lw=0, label=f"min-max of {len(live)} agents")
    ax.fill_between(grid, p10, p90, color="tab:blue", alpha=0.3, lw=0, label="10-90th percentile")
    ax.plot(grid, med, c="tab:blue", lw=2.0, label="median")
    for k in worst:
        if k in live:
            ax.plot(*live[k], c=colour_of(k), lw=1.1, label=label_of(k))


def _links_matrix(ax_bytes, ax_drops, last: list[dict], n_uavs: int) -> None:
    """Bytes delivered and packets dropped per link as sender x receiver matrices (system ids;
    links retired and re-made are summed)."""
    import matplotlib.pyplot as plt

    m = max([n_uavs] + [int(x[k]) for x in last for k in ("src", "dst")])
    b, d = np.zeros((m + 1, m + 1)), np.zeros((m + 1, m + 1))
    for x in last:
        b[x["src"], x["dst"]] += x["bytes"]
        d[x["src"], x["dst"]] += x.get("drops_loss", 0) + x.get("drops_queue", 0)
    ids = sorted({int(x[k]) for x in last for k in ("src", "dst")})
    lo, hi = min(ids), max(ids)
    for ax, v, title, cmap in ((ax_bytes, b, "bytes delivered", "viridis"), (ax_drops, d, "dropped packets", "magma")):
        im = ax.imshow(v[lo:hi + 1, lo:hi + 1], origin="lower", cmap=cmap, interpolation="nearest",
                       extent=(lo - 0.5, hi + 0.5, lo - 0.5, hi + 0.5))
        plt.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
        ax.set_xlabel("receiver (system id)")
        ax.set_ylabel("sender (system id)")
        ax.set_title(title, fontsize=10)
    worst = sorted(((d[s, t], s, t) for s in ids for t in ids if d[s, t] > 0), reverse=True)[:WORST_K]
    if worst:
        ax_drops.text(1.0, -0.16, "most drops: " + ", ".join(f"{s}->{t} ({v:.0f})" for v, s, t in worst),
                      transform=ax_drops.transAxes, ha="right", va="top", fontsize=7)


def plot_trajectories(run: Path, cfg: dict, summary: dict, world, mission, path: Path, *,
                      image_every_s: float = 0.5, per_uav: list[dict] | None = None) -> None:
    """The flight from above (east to the right, north up), in the viewer's colours.

    Above ``GROUP_SIZE`` UAVs every path is thin and unlabelled but for the leader's and the
    worst ``WORST_K`` UAVs' of ``per_uav`` (:func:`worst_first`), drawn and labelled as at small N."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    from sitl.camera import CameraModel, CameraPose, footprint_corners_ne
    from sitl.world import scenario_by_name

    from .rerun_log import uav_colour, uav_name

    scen = scenario_by_name(cfg["scenario"])
    rows = _truth_rows(run)
    t = np.array([r["t_s"] for r in rows])
    pos = np.array([r["pos_ned_m"] for r in rows])  # [T, N, 3]
    fig, ax = plt.subplots(figsize=(7.5, 8.0))
    (n0, n1), (e0, e1) = scen.arena_north_m, scen.arena_east_m
    ax.add_patch(Rectangle((e0, n0), e1 - e0, n1 - n0, fill=False, ec="0.5", lw=1.0))
    # the ground the leader's camera covered: its nadir footprint at the leader's true pose,
    # once per image period while airborne (the agents fly at yaw 0, north-up images)
    cam, leader_up = CameraModel(), pos[:, 0, 2] < -0.5
    gn, ge = np.meshgrid(np.arange(n0, n1, 0.1) + 0.05, np.arange(e0, e1, 0.1) + 0.05, indexing="ij")
    covered = np.zeros(gn.shape, bool)
    next_t = -1.0
    for k in np.flatnonzero(leader_up):
        if t[k] + 1e-9 < next_t:
            continue
        next_t = t[k] + image_every_s
        corners = footprint_corners_ne(cam, CameraPose(*pos[k, 0], 0.0))
        lo, hi = corners.min(0), corners.max(0)  # yaw 0: the footprint is axis-aligned
        covered |= (gn >= lo[0]) & (gn <= hi[0]) & (ge >= lo[1]) & (ge <= hi[1])
    if covered.any():
        rgba = np.zeros(covered.shape + (4,))
        rgba[..., :3] = np.array(uav_colour(0)) / 255
        rgba[..., 3] = 0.22 * covered
        ax.imshow(rgba, origin="lower", extent=(e0, e1, n0, n1), interpolation="nearest", zorder=0)
        ax.add_patch(Rectangle((0, 0), 0, 0, fc=np.array(uav_colour(0)) / 255, alpha=0.3,
                               label="seen by the leader's camera"))
    obstacles, radii = world.obstacles(0)
    for k, (c, r) in enumerate(zip(obstacles, radii)):
        ax.add_patch(Circle((c[1], c[0]), r, fc=(0.59, 0.27, 0.2), ec="none", alpha=0.85,
                            label="obstacle" if k == 0 else None))
    from autonomy.policy.env_config import EnvConfig
    from autonomy.policy.formation_geometry import template_ne_m
    tgt = world.target_ne_m[0]
    tpl = template_ne_m(cfg["n_uavs"], EnvConfig().formation_spacing_m) + tgt
    ax.plot(tpl[:, 1], tpl[:, 0], "o", mfc="none", mec=(0.16, 0.78, 0.24), ms=9, label="target formation")
    ax.plot(tgt[1], tgt[0], "*", c=(0.16, 0.78, 0.24), ms=16, label="target")
    last_maps = _last_maps(run)
    for uav, ne in last_maps.items():
        if len(ne):
            ax.plot(ne[:, 1], ne[:, 0], "+", c=np.array(uav_colour(uav)) / 255, ms=8, mew=1.5,
                    label="last map tracks (UAV colour)" if uav == min(last_maps) else None)
    n = pos.shape[1]
    many = _many(n)
    if many:
        by_uav = {r["uav"]: r for r in per_uav or []}
        highlight = [0] + [r["uav"] for r in worst_first(list(by_uav.values())) if r["uav"] != 0][:WORST_K]

        def label(i):
            r = by_uav.get(i, {})
            bits = ([f"{r['contacts']} contact{'s' if r['contacts'] != 1 else ''}"] if r.get("contacts") else []) \
                + ([f"closest {r['closest_m']:.2f} m"] if r.get("closest_m") is not None else [])
            return uav_name(i) + (f" ({', '.join(bits)})" if bits else "")
        thin = [i for i in range(n) if i not in highlight]
        for k, i in enumerate(thin):
            col = np.array(uav_colour(i)) / 255
            ax.plot(pos[:, i, 1], pos[:, i, 0], "-", c=col, lw=0.6, alpha=0.45,
                    label=f"the other {len(thin)} UAVs" if k == 0 else None)
            ax.plot(pos[0, i, 1], pos[0, i, 0], "o", c=col, ms=2.5, alpha=0.6)
            ax.plot(pos[-1, i, 1], pos[-1, i, 0], "s", c=col, ms=3.5, mec="k", mew=0.3, alpha=0.8)
    else:
        highlight, label = range(n), uav_name
    for i in highlight:
        col = np.array(uav_colour(i)) / 255
        ax.plot(pos[:, i, 1], pos[:, i, 0], "-", c=col, lw=1.8, label=label(i))
        ax.plot(pos[0, i, 1], pos[0, i, 0], "o", c=col, ms=5)
        ax.plot(pos[-1, i, 1], pos[-1, i, 0], "s", c=col, ms=7, mec="k", mew=0.6)
    hits = [(r["t_s"], i) for r in rows for i in r.get("contacts", [])]
    for k, (ts, i) in enumerate(hits):
        j = int(np.searchsorted(t, ts))
        p = pos[min(j, len(t) - 1), i]
        ax.plot(p[1], p[0], "x", c="r", ms=12, mew=2.5, label="contact" if k == 0 else None)
    if mission.started_s is not None:
        j = int(np.searchsorted(t, mission.started_s))
        c = pos[j, :, :2].mean(0)
        ax.annotate("mission start", (c[1], c[0]), xytext=(8, -14), textcoords="offset points", fontsize=8)
    ax.set_xlim(e0 - 0.5, e1 + 0.5)
    ax.set_ylim(n0 - 0.5, n1 + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ttt = summary.get("time_to_target_s")
    ax.set_title(f"{cfg['scenario']}, N={cfg['n_uavs']}, {cfg['scheme']}, seed {cfg['seed']}: {summary['result']}"
                 + (f" in {ttt:.1f} s" if ttt else "") + f"\ncollisions {summary.get('collisions', 0)}, min separation "
                 f"{summary.get('min_separation_m') or float('nan'):.2f} m  (o start, square end)"
                 + (f"\nthe leader and the worst {len(highlight) - 1} UAVs (contacts, then closest approach) drawn bold"
                    if many else ""), fontsize=10)
    _legend(ax, cap=LEGEND_MAX if many else None, loc="upper left", fontsize=7, framealpha=0.85)
    ax.grid(alpha=0.25)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def review(run: Path, *, plots: bool = True) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    cfg = json.loads((run / "config.json").read_text())
    rec = merge_and_verify(run)
    result = {"summary": summary, "recordings": rec, "plots": []}
    if not plots or not (run / "truth.jsonl").exists():
        return result
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pdir = run / "plots"
    pdir.mkdir(exist_ok=True)
    m, sep_t, sep, world = _truth_series(run, cfg)
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(m.times_s, m.formation_error_m)
    ax[0].axhline(0.5, ls="--", c="grey", lw=0.8)
    ax[0].set_ylabel("formation error (m)")
    ax[1].plot(m.times_s, m.centroid_distance_m)
    ax[1].axhline(1.0, ls="--", c="grey", lw=0.8)
    ax[1].set_ylabel("centroid to target (m)")
    ax[2].plot(sep_t, sep)
    ax[2].axhline(0.2, ls="--", c="r", lw=0.8, label="safety distance")
    ax[2].set_ylabel("min separation (m)")
    ax[2].set_xlabel("simulated time (s)")
    ax[2].legend()
    fig.suptitle(f"{cfg['scenario']}, N={cfg['n_uavs']}, {cfg['scheme']}: {summary['result']}")
    fig.tight_layout()
    fig.savefig(pdir / "formation.png", dpi=110)
    plt.close(fig)
    result["plots"].append(str(pdir / "formation.png"))
    obstacles, _ = world.obstacles(0)
    many = _many(cfg["n_uavs"])
    per_uav = per_uav_rows(run, obstacles)
    result["per_uav"] = per_uav
    import csv
    with open(pdir / "per_uav.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([h for h, _ in PER_UAV_COLUMNS])
        w.writerows([[r[k] for _, k in PER_UAV_COLUMNS] for r in worst_first(per_uav)])
    plot_trajectories(run, cfg, summary, world, m, pdir / "trajectories.png", per_uav=per_uav)
    result["plots"].insert(0, str(pdir / "trajectories.png"))

    errs = _map_errors(run, obstacles)
    if any(ts for ts, _ in errs.values()):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        if many:
            from .rerun_log import uav_colour
            mean_err = {k: float(np.mean(e)) for k, (ts, e) in errs.items() if ts}
            worst = sorted(mean_err, key=mean_err.get, reverse=True)[:WORST_K]
            _band(ax, errs, worst=worst, colour_of=lambda k: np.array(uav_colour(int(k.split("_")[1]))) / 255,
                  label_of=lambda k: f"{k} (mean {mean_err[k]:.2f} m)")
            ax.set_title(f"{len(mean_err)} agents' maps: the band, and the worst {len(worst)} by mean error", fontsize=9)
        else:
            for name, (ts, e) in errs.items():
                if ts:
                    ax.plot(ts, e, label=name)
        ax.set_xlabel("simulated time (s)")
        ax.set_ylabel("map track to nearest obstacle (m)")
        _legend(ax, cap=LEGEND_MAX if many else None, fontsize=7)
        fig.tight_layout()
        fig.savefig(pdir / "map_error.png", dpi=110)
        plt.close(fig)
        result["plots"].append(str(pdir / "map_error.png"))

    stats = run / "shim_stats.jsonl"
    if stats.exists():
        rows = [json.loads(x) for x in stats.read_text().splitlines() if x.strip()]
        if rows and rows[-1].get("links") and many:
            fig, ax = plt.subplots(1, 2, figsize=(12, 5.4))
            _links_matrix(ax[0], ax[1], rows[-1]["links"], cfg["n_uavs"])
            fig.suptitle(f"radio links of {cfg['n_uavs']} UAVs ({len(rows[-1]['links'])} link records)", fontsize=10)
            fig.tight_layout()
            fig.savefig(pdir / "links.png", dpi=110)
            plt.close(fig)
            result["plots"].append(str(pdir / "links.png"))
        elif rows and rows[-1].get("links"):
            last = rows[-1]["links"]
            names = [f"{link['src']}->{link['dst']}" for link in last]
            fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(names)), 3.5))
            ax.bar(names, [link["bytes"] for link in last], label="bytes delivered")
            ax2 = ax.twinx()
            ax2.plot(names, [link["drops_loss"] + link["drops_queue"] for link in last], "r.", label="drops")
            ax.set_ylabel("bytes")
            ax2.set_ylabel("dropped packets", color="r")
            ax.tick_params(axis="x", rotation=90, labelsize=6)
            fig.tight_layout()
            fig.savefig(pdir / "links.png", dpi=110)
            plt.close(fig)
            result["plots"].append(str(pdir / "links.png"))
    return result


COMPARE_COLUMNS = [("run", "run"), ("scheme", "scheme"), ("scenario", "scenario"), ("N", "n_uavs"), ("seed", "seed"),
                   ("result", "result"), ("time to target (s)", "time_to_target_s"),
                   ("min separation (m)", "min_separation_m"), ("collisions", "collisions"),
                   ("map error (m)", "map_error_mean_m"), ("final formation error (m)", "formation_error_final_m")]


def compare(runs: list[Path], out_dir: Path) -> dict:
    """A table and a plot of several runs' outcomes, written into ``out_dir``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    rows, curves = [], []
    for run in runs:
        s = json.loads((run / "summary.json").read_text())
        cfg = json.loads((run / "config.json").read_text())
        row = {key: s.get(key, cfg.get(key)) for _, key in COMPARE_COLUMNS}
        row["run"] = run.name
        rows.append(row)
        if (run / "truth.jsonl").exists():
            m, _, _, _ = _truth_series(run, cfg)
            t0 = m.started_s or 0.0
            curves.append((run.name, np.array(m.times_s) - t0, np.array(m.centroid_distance_m)))

    def cell(v):
        return "-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))
    head = [h for h, _ in COMPARE_COLUMNS]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    md += ["| " + " | ".join(cell(r[k]) for _, k in COMPARE_COLUMNS) + " |" for r in rows]
    (out_dir / "comparison.md").write_text("\n".join(md) + "\n")
    import csv
    with open(out_dir / "comparison.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows([[r[k] for _, k in COMPARE_COLUMNS] for r in rows])

    names = [f"{r['run']}\n({r['scheme']})" for r in rows]
    ok = [r["result"] == "success" for r in rows]
    colours = ["tab:green" if o else "tab:red" for o in ok]
    fig = plt.figure(figsize=(max(9, 1.4 * len(rows) + 4), 8))
    gs = fig.add_gridspec(2, 4, height_ratios=[1, 1])
    panels = [("time to target (s)", "time_to_target_s", None), ("min separation (m)", "min_separation_m", 0.2),
              ("map error, mean (m)", "map_error_mean_m", None), ("final formation error (m)", "formation_error_final_m", 0.5)]
    for k, (label, key, line) in enumerate(panels):
        ax = fig.add_subplot(gs[0, k])
        vals = [np.nan if r[key] is None else float(r[key]) for r in rows]
        ax.bar(range(len(rows)), vals, color=colours)
        for x, v in enumerate(vals):
            ax.text(x, 0 if np.isnan(v) else v, "-" if np.isnan(v) else f"{v:.2f}", ha="center", va="bottom", fontsize=7)
        if line is not None:
            ax.axhline(line, ls="--", c="grey", lw=0.8)
        ax.set_xticks(range(len(rows)), names, fontsize=7, rotation=30, ha="right")
        ax.set_title(label, fontsize=9)
    ax = fig.add_subplot(gs[1, :])
    for name, ts, d in curves:
        ax.plot(ts, d, label=name)
    ax.axhline(1.0, ls="--", c="grey", lw=0.8, label="success radius")
    ax.set_xlabel("time since the mission started (s)")
    ax.set_ylabel("swarm centroid to target (m)")
    ax.legend(fontsize=7)
    fig.suptitle(f"{len(rows)} runs: {sum(ok)} succeeded (green) / {len(rows) - sum(ok)} not (red)")
    fig.tight_layout()
    fig.savefig(out_dir / "comparison.png", dpi=110)
    plt.close(fig)
    return {"rows": rows, "table": "\n".join(md), "files": [str(out_dir / x) for x in
                                                            ("comparison.md", "comparison.csv", "comparison.png")]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-review", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("run_dir", nargs="+", help="run folders written by swarm-launch")
    ap.add_argument("--no-plots", action="store_true", help="merge and verify only")
    ap.add_argument("--out", default="runs/comparison", help="where the comparison of several runs goes")
    a = ap.parse_args(argv)
    runs = [Path(d) for d in a.run_dir]
    for run in runs:
        if not (run / "summary.json").exists() or not (run / "config.json").exists():
            print(f"swarm-review: error: {run} is not a run folder (no summary.json/config.json)", file=sys.stderr)
            return 2
    from autonomy.flight.run_summary import format_summary
    verified = True
    for run in runs:
        r = review(run, plots=not a.no_plots)
        if len(runs) > 1:
            print(f"== {run}")
        print(format_summary(r["summary"]))
        if r.get("per_uav"):
            print(format_per_uav(r["per_uav"], where=str(run / "plots" / "per_uav.csv")))
        rec = r["recordings"]
        print(f"recordings: {len(rec['recordings'])} merged into {rec['merged']} "
              f"({'verified' if rec['verified'] else 'NOT verified: ' + rec.get('error', '')})")
        for p in r["plots"]:
            print(f"plot: {p}")
        if rec["merged"]:
            print(f"open it with: rerun {rec['merged']}")
        verified &= rec["verified"]
    if len(runs) > 1:
        c = compare(runs, Path(a.out))
        print("== comparison")
        print(c["table"])
        for p in c["files"]:
            print(f"wrote: {p}")
    return 0 if verified else 1


if __name__ == "__main__":
    sys.exit(main())
