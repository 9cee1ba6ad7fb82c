"""A PettingZoo ParallelEnv over ONE world of :class:`autonomy.policy.formation_env.FormationEnv`.

For tools that speak PettingZoo (``parallel_api_test``, other MARL libraries). The batched
env stays the training path; this wrapper runs it with ``batch_size = 1`` and maps agents
``uav_0 .. uav_{N-1}`` to the UAV axis. Actions are in the policy's units (``[-1, 1]`` per
axis, times the airframe's acceleration limit); observations are those of
:func:`autonomy.policy.observation.build_observation`, all in ``[-1, 1]``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sitl.dynamics import AIRFRAMES

from .env_config import EnvConfig
from .formation_env import FormationEnv

__all__ = ["FormationParallelEnv", "parallel_env"]


class FormationParallelEnv(ParallelEnv):
    """One world, N UAVs. All agents end together (success, collision or timeout)."""

    metadata = {"name": "semanticbc_formation_v0", "render_modes": []}

    def __init__(self, cfg: EnvConfig | None = None, *, seed: int = 0):
        cfg = cfg or EnvConfig()
        self.cfg = dataclasses.replace(cfg, batch_size=1, autoreset=False)
        self._seed = seed
        self.possible_agents = [f"uav_{i}" for i in range(self.cfg.n_uavs)]
        self.agents: list[str] = []
        dim = self.cfg.observation.obs_dim
        self._obs_space = spaces.Box(-1.0, 1.0, (dim,), np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._accel_scale = AIRFRAMES[self.cfg.airframe].max_accel_m_s2
        self._env: FormationEnv | None = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def _split(self, obs: np.ndarray) -> dict:
        return {a: np.clip(obs[0, i], -1.0, 1.0) for i, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = seed
        # a fresh env per reset: the world and noise are a function of the seed alone
        self._env = FormationEnv(self.cfg, np.random.default_rng(self._seed))
        self._seed += 1
        self.agents = list(self.possible_agents)
        obs = self._env.reset()
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if self._env is None or not self.agents:
            raise RuntimeError("call reset() before step()")
        u = np.zeros((1, self.cfg.n_uavs, 2))
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                u[0, i] = np.clip(np.asarray(actions[a], dtype=np.float64), -1.0, 1.0)
        r = self._env.step(u * self._accel_scale)
        ended = bool(r.done[0])
        obs = self._split(r.obs)
        rew = {a: float(r.reward[0, i]) for i, a in enumerate(self.possible_agents)}
        term = {a: bool(r.success[0] or r.collision[0]) and ended for a in self.possible_agents}
        trunc = {a: bool(r.timeout[0]) for a in self.possible_agents}
        info = {a: {"success": bool(r.success[0]), "collision": bool(r.collision[0]),
                    "formation_error_m": float(r.formation_error_m[0])} for a in self.possible_agents}
        if ended:
            self.agents = []
        return obs, rew, term, trunc, info

    def render(self) -> None:  # rendering lives in viz (Rerun), not here
        return None

    def close(self) -> None:
        self._env = None


def parallel_env(cfg: EnvConfig | None = None, *, seed: int = 0) -> FormationParallelEnv:
    return FormationParallelEnv(cfg, seed=seed)
