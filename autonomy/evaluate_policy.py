"""Evaluation of shipped formation policies: seeded episodes, a table, and plots.

Owns :func:`evaluate` (one setting: policy x scenario x swarm size x obstacle source, a
batch of seeded deterministic episodes through ``FormationPolicy.act``, the same call the
flying agent makes), :func:`quality_check` (the fixed set the shipped-policy test and the
manifests' floors use), and the CLI::

    policy-eval models/policy_semanticbc.pt models/policy_decaf.pt \\
        --episodes 200 --n-uavs 4 8 12 16 --scenes sparse dense --out docs

Metrics per setting: success rate (swarm at the target in formation) with a 95 % Wilson
interval, collision episodes, mean time to target over successful episodes, and the
formation error (Hausdorff, m) at the end of the episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from .formation_env import EnvConfig, FormationEnv
from .policy import FormationPolicy

__all__ = ["evaluate", "quality_check", "QUALITY_SET", "wilson_interval", "main"]

QUALITY_SET = {"scenario": "sparse", "n_uavs": 8, "episodes": 40, "seed": 2024}
"""The fixed seeded set of the shipped-policy test (small: the test budget is minutes)."""


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return float(max(0.0, c - h)), float(min(1.0, c + h))


def policy_env_config(policy: FormationPolicy, *, scenario: str, n_uavs: int, episodes: int,
                      obstacle_source: str | None = None, formation_tolerance_m: float | None = None) -> EnvConfig:
    """The environment the policy was trained for (from its manifest), at one setting."""
    base = EnvConfig.from_dict(policy.manifest.get("config", {}).get("env", {}))
    if formation_tolerance_m is not None:
        base = dataclasses.replace(base, formation_tolerance_m=formation_tolerance_m)
    src = obstacle_source or policy.manifest.get("config", {}).get("obstacle_source", base.obstacle_source)
    return dataclasses.replace(base, n_uavs=n_uavs, batch_size=episodes, scenario=scenario,
                               obstacle_source=src if scenario != "empty" else "none", autoreset=False,
                               world_pool_size=0)


def evaluate(policy: FormationPolicy, *, scenario: str, n_uavs: int, episodes: int, seed: int,
             obstacle_source: str | None = None, formation_tolerance_m: float | None = None,
             record: bool = False) -> dict:
    """Run ``episodes`` seeded episodes in parallel (one world each) until all end."""
    cfg = policy_env_config(policy, scenario=scenario, n_uavs=n_uavs, episodes=episodes, obstacle_source=obstacle_source,
                            formation_tolerance_m=formation_tolerance_m)
    env = FormationEnv(cfg, np.random.default_rng(seed))
    obs = env.reset()
    done = np.zeros(episodes, bool)
    success, collision = np.zeros(episodes, bool), np.zeros(episodes, bool)
    steps, form = np.zeros(episodes, np.int64), np.zeros(episodes)
    track = [env.state.pos_ned_m[..., :2].copy()] if record else None
    world = (env.obstacle_ne_m.copy(), env.obstacle_radius_m.copy(), env.obstacle_valid.copy(), env.target_ne_m.copy())
    while not done.all():
        a = policy.act(obs.reshape(-1, obs.shape[-1])).reshape(episodes, n_uavs, 2)
        r = env.step(a)
        new = r.done & ~done
        success |= new & r.success
        collision |= new & r.collision
        steps[new], form[new] = r.episode_steps[new], r.formation_error_m[new]
        done |= r.done
        obs = r.obs
        if record:
            track.append(env.state.pos_ned_m[..., :2].copy())
    lo, hi = wilson_interval(int(success.sum()), episodes)
    out = {"scenario": scenario, "n_uavs": n_uavs, "episodes": episodes, "seed": seed,
           "formation_tolerance_m": cfg.formation_tolerance_m,
           "obstacle_source": cfg.obstacle_source,
           "success_rate": float(success.mean()), "success_ci95": [lo, hi],
           "collision_rate": float(collision.mean()),
           "time_to_target_s": float(steps[success].mean() * cfg.dt_s) if success.any() else None,
           "formation_error_m": float(form.mean()),
           "formation_error_success_m": float(form[success].mean()) if success.any() else None}
    if record:
        out["_track"] = np.stack(track, 1)  # [B, T+1, N, 2]
        out["_world"] = world
        out["_steps"] = steps
    return out


def quality_check(policy: FormationPolicy) -> dict:
    """The fixed seeded set whose success rate the manifests' floors refer to."""
    return evaluate(policy, **QUALITY_SET)


