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
- ``plots/links.png``: radio bytes and drops per link from the shim's statistics.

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

__all__ = ["review", "main"]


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


def plot_trajectories(run: Path, cfg: dict, summary: dict, world, mission, path: Path, *,
                      image_every_s: float = 0.5) -> None:
    """The flight from above (east to the right, north up), in the viewer's colours."""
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
    for uav, ne in _last_maps(run).items():
        if len(ne):
            ax.plot(ne[:, 1], ne[:, 0], "+", c=np.array(uav_colour(uav)) / 255, ms=8, mew=1.5,
                    label="last map tracks (UAV colour)" if uav == min(_last_maps(run)) else None)
    for i in range(pos.shape[1]):
        col = np.array(uav_colour(i)) / 255
        ax.plot(pos[:, i, 1], pos[:, i, 0], "-", c=col, lw=1.8, label=uav_name(i))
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
                 f"{summary.get('min_separation_m') or float('nan'):.2f} m  (o start, square end)", fontsize=10)
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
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
    plot_trajectories(run, cfg, summary, world, m, pdir / "trajectories.png")
    result["plots"].insert(0, str(pdir / "trajectories.png"))

    obstacles, _ = world.obstacles(0)
    errs = _map_errors(run, obstacles)
    if any(ts for ts, _ in errs.values()):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for name, (ts, e) in errs.items():
            if ts:
                ax.plot(ts, e, label=name)
        ax.set_xlabel("simulated time (s)")
        ax.set_ylabel("map track to nearest obstacle (m)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(pdir / "map_error.png", dpi=110)
        plt.close(fig)
        result["plots"].append(str(pdir / "map_error.png"))

    stats = run / "shim_stats.jsonl"
    if stats.exists():
        rows = [json.loads(x) for x in stats.read_text().splitlines() if x.strip()]
        if rows and rows[-1].get("links"):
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
