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

from .env_config import EnvConfig
from .formation_env import FormationEnv
from .map_source import FALLBACK_S
from .model import FormationPolicy

__all__ = ["evaluate", "quality_check", "QUALITY_SET", "wilson_interval", "main"]

QUALITY_SET = {"scenario": "sparse", "n_uavs": 8, "episodes": 40, "seed": 2024}
"""The fixed seeded set of the shipped-policy test (small: the test budget is minutes)."""


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of ``successes`` in ``n`` at ``z`` standard errors (1.96: 95 %),
    scipy's ``binomtest(...).proportion_ci(method="wilson")``; (0, 1) when ``n`` is 0."""
    if n == 0:
        return 0.0, 1.0
    from scipy.stats import binomtest, norm

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=2 * norm.cdf(z) - 1, method="wilson")
    return float(max(0.0, ci.low)), float(min(1.0, ci.high))


def policy_env_config(policy: FormationPolicy, *, scenario: str, n_uavs: int, episodes: int,
                      obstacle_source: str | None = None, formation_tolerance_m: float | None = None,
                      condition: dict | None = None) -> EnvConfig:
    """The environment the policy was trained for (from its manifest), at one setting.

    ``condition`` overrides env fields such as the footprint source's ``perception_scheme``,
    ``channel`` and ``snr_db``, or ``planner``."""
    base = EnvConfig.from_dict(policy.manifest.get("config", {}).get("env", {}))
    if formation_tolerance_m is not None:
        base = dataclasses.replace(base, formation_tolerance_m=formation_tolerance_m)
    if condition:
        base = dataclasses.replace(base, **condition)
    src = obstacle_source or policy.manifest.get("config", {}).get("obstacle_source", base.obstacle_source)
    return dataclasses.replace(base, n_uavs=n_uavs, batch_size=episodes, scenario=scenario,
                               obstacle_source=src if scenario != "empty" else "none", autoreset=False,
                               world_pool_size=0)