def _table(rows: list[dict]) -> str:
    head = ("| policy | source | scene | N | success | 95 % CI | collision episodes | time to target (s) | "
            "final formation error (m) |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        t = "-" if r["time_to_target_s"] is None else f"{r['time_to_target_s']:.1f}"
        lines.append(f"| {r['policy']} | {r['obstacle_source']} | {r['scenario']} | {r['n_uavs']} | "
                     f"{100 * r['success_rate']:.1f} % | {100 * r['success_ci95'][0]:.0f}-{100 * r['success_ci95'][1]:.0f} % | "
                     f"{100 * r['collision_rate']:.1f} % | {t} | {r['formation_error_m']:.2f} |")
    return head + "\n".join(lines) + "\n"


def _plots(rows: list[dict], img: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    img.mkdir(parents=True, exist_ok=True)
    out = []
    for metric, label, fname in (("success_rate", "success rate", "policy_success.png"),
                                 ("collision_rate", "collision episodes", "policy_collisions.png"),
                                 ("time_to_target_s", "time to target (s)", "policy_time.png")):
        scenes = sorted({r["scenario"] for r in rows})
        fig, axes = plt.subplots(1, len(scenes), figsize=(5 * len(scenes), 3.6), squeeze=False)
        for ax, sc in zip(axes[0], scenes):
            for name in sorted({r["label"] for r in rows}):
                rs = sorted((r for r in rows if r["label"] == name and r["scenario"] == sc), key=lambda r: r["n_uavs"])
                ys = [np.nan if r[metric] is None else r[metric] for r in rs]
                ax.plot([r["n_uavs"] for r in rs], ys, "o-", label=name)
            ax.set_title(f"{sc} scene")
            ax.set_xlabel("swarm size N")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if metric != "time_to_target_s":
                ax.set_ylim(-0.02, 1.02)
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(img / fname, dpi=110)
        plt.close(fig)
        out.append(img / fname)
    return out


def _trajectory_plot(runs: dict[str, dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 4.4), squeeze=False)
    for ax, (name, res) in zip(axes[0], runs.items()):
        ctr, rad, val, tgt = res["_world"]
        for c, r in zip(ctr[0][val[0]], rad[0][val[0]]):
            ax.add_patch(plt.Circle((c[1], c[0]), r, color="0.5"))
        tr = res["_track"][0][: res["_steps"][0] + 1]
        for i in range(tr.shape[1]):
            ax.plot(tr[:, i, 1], tr[:, i, 0], lw=0.8)
        ax.plot(tr[-1, :, 1], tr[-1, :, 0], "k.", ms=5)
        ax.plot(tgt[0, 1], tgt[0, 0], "r*", ms=12)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Evaluate shipped formation policies on seeded episodes.")
    p.add_argument("policies", nargs="+", help="policy .pt files (each with its manifest)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--n-uavs", type=int, nargs="+", default=[4, 8, 12, 16])
    p.add_argument("--scenes", nargs="+", default=["sparse", "dense"])
    p.add_argument("--seed", type=int, default=7, help="base seed; each setting adds its own offset")
    p.add_argument("--cross", action="store_true", help="also run each policy with the other obstacle source")
    p.add_argument("--out", default="", help="folder for policy_eval.json/.md and img/ plots")
    p.add_argument("--formation-tolerance-m", type=float, default=None,
                   help="override the success tolerance of the policy's manifest (e.g. 0.5 for the strict figure)")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    rows = []
    try:
        for path in a.policies:
            pol = FormationPolicy.load(path)
            own = pol.manifest["config"].get("obstacle_source", "global")
            sources = [own] + ([{"global": "local", "local": "global"}[own]] if a.cross else [])
            for src in sources:
                for sc in a.scenes:
                    for n in a.n_uavs:
                        # the same seed for every policy: both face the same worlds
                        seed = a.seed + 1000 * n + (0 if sc == "sparse" else 500)
                        r = evaluate(pol, scenario=sc, n_uavs=n, episodes=a.episodes, seed=seed, obstacle_source=src,
                                     formation_tolerance_m=a.formation_tolerance_m)
                        r["policy"] = Path(path).stem
                        r["label"] = f"{Path(path).stem} ({src})"
                        rows.append(r)
                        print(f"{r['label']:34s} {sc:7s} N={n:2d}: success {r['success_rate']:.3f} "
                              f"collision {r['collision_rate']:.3f} time {r['time_to_target_s']} "
                              f"formation {r['formation_error_m']:.2f} m", flush=True)
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = _table(rows)
    print(table)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "policy_eval.json").write_text(json.dumps(rows, indent=1))
        (out / "policy_eval.md").write_text(table)
        _plots(rows, out / "img")
        runs = {}
        for path in a.policies:
            pol = FormationPolicy.load(path)
            runs[Path(path).stem] = evaluate(pol, scenario="dense", n_uavs=8, episodes=1, seed=a.seed, record=True)
        _trajectory_plot(runs, out / "img" / "policy_trajectories.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
