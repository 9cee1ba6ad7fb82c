"""The agent's control step alone, offline: CPU per UAV-step on seeded flying states. Prints
figures; asserts nothing.

K followers of one host (the shipped SemanticBC-DecAF pair, N = 8 swarm, the ``sparse`` scene's
obstacles) are given seeded positions, velocities, neighbours, proximity readings and a
broadcast map with tracks, and their control steps (map predict, route, observation, actor,
shield, setpoint) run ``--steps`` times over a moving swarm. No simulator, radio or MAVLink
traffic: the autopilot link is a stand-in that records the setpoints. Process CPU
(``time.process_time``) over the steps, divided by the UAV-steps, is the figure.

    .venv/bin/python bench/bench_agent_step.py [--uavs 7] [--steps 200] [--profile]

It steps twin swarms through the same ticks, each UAV's step on its own and one batched pass
per tick (:func:`autonomy.flight.control.control_batch`, the agent host's), in alternating
blocks, and prints both figures and their ratio.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class StandInLink:
    """What ControlStep reads of an AutopilotLink (position, velocity, proximity, flavour) and
    the setpoints it sends, kept instead of sent."""

    def __init__(self, pos, vel, flavour: str = "ardupilot") -> None:
        self.pos, self.vel, self.yaw = np.array(pos, float), np.array(vel, float), 0.0
        self.flavour = flavour
        self.proximity = None
        self.sent: list = []

    def setpoint(self, mask: int, *, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)) -> None:
        self.sent.append((mask, tuple(map(float, pos)), tuple(map(float, vel)), tuple(map(float, acc))))

    def in_offboard_mode(self) -> bool:
        return True


def proximity_message(pos_ne, ob_ne, ob_r):
    """An OBSTACLE_DISTANCE reading as sitl would send it (its ray cast, its encoding)."""
    from sitl.server_sensors import PROXIMITY_SECTOR_DEG, proximity_ranges
    r = proximity_ranges(np.asarray(pos_ne, float)[None], ob_ne, ob_r, 3.0)[0]
    d = np.where(np.isfinite(r), np.clip(np.round(r * 100.0), 10, 300), 301).astype(int)
    return SimpleNamespace(distances=list(d), increment=PROXIMITY_SECTOR_DEG, increment_f=float(PROXIMITY_SECTOR_DEG),
                           angle_offset=0.0, max_distance=300)


def flying_swarm(k: int, n_uavs: int = 8, seed: int = 0):
    """``k`` follower agents (one host's, models shared) and their links, mid-mission: each knows
    the others as neighbours, has a map of the scene's obstacles and a fresh payload."""
    from autonomy.flight.agent import Agent
    from autonomy.flight.config import AgentConfig
    from autonomy.flight.control import share_route_bank
    from autonomy.flight.models import Models

    models = Models()
    agents = [Agent(AgentConfig(uav_index=i, n_uavs=n_uavs, geofence_ne_m=(-4.0, 24.0, -12.0, 12.0)), models=models)
              for i in range(1, k + 1)]
    share_route_bank(agents)  # as the agent host does
    return (agents, *prime(agents, n_uavs, seed))


def prime(agents, n_uavs: int = 8, seed: int = 0):
    """Put ``agents`` mid-mission on the ``sparse`` scene: (their links, the swarm's state)."""
    from sitl.camera import CameraPose
    from sitl.world import generate_worlds, scenario_by_name, start_positions

    rng = np.random.default_rng(seed)
    scen = scenario_by_name("sparse")
    ob_ne, ob_r = generate_worlds(scen, 1, rng, n_uavs=n_uavs).obstacles(0)
    pos = start_positions(scen, n_uavs) + [4.0, 0.0]  # on the way, with obstacles in sensor range
    vel = rng.normal(0.0, 0.3, (n_uavs, 2)) + [0.6, 0.0]
    links = []
    for a in agents:
        i = a.cfg.uav_index
        links.append(StandInLink((*pos[i], -5.0), (*vel[i], 0.0)))
        # a map with the scene's obstacles, confirmed (three frames), as a broadcast would build it
        pose = CameraPose(float(pos[0, 0]), float(pos[0, 1]), -5.0, 0.0)
        cov = a._measurement_cov(pose)
        for f in range(4):
            noisy = ob_ne + rng.normal(0.0, 0.03, ob_ne.shape)
            a.map.predict(0.1 * f)
            a.map.update((noisy, ob_r, np.ones(len(ob_r))), 0.1 * f, cov)
        a.last_payload_s = 0.3
    return links, (pos, vel, ob_ne, ob_r)


def advance(agents, links, state, t_s: float, rng) -> None:
    """One telemetry tick: the swarm moves on, each agent hears the others, a new proximity reading."""
    from autonomy.flight.neighbours import _Neighbour
    pos, vel, ob_ne, ob_r = state
    pos += 0.1 * vel
    vel += rng.normal(0.0, 0.05, vel.shape)
    for a, ap in zip(agents, links):
        i = a.cfg.uav_index
        ap.pos[:2], ap.vel[:2] = pos[i], vel[i]
        ap.proximity = proximity_message(pos[i], ob_ne, ob_r)
        a.own_ne = ap.pos[:2].copy()
        for s in range(len(pos)):
            if s != i:
                a.neighbours[s + 1] = _Neighbour(pos[s].copy(), vel[s].copy(), t_s, -5.0, t_s - 0.05)
        a.last_payload_s = t_s - 0.2  # the broadcast map stays fresh


def run(agents, links, state, steps: int, *, t0_s: float = 1.0, seed: int = 1, step=None) -> tuple[float, list]:
    """``steps`` ticks from ``t0_s``; ``step(agents, links, t)`` runs the control steps of one tick (default:
    each agent's own, in turn). Returns (process CPU s spent in the steps, the records)."""
    rng = np.random.default_rng(seed)
    step = step or (lambda ags, lks, t: [a.control(ap, t) for a, ap in zip(ags, lks)])
    cpu, records = 0.0, []
    for n in range(steps):
        t = t0_s + 0.1 * n
        advance(agents, links, state, t, rng)
        c0 = time.process_time()
        records.append(step(agents, links, t))
        cpu += time.process_time() - c0
    return cpu, records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uavs", type=int, default=7, help="followers stepped (one host's; the swarm is N = 8)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--profile", action="store_true", help="cProfile the batched steps and print the top functions")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 followers, 8 steps")
    a = ap.parse_args()
    if a.quick:
        a.uavs, a.steps = 3, 8
    import torch

    from autonomy.flight.control import control_batch
    torch.set_num_threads(1)
    batched = lambda ags, lks, t: control_batch([(ag, link, t) for ag, link in zip(ags, lks)])  # noqa: E731
    # twin swarms through the same ticks: each UAV's step on its own (the per-UAV path) and one
    # pass per tick, in alternating blocks so that a busy machine slows both alike
    one, both = flying_swarm(a.uavs), flying_swarm(a.uavs)
    run(*one, 5)  # warm-up: first calls import and fill caches
    run(*both, 5, step=batched)
    prof = cProfile.Profile() if a.profile else None
    cpu = {"one at a time": 0.0, "one pass per tick": 0.0}
    block = max(a.steps // 4, 1)
    for b in range(0, a.steps, block):
        t0 = 2.0 + 0.1 * b
        cpu["one at a time"] += run(*one, block, t0_s=t0, seed=b)[0]
        if prof:
            prof.enable()
        cpu["one pass per tick"] += run(*both, block, t0_s=t0, seed=b, step=batched)[0]
        if prof:
            prof.disable()
    if prof:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(45)
    n = a.uavs * block * len(range(0, a.steps, block))
    for k, v in cpu.items():
        print(f"{a.uavs} UAVs x {n // a.uavs} steps, {k}: {1000.0 * v / n:.3f} ms CPU per UAV-step")
    print(f"ratio {cpu['one at a time'] / cpu['one pass per tick']:.2f}x")


if __name__ == "__main__":
    main()
