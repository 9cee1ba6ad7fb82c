"""Benchmark: formation env agent-steps/s at B = 1024, N = 8, 8 obstacles, against mpe2's
simple_spread (PettingZoo parallel API, the reference MPE) in the same run.

    .venv/bin/python bench/bench_env.py [--batch 1024] [--n-uavs 8] [--steps 50]

An agent-step is one UAV advanced by one policy step, including the observation every UAV
gets and the reward (and the resets of finished worlds). Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np


def bench_formation(batch: int, n_uavs: int, steps: int, *, critic_state: bool) -> float:
    from autonomy.policy.formation_env import EnvConfig, FormationEnv

    with tempfile.TemporaryDirectory() as d:
        sc = os.path.join(d, "bench8.toml")
        with open(sc, "w") as f:
            f.write('base = "sparse"\nn_obstacles = 8\n')
        env = FormationEnv(EnvConfig(n_uavs=n_uavs, batch_size=batch, scenario=sc, world_pool_size=256),
                           np.random.default_rng(0))
        env.reset()
        rng = np.random.default_rng(1)
        acts = rng.uniform(-2, 2, (8, batch, n_uavs, 2))
        for i in range(3):
            env.step(acts[i % 8])
        t = time.perf_counter()
        for i in range(steps):
            env.step(acts[i % 8])
            if critic_state:
                env.global_state()
        dt = time.perf_counter() - t
    return batch * n_uavs * steps / dt


def bench_mpe2(n_agents: int, steps: int) -> float:
    import importlib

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
    p.add_argument("--quick", action="store_true", help="smoke run: tiny sizes (figures are not meaningful)")
    a = p.parse_args()
    if a.quick:
        a.batch, a.n_uavs, a.steps, a.mpe_steps = 16, 4, 5, 50
    import torch
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    ours = bench_formation(a.batch, a.n_uavs, a.steps, critic_state=False)
    ours_critic = bench_formation(a.batch, a.n_uavs, a.steps, critic_state=True)
    mpe = bench_mpe2(a.n_uavs, a.mpe_steps)
    res = {"batch": a.batch, "n_uavs": a.n_uavs, "obstacles": 8, "load_avg_1min_at_start": load,
           "formation_env_agent_steps_per_s": round(ours), "formation_env_with_critic_state_agent_steps_per_s": round(ours_critic),
           "mpe2_simple_spread_agent_steps_per_s": round(mpe), "ratio_ours_over_mpe2": round(ours / mpe, 1)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
