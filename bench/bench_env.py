"""Benchmark: formation env agent-steps/s against VMAS ``navigation`` (N = 8, B = 1024, CPU, one
thread) and mpe2's ``simple_spread`` (PettingZoo parallel API, the reference MPE) in the same run.

    pip install -e .[bench]        # vmas, mpe2, pettingzoo
    .venv/bin/python bench/bench_env.py [--batch 1024] [--n-uavs 8] [--steps 50] [--scenes dense wall]

An agent-step is one UAV advanced by one policy step, including the observation every UAV
gets and the reward (and the resets of finished worlds): ``FormationEnv.step`` returns the
next observation, so the timed loop is what a training rollout calls, plus ``global_state()``
for the critic where it says so. Figures:

- ``shipped``: the shipped SemanticBC-DecAF policy's own env config (its manifest: the
  leader-footprint map through measured perception, the planner on the swarm's path, geodesic
  reward and time limit) as training runs it (autoreset, a world pool of 1024 per scene), the
  critic state read every step, on each of ``--scenes``; with the field builds per world-step
  (the actors' fields, and the truth fields of new pool worlds) and the resets per step;
- ``default``: the default config (``global`` source, planner, geodesic reward) on 8
  obstacles of the sparse scene, with and without the critic state, and without the planner.

The random actions end a world every ~23 steps, far more often than a trained policy does.
Prints figures; asserts nothing. VMAS or mpe2 missing: their figures are null.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

MANIFEST = Path(__file__).resolve().parents[1] / "models" / "policy_semanticbc.manifest.json"


def shipped_env_config(batch: int, n_uavs: int, scene: str, pool: int = 1024) -> dict:
    """The shipped SemanticBC-DecAF manifest's env config, in training's settings."""
    d = dict(json.loads(MANIFEST.read_text())["config"]["env"])
    d.update(batch_size=batch, n_uavs=n_uavs, scenario=scene, autoreset=True, world_pool_size=pool)
    return d


def bench_formation(batch: int, n_uavs: int, steps: int, *, critic_state: bool, env_dict: dict | None = None,
                    **env_kw) -> dict:
    """{agent_steps_per_s, resets_per_step, field builds per world-step (actor, truth)}."""
    from autonomy.policy.env_config import EnvConfig
    from autonomy.policy.formation_env import FormationEnv

    with tempfile.TemporaryDirectory() as d:
        if env_dict is None:
            sc = os.path.join(d, "bench8.toml")
            with open(sc, "w") as f:
                f.write('base = "sparse"\nn_obstacles = 8\n')
            cfg = EnvConfig(n_uavs=n_uavs, batch_size=batch, scenario=sc, world_pool_size=256, **env_kw)
        else:
            cfg = EnvConfig.from_dict({**env_dict, **env_kw})
        env = FormationEnv(cfg, np.random.default_rng(0))
        env.reset()
        if critic_state:
            env.global_state()
        rng = np.random.default_rng(1)
        acts = rng.uniform(-2, 2, (8, batch, n_uavs, 2))
        for i in range(3):
            env.step(acts[i % 8])
            if critic_state:
                env.global_state()
        before = dict(env.route_stats)
        resets = 0
        t = time.perf_counter()
        for i in range(steps):
            r = env.step(acts[i % 8])
            resets += int(r.done.sum())
            if critic_state:
                env.global_state()
        dt = time.perf_counter() - t
    per = batch * steps
    built = {k: env.route_stats.get(k, 0) - before.get(k, 0) for k in ("fields", "truth_fields")}
    return {"agent_steps_per_s": batch * n_uavs * steps / dt, "resets_per_step": resets / steps,
            "actor_fields_per_world_step": built["fields"] / per, "truth_fields_per_world_step": built["truth_fields"] / per}


def bench_vmas(n_agents: int, batch: int, steps: int) -> float | None:
    """VMAS ``navigation`` on the CPU (one torch thread), random continuous actions, finished
    worlds reset (``reset_at``) as ours are; None when vmas is not installed."""
    try:
        import vmas
    except ImportError:
        return None
    import torch

    env = vmas.make_env("navigation", num_envs=batch, device="cpu", continuous_actions=True, seed=0,
                        n_agents=n_agents, max_steps=100)
    env.reset()
    g = torch.Generator().manual_seed(0)

    def one() -> None:
        acts = [torch.rand((batch, 2), generator=g) * 2 - 1 for _ in range(n_agents)]
        _, _, dones, _ = env.step(acts)
        for i in torch.nonzero(dones).flatten().tolist():
            env.reset_at(i)

    for _ in range(3):
        one()
    t = time.perf_counter()
    for _ in range(steps):
        one()
    return batch * n_agents * steps / (time.perf_counter() - t)


def bench_mpe2(n_agents: int, steps: int) -> float | None:
    import importlib

    try:
        importlib.import_module("mpe2")
    except ImportError:
        return None

    # mpe2 1.2 renamed simple_spread_v3 to simple_spread_v4 (same task): take what is installed
    for name in ("simple_spread_v4", "simple_spread_v3"):
        try:
            simple_spread = importlib.import_module(f"mpe2.{name}")
            break
        except ImportError:
            continue
    else:
        raise SystemExit("bench_env: mpe2 has neither simple_spread_v4 nor simple_spread_v3")
    env = simple_spread.parallel_env(N=n_agents, max_cycles=25, continuous_actions=True)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    count = 0
    t = time.perf_counter()
    for _ in range(steps):
        if not env.agents:
            env.reset()
        acts = {a: rng.uniform(0, 1, 5).astype(np.float32) for a in env.agents}
        env.step(acts)
        count += len(acts)
    return count / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--n-uavs", type=int, default=8)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--scenes", nargs="*", default=["dense", "wall"], help="scenes of the shipped config's figures")
    p.add_argument("--no-default", action="store_true", help="skip the default-config figures")
    p.add_argument("--mpe-steps", type=int, default=2000)
    p.add_argument("--vmas-steps", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="smoke run: tiny sizes (figures are not meaningful)")
    a = p.parse_args()
    if a.quick:
        a.batch, a.n_uavs, a.steps, a.mpe_steps, a.vmas_steps = 16, 4, 5, 50, 3
    import torch
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    vm = bench_vmas(8, 1024, a.vmas_steps) if not a.quick else bench_vmas(a.n_uavs, a.batch, a.vmas_steps)

    def ratio(x, y):
        return None if y is None else round(x / y, 1)

    def rounded(r: dict) -> dict:
        return {"agent_steps_per_s": round(r["agent_steps_per_s"]), "ratio_over_vmas": ratio(r["agent_steps_per_s"], vm),
                "resets_per_step": round(r["resets_per_step"], 1),
                "actor_fields_per_world_step": round(r["actor_fields_per_world_step"], 4),
                "truth_fields_per_world_step": round(r["truth_fields_per_world_step"], 4)}

    res = {"batch": a.batch, "n_uavs": a.n_uavs, "load_avg_1min_at_start": round(load, 2), "cpu_count": os.cpu_count(),
           "vmas_navigation_agent_steps_per_s": None if vm is None else round(vm)}
    pool = 64 if a.quick else 1024
    for scene in a.scenes:
        cfg = shipped_env_config(a.batch, a.n_uavs, scene, pool)
        res[f"shipped_{scene}_with_critic_state"] = rounded(bench_formation(a.batch, a.n_uavs, a.steps, critic_state=True,
                                                                            env_dict=cfg))
        res[f"shipped_{scene}_no_planner"] = rounded(bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False,
                                                                     env_dict=cfg, planner=False))
    if not a.no_default:
        res["default"] = rounded(bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False))
        res["default_with_critic_state"] = rounded(bench_formation(a.batch, a.n_uavs, a.steps, critic_state=True))
        res["default_no_planner"] = rounded(bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False, planner=False))
        mpe = bench_mpe2(a.n_uavs, a.mpe_steps)
        res["mpe2_simple_spread_agent_steps_per_s"] = None if mpe is None else round(mpe)
        res["ratio_default_over_mpe2"] = ratio(res["default"]["agent_steps_per_s"], mpe)
    res["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
