"""Benchmark: formation env agent-steps/s at B = 1024, N = 8, 8 obstacles, against VMAS
``navigation`` (N = 8, B = 1024, CPU, one thread) and mpe2's ``simple_spread`` (PettingZoo
parallel API, the reference MPE) in the same run.

    pip install -e .[bench]        # vmas, mpe2, pettingzoo
    .venv/bin/python bench/bench_env.py [--batch 1024] [--n-uavs 8] [--steps 50]

An agent-step is one UAV advanced by one policy step, including the observation every UAV
gets and the reward (and the resets of finished worlds): ``FormationEnv.step`` returns the
next observation, so the timed loop is what a training rollout calls (plus
``global_state()`` for the critic in the second figure). The env is the default config
(``global`` source, route planner on, geodesic reward) at the issue's B, N, K; the random
actions end a world every ~23 steps, far more often than a trained policy does, and every
new episode builds its planner field: ``resets_per_step`` says how many. The no-planner
figure is the DecAF training setting's cost (local sensing, no planner). Prints figures;
asserts nothing. VMAS or mpe2 missing: their figures are null.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np


def bench_formation(batch: int, n_uavs: int, steps: int, *, critic_state: bool, **env_kw) -> tuple[float, float]:
    """(agent-steps/s, worlds reset per step)."""
    from autonomy.policy.env_config import EnvConfig
    from autonomy.policy.formation_env import FormationEnv

    with tempfile.TemporaryDirectory() as d:
        sc = os.path.join(d, "bench8.toml")
        with open(sc, "w") as f:
            f.write('base = "sparse"\nn_obstacles = 8\n')
        env = FormationEnv(EnvConfig(n_uavs=n_uavs, batch_size=batch, scenario=sc, world_pool_size=256, **env_kw),
                           np.random.default_rng(0))
        env.reset()
        rng = np.random.default_rng(1)
        acts = rng.uniform(-2, 2, (8, batch, n_uavs, 2))
        for i in range(3):
            env.step(acts[i % 8])
        resets = 0
        t = time.perf_counter()
        for i in range(steps):
            r = env.step(acts[i % 8])
            resets += int(r.done.sum())
            if critic_state:
                env.global_state()
        dt = time.perf_counter() - t
    return batch * n_uavs * steps / dt, resets / steps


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
    p.add_argument("--mpe-steps", type=int, default=2000)
    p.add_argument("--vmas-steps", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="smoke run: tiny sizes (figures are not meaningful)")
    a = p.parse_args()
    if a.quick:
        a.batch, a.n_uavs, a.steps, a.mpe_steps, a.vmas_steps = 16, 4, 5, 50, 3
    import torch
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    ours, resets = bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False)
    ours_critic, _ = bench_formation(a.batch, a.n_uavs, a.steps, critic_state=True)
    no_planner, _ = bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False, planner=False)
    vm = bench_vmas(a.n_uavs, a.batch, a.vmas_steps)
    mpe = bench_mpe2(a.n_uavs, a.mpe_steps)

    def ratio(x, y):
        return None if y is None else round(x / y, 1)

    res = {"batch": a.batch, "n_uavs": a.n_uavs, "obstacles": 8, "load_avg_1min_at_start": round(load, 2),
           "cpu_count": os.cpu_count(), "formation_env_agent_steps_per_s": round(ours),
           "formation_env_with_critic_state_agent_steps_per_s": round(ours_critic),
           "formation_env_no_planner_agent_steps_per_s": round(no_planner),
           "resets_per_step": round(resets, 1),
           "vmas_navigation_agent_steps_per_s": None if vm is None else round(vm),
           "mpe2_simple_spread_agent_steps_per_s": None if mpe is None else round(mpe),
           "ratio_ours_over_vmas": ratio(ours, vm), "ratio_ours_over_mpe2": ratio(ours, mpe),
           "ratio_ours_with_critic_state_over_vmas": ratio(ours_critic, vm),
           "load_avg_1min_at_end": round(os.getloadavg()[0], 2)}
    print(json.dumps(res, indent=1))

if __name__ == "__main__":
    main()
