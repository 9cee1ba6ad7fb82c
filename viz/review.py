"""``swarm-review RUN_DIR``: merge and verify a run's Rerun recordings, print its summary, plot it.

Writes into the run folder:

- ``run.rrd``: every process's recording merged (``rerun rrd merge``) and verified
  (``rerun rrd verify``); open it with ``rerun RUN_DIR/run.rrd``;
- ``plots/formation.png``: formation error, centroid distance to target, minimum separation;
- ``plots/map_error.png``: each agent's obstacle-map error against the true obstacles;
- ``plots/links.png``: radio bytes and drops per link from the shim's statistics.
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
    r = subprocess.run([cli, "rrd", "merge", *map(str, parts), "-o", str(merged)], capture_output=True, text=True)
    if r.returncode != 0:
        out["error"] = f"rerun rrd merge failed: {r.stderr.strip()[-300:]}"
        return out
    out["merged"] = str(merged)
    v = subprocess.run([cli, "rrd", "verify", str(merged)], capture_output=True, text=True)
    out["verified"] = v.returncode == 0
    if v.returncode != 0:
        out["error"] = f"rerun rrd verify failed: {v.stderr.strip()[-300:]}"
    return out


def _truth_series(run: Path, cfg: dict):
    from autonomy.formation_env import EnvConfig
    from autonomy.launcher import Mission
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-review", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", help="a run folder written by swarm-launch")
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    run = Path(a.run_dir)
    if not (run / "summary.json").exists() or not (run / "config.json").exists():
        print(f"swarm-review: error: {run} is not a run folder (no summary.json/config.json)", file=sys.stderr)
        return 2
    from autonomy.launcher import format_summary
    r = review(run, plots=not a.no_plots)
    print(format_summary(r["summary"]))
    rec = r["recordings"]
    print(f"recordings: {len(rec['recordings'])} merged into {rec['merged']} "
          f"({'verified' if rec['verified'] else 'NOT verified: ' + rec.get('error', '')})")
    for p in r["plots"]:
        print(f"plot: {p}")
    if rec["merged"]:
        print(f"open it with: rerun {rec['merged']}")
    return 0 if rec["verified"] else 1


if __name__ == "__main__":
    sys.exit(main())