def evaluate(policy: FormationPolicy, *, scenario: str, n_uavs: int, episodes: int, seed: int,
             obstacle_source: str | None = None, formation_tolerance_m: float | None = None,
             record: bool = False, condition: dict | None = None, chunk: int = 100,
             fallback: FormationPolicy | None = None, fallback_s: float = FALLBACK_S) -> dict:
    """Run ``episodes`` seeded episodes (one world each, ``chunk`` in parallel) until all end.

    ``fallback`` (a footprint policy's DecAF, FormationPolicy.fallback()): a follower whose
    world has had no image reach the broadcast map for ``fallback_s`` (the episode's start
    counts as one) flies it instead, with local sensing and its own planner setting, as a
    flying follower does after ``swarm-agent --fallback`` seconds without a decoded payload.
    The leader (UAV 0) keeps its own camera's map in flight, so it keeps the policy."""
    if episodes > chunk and not record:
        # large batches in chunks: the same seeded stream per chunk index, bounded memory
        parts = [evaluate(policy, scenario=scenario, n_uavs=n_uavs, episodes=min(chunk, episodes - i), seed=seed + 7919 * (i // chunk),
                          obstacle_source=obstacle_source, formation_tolerance_m=formation_tolerance_m,
                          condition=condition, chunk=chunk, fallback=fallback, fallback_s=fallback_s)
                 for i in range(0, episodes, chunk)]
        return _merge(parts)
    cfg = policy_env_config(policy, scenario=scenario, n_uavs=n_uavs, episodes=episodes, obstacle_source=obstacle_source,
                            formation_tolerance_m=formation_tolerance_m, condition=condition)
    env = FormationEnv(cfg, np.random.default_rng(seed))
    obs = env.reset()
    done = np.zeros(episodes, bool)
    success, collision = np.zeros(episodes, bool), np.zeros(episodes, bool)
    steps, form = np.zeros(episodes, np.int64), np.zeros(episodes)
    track = [env.state.pos_ned_m[..., :2].copy()] if record else None
    world = (env.obstacle_ne_m.copy(), env.obstacle_radius_m.copy(), env.obstacle_valid.copy(), env.target_ne_m.copy())
    use_fallback = fallback is not None and env.maps is not None
    if use_fallback:  # policy.fallback() checked that it reads the same observation
        fb_steps = int(round(fallback_s / cfg.dt_s))
        fb_planner = EnvConfig.from_dict(fallback.manifest.get("config", {}).get("env", {})).planner
        follower = np.arange(n_uavs) > 0
    fallback_steps = 0
    while not done.all():
        a = policy.act(obs.reshape(-1, obs.shape[-1])).reshape(episodes, n_uavs, 2)
        if use_fallback:
            stale = (env.steps - env.maps.last_delivery > fb_steps) & ~done  # [B]
            if stale.any():
                o_fb = env.observe("local", planner=fb_planner)
                a_fb = fallback.act(o_fb.reshape(-1, o_fb.shape[-1])).reshape(episodes, n_uavs, 2)
                m = stale[:, None] & follower[None]
                a = np.where(m[..., None], a_fb, a)
                fallback_steps += int(m.sum())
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
           "obstacle_source": cfg.obstacle_source, "planner": cfg.planner,
           "perception_scheme": cfg.perception_scheme if cfg.obstacle_source == "footprint" else None,
           "channel": cfg.channel if cfg.obstacle_source == "footprint" else None,
           "snr_db": cfg.snr_db if cfg.obstacle_source == "footprint" else None,
           "fallback": (fallback.path.name if fallback.path else "yes") if use_fallback else None,
           "_fallback_steps": fallback_steps,
           "_n_success": int(success.sum()), "_n_collision": int(collision.sum()),
           "_time_sum": float(steps[success].sum() * cfg.dt_s), "_form_sum": float(form.sum()),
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


def _merge(parts: list[dict]) -> dict:
    n = sum(p["episodes"] for p in parts)
    k, c = sum(p["_n_success"] for p in parts), sum(p["_n_collision"] for p in parts)
    out = dict(parts[0])
    lo, hi = wilson_interval(k, n)
    out.update(episodes=n, success_rate=k / n, success_ci95=[lo, hi], collision_rate=c / n,
               time_to_target_s=sum(p["_time_sum"] for p in parts) / k if k else None,
               formation_error_m=sum(p["_form_sum"] for p in parts) / n, _n_success=k, _n_collision=c,
               _time_sum=sum(p["_time_sum"] for p in parts), _form_sum=sum(p["_form_sum"] for p in parts),
               _fallback_steps=sum(p.get("_fallback_steps", 0) for p in parts))
    out.pop("formation_error_success_m", None)
    return out


GAIN_SET = {"scenario": "wall", "n_uavs": 8, "episodes": 48, "seed": 424242}
"""The seeded set on which the shipped pair's recorded gain (SemanticBC-DecAF over DecAF, wall
scene) is re-measured by the tests; a validation-side seed, not one of policy-eval's."""


def measure_gain(informed: FormationPolicy, baseline: FormationPolicy, *, scenario: str, n_uavs: int, episodes: int,
                 seed: int) -> dict:
    """Success of each policy with its own knowledge (manifest) on the same seeded worlds."""
    a = evaluate(informed, scenario=scenario, n_uavs=n_uavs, episodes=episodes, seed=seed)
    b = evaluate(baseline, scenario=scenario, n_uavs=n_uavs, episodes=episodes, seed=seed)
    env = policy_env_config(informed, scenario=scenario, n_uavs=n_uavs, episodes=1)
    return {"set": {"scenario": scenario, "n_uavs": n_uavs, "episodes": episodes, "seed": seed},
            "informed_route_reference": env.route_reference if env.planner else None,
            "informed_success": a["success_rate"], "baseline_success": b["success_rate"],
            "informed_collision": a["collision_rate"], "baseline_collision": b["collision_rate"],
            "gain": a["success_rate"] - b["success_rate"]}


def quality_check(policy: FormationPolicy) -> dict:
    """The fixed seeded set whose success rate the manifests' floors refer to."""
    return evaluate(policy, **QUALITY_SET)


def quality_record(policy: FormationPolicy) -> dict:
    """The manifest's ``metrics.quality_check``: the quality set's figures and floors a little
    below them (the test re-runs the same seeded set; the margin only absorbs float differences
    between machines)."""
    q = quality_check(policy)
    return {"set": QUALITY_SET, "success_rate": q["success_rate"], "collision_rate": q["collision_rate"],
            "success_floor": round(max(0.0, q["success_rate"] - 0.1), 3),
            "collision_ceiling": round(min(1.0, q["collision_rate"] + 0.05), 3)}


def record_gain(models_dir: str | Path, command: str) -> dict:
    """Measure the shipped pair's gain on GAIN_SET and write ``models/policy_gain.json``, the
    figure tests/test_shipped_policies.py re-measures."""
    m = Path(models_dir)
    gain = measure_gain(FormationPolicy.load(m / "policy_semanticbc.pt"), FormationPolicy.load(m / "policy_decaf.pt"),
                        **GAIN_SET)
    gain["command"] = command
    (m / "policy_gain.json").write_text(json.dumps(gain, indent=1) + "\n")
    return gain


def _table(rows: list[dict]) -> str:
    head = ("| policy | source | scene | N | success | 95 % CI | collision episodes | time to target (s) | "
            "final formation error (m) |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        t = "-" if r["time_to_target_s"] is None else f"{r['time_to_target_s']:.1f}"
        src = r["obstacle_source"] + ("" if r.get("planner", True) else ", no planner")
        if r["obstacle_source"] == "footprint":
            src = f"footprint: {r['perception_scheme']} {r['channel']} {r['snr_db']:g} dB" + ("" if r.get("planner", True) else ", no planner")
        lines.append(f"| {r['policy']} | {src} | {r['scenario']} | {r['n_uavs']} | "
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


SCENE_SEED_OFFSET = {"sparse": 0, "dense": 500, "wall": 600, "cul_de_sac": 700, "lane": 800, "corridor": 900, "empty": 0}
"""Per-scene seed offsets of policy-eval (the test set: training uses its own seeds, the kept
iterates are picked on seed 10000 and the shipped run on seed 20000)."""
CROSS = {"footprint": ["local", "global"], "global": ["local"], "local": ["footprint"]}


def _scene_offset(scene: str) -> int:
    if scene in SCENE_SEED_OFFSET:
        return SCENE_SEED_OFFSET[scene]
    import zlib
    return 1000 + zlib.crc32(Path(scene).stem.encode()) % 97 * 10


def _label(path: str, row: dict) -> str:
    src = row["obstacle_source"]
    if src == "footprint":
        src = f"{row['perception_scheme']} {row['channel']} {row['snr_db']:g} dB"
    return f"{Path(path).stem} ({src}{'' if row['planner'] else ', no planner'})"


def _snr_plot(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sweep = [r for r in rows if r.get("sweep")]
    keys = sorted({(r["scenario"], r["n_uavs"]) for r in sweep})
    if not keys:
        return
    fig, axes = plt.subplots(len(keys), 2, figsize=(10, 3.4 * len(keys)), squeeze=False)
    for row_ax, (sc, n) in zip(axes, keys):
        for ax, ch in zip(row_ax, ("awgn", "rayleigh")):
            for scheme, style in (("codec_ppo", "o-"), ("codec_mse", "s--"), ("digital", "^:")):
                rs = sorted((r for r in sweep if r["scenario"] == sc and r["n_uavs"] == n and r["channel"] == ch
                             and r["perception_scheme"] == scheme), key=lambda r: r["snr_db"])
                if rs:
                    ax.errorbar([r["snr_db"] for r in rs], [r["success_rate"] for r in rs],
                                # clipped at 0: at 100 % the interval's upper end can round below the rate
                                yerr=np.maximum(np.array([[r["success_rate"] - r["success_ci95"][0],
                                                           r["success_ci95"][1] - r["success_rate"]] for r in rs]).T, 0.0),
                                fmt=style, capsize=3, label=f"SemanticBC-DecAF, {scheme}")
            for r in rows:
                if r["obstacle_source"] == "local" and r["scenario"] == sc and r["n_uavs"] == n:
                    ax.axhspan(r["success_ci95"][0], r["success_ci95"][1], color="0.85")
                    ax.axhline(r["success_rate"], color="k", lw=1, label=f"{r['policy']} (local)")
                    break
            ax.set_title(f"{sc}, N = {n}, {ch}")
            ax.set_xlabel("broadcast SNR (dB)")
            ax.set_ylabel("success rate")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="policy-eval", description="Evaluate shipped formation policies on seeded episodes (the test set).",
        epilog="Each policy flies with the knowledge its manifest names (SemanticBC-DecAF: the leader-footprint "
               "map at its manifest's codec, channel and SNR; DecAF: local sensing). --cross adds the other "
               "sources (the omniscient 'global' list is an ablation); --sweep adds SemanticBC-DecAF rows over "
               "schemes x channels x SNRs.")
    p.add_argument("policies", nargs="+", help="policy .pt files (each with its manifest)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--n-uavs", type=int, nargs="+", default=[4, 8, 12, 16])
    p.add_argument("--scenes", nargs="+", default=["sparse", "dense", "wall", "cul_de_sac", "lane"],
                   help="scenario names or .toml/.json scenario files")
    p.add_argument("--seed", type=int, default=7, help="base seed; each setting adds its own offset")
    p.add_argument("--cross", action="store_true", help="also run each policy with the other obstacle sources")
    p.add_argument("--planner-ablation", action="store_true", help="also run each policy with the planner toggled")
    p.add_argument("--separation-ablation", type=float, nargs="+", default=[], metavar="GAIN",
                   help="also run each policy with its action's separation layer at these gains (1/s; 0: off)")
    p.add_argument("--no-fallback", action="store_true",
                   help="footprint policies: never fly the manifest's fallback policy (DecAF) on a stale broadcast (ablation)")
    p.add_argument("--sweep", action="store_true",
                   help="footprint policies: also every --sweep-schemes x --sweep-channels x --sweep-snr condition")
    p.add_argument("--sweep-schemes", nargs="+", default=["codec_ppo", "codec_mse", "digital"])
    p.add_argument("--sweep-channels", nargs="+", default=["awgn", "rayleigh"])
    p.add_argument("--sweep-snr", type=float, nargs="+", default=[-5.0, 0.0, 5.0, 10.0, 20.0])
    p.add_argument("--sweep-n-uavs", type=int, nargs="+", default=[8], help="swarm sizes of the sweep rows")
    p.add_argument("--sweep-scenes", nargs="+", default=["wall"], help="scenes of the sweep rows")
    p.add_argument("--sweep-episodes", type=int, default=100)
    p.add_argument("--out", default="", help="folder for policy_eval.json/.md and img/ plots")
    p.add_argument("--formation-tolerance-m", type=float, default=None,
                   help="override the success tolerance of the policy's manifest (e.g. 0.5 for the strict figure)")
    p.add_argument("--beyond-trained-range", action="store_true",
                   help="also fly swarm sizes outside each policy's trained range (its manifest's n_uavs_min..max), "
                        "up to the env's 64; such rows are marked 'beyond trained N' (issue 13's N = 32 / 64 figures)")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.sweep_episodes < 1:
        p.error("--episodes and --sweep-episodes must be >= 1")
    from tqdm import tqdm
    rows = []
    try:
        pols = {path: FormationPolicy.load(path) for path in a.policies}
        fallbacks = {path: None if a.no_fallback else pol.fallback() for path, pol in pols.items()}
        trained = {path: (pol.cfg.n_uavs_min, pol.cfg.n_uavs_max) for path, pol in pols.items()}
        if a.beyond_trained_range:
            for pol in [*pols.values(), *(f for f in fallbacks.values() if f is not None)]:
                pol.cfg = dataclasses.replace(pol.cfg, n_uavs_min=2, n_uavs_max=64)
        jobs, pols_extra = [], {}
        for path, pol in pols.items():
            own = pol.manifest["config"].get("obstacle_source", "global")
            own_planner = EnvConfig.from_dict(pol.manifest["config"].get("env", {})).planner
            variants = [(own, {})] + ([(s_, {}) for s_ in CROSS.get(own, [])] if a.cross else [])
            if a.planner_ablation:
                variants += [(own, {"planner": not own_planner})]
            for src, cond in variants:
                for sc in a.scenes:
                    for n in a.n_uavs:
                        jobs.append((path, src, cond, sc, n, a.episodes, False))
            for g in a.separation_ablation:
                key = f"{path}#separation={g:g}"
                pols_extra[key] = pol.with_separation(g)
                for sc in a.scenes:
                    for n in a.n_uavs:
                        jobs.append((key, own, {}, sc, n, a.episodes, False))
            if a.sweep and own == "footprint":
                for scheme in a.sweep_schemes:
                    for ch in a.sweep_channels:
                        for snr in a.sweep_snr:
                            for sc in a.sweep_scenes:
                                for n in a.sweep_n_uavs:
                                    jobs.append((path, own, {"perception_scheme": scheme, "channel": ch, "snr_db": snr},
                                                 sc, n, a.sweep_episodes, True))
        for key, src, cond, sc, n, eps, sweep in tqdm(jobs, desc="policy-eval", unit="row", file=sys.stderr):
            # the same seed for every policy: all face the same worlds
            seed = a.seed + 1000 * n + _scene_offset(sc)
            path, _, variant = key.partition("#")
            pol = pols_extra.get(key) or pols[path]
            r = evaluate(pol, scenario=sc, n_uavs=n, episodes=eps, seed=seed, obstacle_source=src,
                         formation_tolerance_m=a.formation_tolerance_m, condition=cond,
                         fallback=fallbacks[path] if src == "footprint" else None)
            tag = f" [{variant} /s]" if variant else ""
            lo, hi = trained[path]
            if not lo <= n <= hi:
                tag += f" [beyond trained N {lo}..{hi}]"
            r["policy"] = Path(path).stem + tag
            r["separation_gain_per_s"] = pol.cfg.separation_gain_per_s
            r["label"] = _label(path, r) + tag
            r["sweep"] = sweep
            rows.append(r)
            tqdm.write(f"{r['label']:58s} {sc:10s} N={n:2d}: success {r['success_rate']:.3f} "
                       f"({r['success_ci95'][0]:.2f}-{r['success_ci95'][1]:.2f}) collision {r['collision_rate']:.3f}",
                       file=sys.stderr)
    except (ValueError, RuntimeError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = _table([r for r in rows if not r["sweep"]])
    print(table)
    if any(r["sweep"] for r in rows):
        print(_table([r for r in rows if r["sweep"]]))
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
        (out / "policy_eval.json").write_text(json.dumps(clean, indent=1))
        (out / "policy_eval.md").write_text(table + ("\n" + _table([r for r in rows if r["sweep"]]) if any(r["sweep"] for r in rows) else ""))
        _plots([r for r in rows if not r["sweep"]], out / "img")
        _snr_plot(rows, out / "img" / "policy_success_vs_snr.png")
        runs = {}
        for path, pol in pols.items():
            runs[Path(path).stem] = evaluate(pol, scenario="wall", n_uavs=8, episodes=1, seed=a.seed, record=True)
        _trajectory_plot(runs, out / "img" / "policy_trajectories.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
