"""The world pool: worlds of one scenario drawn once and sampled on reset, with the true
shortest-path fields of each pool world (the reward's, the critic's), built once (:class:`WorldPool`).
"""

from __future__ import annotations

import numpy as np

from sitl.world import ScenarioConfig, generate_worlds

from .geodesic import FieldBank, RouteConfig

__all__ = ["WorldPool"]


class WorldPool:
    """Worlds drawn once (clear of a 16-UAV start cluster) and sampled on reset: a rejection-
    sampled dense world costs milliseconds of Python, too slow to draw at every reset."""

    def __init__(self, scenario: ScenarioConfig, size: int, rng: np.random.Generator, *, n_uavs_clear: int = 16):
        w = generate_worlds(scenario, size, rng, n_uavs=n_uavs_clear)
        self.target_ne_m, self.obstacle_ne_m = w.target_ne_m, w.obstacle_ne_m
        self.obstacle_radius_m, self.obstacle_valid = w.obstacle_radius_m, w.obstacle_valid

        self._true_banks: dict = {}

    def draw_index(self, count: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, len(self.target_ne_m), count)

    def draw(self, count: int, rng: np.random.Generator):
        i = self.draw_index(count, rng)
        return self.target_ne_m[i], self.obstacle_ne_m[i], self.obstacle_radius_m[i], self.obstacle_valid[i]

    def true_fields(self, idx: np.ndarray, scenario: ScenarioConfig, route: RouteConfig,
                    stats: dict | None = None) -> tuple[FieldBank, np.ndarray]:
        """The shortest-path fields of pool worlds ``idx`` round their true obstacles, over the
        whole arena (they depend on the world alone: the reward's without clearance cost, the
        critic's with the route config's), built once per pool world and route config, those
        due in one kernel call (``stats["truth_fields"]`` counts them). Returns the bank and
        each world's row in it (-1: no obstacle, no field)."""
        key = (route, tuple(scenario.arena_north_m), tuple(scenario.arena_east_m))
        if key not in self._true_banks:
            self._true_banks[key] = (FieldBank(len(self.target_ne_m), route.resolution_m), np.zeros(len(self.target_ne_m), bool))
        bank, built = self._true_banks[key]
        due = np.unique(np.asarray(idx)[~built[idx]])
        due = due[self.obstacle_valid[due].any(-1)]
        none = np.zeros((len(due), 2))
        bank.build(due, self.obstacle_ne_m[due], self.obstacle_radius_m[due], self.obstacle_valid[due],
                   self.target_ne_m[due], none, none, scenario.arena_north_m, scenario.arena_east_m, route, window=False)
        if stats is not None:
            stats["truth_fields"] = stats.get("truth_fields", 0) + len(due)
        built[idx] = True
        return bank, np.where(bank.filled[idx], idx, -1)
