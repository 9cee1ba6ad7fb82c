"""The environments MAPPO trains and evaluates in: :func:`env_config` (EnvConfig from Args),
:class:`EnvSet` (one persistent batched env per scenario and N, on shared world pools) and
:func:`evaluate_actor` (deterministic, seeded evaluation episodes).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .env_config import EnvConfig, PerceptionErrorModel, RewardConfig
from .formation_env import FormationEnv
from .mappo_args import Args
from .model import Actor
from .world_pool import WorldPool

__all__ = ["env_config", "EnvSet", "evaluate_actor"]


def env_config(args: Args, scenario: str, n_uavs: int, batch: int, *, train: bool) -> EnvConfig:
    """The one place the training and evaluation environments are configured from Args."""
    cfg = EnvConfig(n_uavs=n_uavs, batch_size=batch, scenario=scenario,
                     obstacle_source=args.obstacle_source if scenario != "empty" else "none",
                     perception_scheme=args.perception_scheme, channel=args.channel, snr_db=args.snr_db,
                     planner=args.planner,
                     sensing_radius_m=args.sensing_radius_m, formation_tolerance_m=args.formation_tolerance_m,
                     perception=PerceptionErrorModel(position_std_m=args.perception_std_m,
                                                     miss_probability=args.perception_miss_probability),
                     reward=RewardConfig(closing_weight=args.closing_weight, uav_closing_weight=args.uav_closing_weight),
                     end_on_collision=args.end_on_collision_train if train else True, autoreset=train)
    if train:  # the training jitter, or the scenario's own where that is larger
        cfg = dataclasses.replace(cfg, target_jitter_m=max(args.target_jitter_m, cfg.scenario_config.target_jitter_m))
    return cfg


class EnvSet:
    """One persistent batched env per (scenario, N), each sharing its scenario's world pool."""

    def __init__(self, args: Args, rng: np.random.Generator):
        self.args, self.rng = args, rng
        self.pools: dict[str, WorldPool] = {}
        self.envs: dict[tuple[str, int], tuple[FormationEnv, np.ndarray]] = {}

    def get(self, scenario: str, n: int) -> tuple[FormationEnv, np.ndarray]:
        key = (scenario, n)
        if key not in self.envs:
            cfg = env_config(self.args, scenario, n, self.args.num_envs, train=True)
            if scenario not in self.pools:
                self.pools[scenario] = WorldPool(cfg.scenario_config, self.args.world_pool, self.rng)
            env = FormationEnv(cfg, self.rng, pool=self.pools[scenario])
            self.envs[key] = (env, env.reset())
        return self.envs[key]

    def put(self, scenario: str, n: int, env: FormationEnv, obs: np.ndarray) -> None:
        self.envs[(scenario, n)] = (env, obs)


@torch.no_grad()
def evaluate_actor(actor: Actor, args: Args, scenario: str, n_uavs: int, episodes: int, seed: int,
                   *, avoidance_on: bool = True, obstacle_source: str | None = None) -> dict:
    """Deterministic episodes (policy mean) from seeded worlds; success/collision/time/formation."""
    a = args if obstacle_source is None else dataclasses.replace(args, obstacle_source=obstacle_source)
    cfg = env_config(a, scenario, n_uavs, episodes, train=False)
    env = FormationEnv(cfg, np.random.default_rng(seed))
    obs = env.reset()
    success = np.zeros(episodes, bool)
    collision = np.zeros(episodes, bool)
    steps = np.zeros(episodes, np.int64)
    form = np.zeros(episodes)
    done = np.zeros(episodes, bool)
    while not done.all():
        o = torch.from_numpy(obs.reshape(-1, obs.shape[-1]))
        a_cmd = actor.to_accel(actor.mean(o, avoidance_on), o).numpy()
        r = env.step(a_cmd.reshape(episodes, n_uavs, 2).astype(np.float64))
        new = r.done & ~done
        success |= new & r.success
        collision |= new & r.collision
        steps[new] = r.episode_steps[new]
        form[new] = r.formation_error_m[new]
        done |= r.done
        obs = r.obs
    dt = cfg.dt_s
    return {"episodes": int(episodes), "success_rate": float(success.mean()), "collision_rate": float(collision.mean()),
            "time_to_target_s": float(steps[success].mean() * dt) if success.any() else None,
            "final_formation_error_m": float(form.mean())}
