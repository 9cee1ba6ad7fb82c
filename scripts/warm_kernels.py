"""Compile every numba kernel of the stack once, into numba's on-disk cache (``cache=True``:
``__pycache__`` beside each module), so that no flight, test or benchmark pays the compile.

A cold compile of all of them takes ~30 s of CPU here; loading them afterwards takes ~1 s.
On a fresh checkout the first process to use a kernel would compile it: an agent at take-off,
or two test workers at once. ``scripts/setup.sh`` runs this after installing; it is quick when
the cache is warm and harmless to run again (a kernel whose source changed compiles anew).

    .venv/bin/python scripts/warm_kernels.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def warm() -> dict[str, float]:
    """Run each compiled path once on tiny inputs of the types the stack uses; seconds per part."""
    sys.path.insert(0, str(ROOT))
    from autonomy.policy.env_config import EnvConfig
    from autonomy.policy.formation_env import FormationEnv
    from autonomy.policy.geodesic import RouteConfig
    from autonomy.flight.agent import _warm_planner

    out: dict[str, float] = {}
    t = time.perf_counter()
    # the training env in the shipped policy's own config: planner, footprint maps (the
    # batched obstacle map), observation rows, formation geometry; at N = 64, B = 16 the
    # batch is big enough for the compiled collision and nearest-template loops
    env_dict = dict(json.loads((ROOT / "models" / "policy_semanticbc.manifest.json").read_text())["config"]["env"])
    for n, batch in ((8, 4), (64, 16)):
        env_dict.update(batch_size=batch, n_uavs=n, scenario="dense", autoreset=True, world_pool_size=batch)
        env = FormationEnv(EnvConfig.from_dict(env_dict), np.random.default_rng(0))
        env.reset()
        acts = np.random.default_rng(1).uniform(-2, 2, (batch, n, 2))
        for _ in range(6):
            env.step(acts)
            env.global_state()
    out["env"] = time.perf_counter() - t
    t = time.perf_counter()
    _warm_planner(RouteConfig())  # the flying agent's planner queries
    out["agent planner"] = time.perf_counter() - t
    return out


def main() -> int:
    t = time.perf_counter()
    parts = warm()
    print("warm_kernels: " + ", ".join(f"{k} {v:.1f} s" for k, v in parts.items())
          + f" (total {time.perf_counter() - t:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
