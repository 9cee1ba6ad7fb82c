"""A supervised starting point for the avoidance part (stage (b) of the policy training).

Owns :func:`field_per_row` (an analytic repulsive-and-tangential velocity field, computed
from one obstacle row of the observation and the UAV's own block only) and
:func:`fit_prior` (regresses the per-obstacle avoidance network onto it, on observations
the stage (a) policy meets among obstacles). MAPPO then trains the part from there.

Why: with the avoidance part started at zero, MAPPO left it at zero. Measured on the
velocity-action policy (``runs/x_b``, 60 iterations; earlier 300 iterations in every
accel variant): the part's output stayed below 0.03 m/s at 0.2 m from an obstacle surface
and every N = 8 evaluation episode collided. The contacts that should teach it are rare
and their penalty arrives after the action, within the noise of 8-16 agents' advantages.
A field that turns a UAV away from and round a disc is easy to write, so the learnt part
starts there instead of at zero.

The field, per obstacle, in m/s (``d`` the surface distance, ``u`` the unit vector to the
centre, ``t`` the tangent on the side the target lies, ``w = clip((R - d) / (R - d0), 0, 1)``
with ``R`` the influence distance and ``d0`` the distance of full strength)::

    v_k = w * (-push * u + turn * t)

The summed field on top of a velocity toward the target, in a hand-written controller on
the sparse scene, ended 0 of 64 episodes (N = 4) and 1-2 of 64 (N = 8) in a collision
(docs/policy.md, "Session 2").
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from .observation import ObservationConfig

__all__ = ["PriorConfig", "field_per_row", "fit_prior"]


@dataclass(frozen=True)
class PriorConfig:
    influence_m: float = 1.0
    """Surface distance R where the field starts."""
    full_m: float = 0.2
    """Surface distance d0 where it reaches full strength."""
    push_m_s: float = 1.5
    """Speed away from the centre at full strength."""
    turn_m_s: float = 1.0
    """Speed along the tangent at full strength."""
    neighbour_influence_m: float = 0.6
    """Neighbour centre distance where the neighbour field starts (the 0.5 m warning and some)."""
    neighbour_full_m: float = 0.3
    neighbour_push_m_s: float = 1.0
    """Speed away from a neighbour at full strength."""


def field_per_row(obs: torch.Tensor, obs_cfg: ObservationConfig,
                  prior: PriorConfig = PriorConfig()) -> tuple[torch.Tensor, torch.Tensor]:
    """The field of each obstacle row ``[..., K, 2]`` and each neighbour row ``[..., M, 2]``,
    m/s (zero for invalid rows)."""
    lay = obs_cfg.layout
    lead = obs.shape[:-1]
    rows = obs[..., lay.obstacles_start:].reshape(*lead, lay.max_obstacles, lay.obstacle_row)
    u = rows[..., 0:2]
    d = rows[..., 2:3] * obs_cfg.obstacle_distance_clip_m
    target_dir = obs[..., None, 2:4]
    t = torch.stack((-u[..., 1], u[..., 0]), -1)
    side = torch.where((t * target_dir).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
    w = ((prior.influence_m - d) / (prior.influence_m - prior.full_m)).clamp(0.0, 1.0)
    f_obs = rows[..., 4:5] * w * (-prior.push_m_s * u + prior.turn_m_s * side * t)
    nb = obs[..., lay.neighbours_start:lay.obstacles_start].reshape(*lead, lay.max_neighbours, lay.neighbour_row)
    rel = nb[..., 0:2] * obs_cfg.observation_distance_m
    dn = rel.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    wn = ((prior.neighbour_influence_m - dn) / (prior.neighbour_influence_m - prior.neighbour_full_m)).clamp(0.0, 1.0)
    f_nb = nb[..., 4:5] * wn * (-prior.neighbour_push_m_s * rel / dn)
    return f_obs, f_nb


def _rows(obs: torch.Tensor, start: int, count: int, width: int, self_dim: int) -> torch.Tensor:
    own = obs[:, None, :self_dim].expand(-1, count, self_dim)
    return torch.cat((own, obs[:, start:start + count * width].reshape(-1, count, width)), -1).reshape(-1, self_dim + width)


def fit_prior(actor, observations: torch.Tensor, obs_cfg: ObservationConfig, *, steps: int, seed: int,
              lr: float = 3e-3, batch: int = 2048, progress: bool = True) -> dict:
    """Regress ``actor``'s per-row avoidance networks onto :func:`field_per_row` over
    ``observations [M, obs_dim]`` (only valid rows teach). Returns the fit's RMS error (m/s)
    over valid rows at the start and the end, per network."""
    if not actor.per_obstacle:
        raise ValueError("the avoidance prior needs PolicyConfig.avoidance_arch = 'per_obstacle'")
    gen = torch.Generator().manual_seed(seed)
    lay = obs_cfg.layout
    # the networks see the observation in the actor's frame ('route': turned to the target
    # direction); the field is built from vectors of the observation alone, so the field of the
    # turned observation is the turned field
    with torch.no_grad():
        observations = actor.to_frame(observations)[0]
    f_obs, f_nb = field_per_row(observations, obs_cfg)
    sets = []
    for net, start, count, width, target, dist, cut in (
            (actor.avoidance, lay.obstacles_start, lay.max_obstacles, lay.obstacle_row, f_obs,
             lambda r: r[:, 2] * obs_cfg.obstacle_distance_clip_m, actor.avoidance_range_m),
            (actor.avoidance_nb, lay.neighbours_start, lay.max_neighbours, lay.neighbour_row, f_nb,
             lambda r: r[:, 0:2].norm(dim=-1) * obs_cfg.observation_distance_m, actor.neighbour_range_m)):
        x = _rows(observations, start, count, width, lay.self_dim)
        y = target.reshape(-1, 2) / actor.avoidance_gain
        keep = (x[:, -1] > 0) & (dist(x[:, lay.self_dim:]) < cut)  # rows past the cut-off never act
        x, y = x[keep], y[keep]
        if len(x) == 0:  # nothing came that close: that network keeps its start
            sets.append((net, x, y))
            continue
        # rows inside the field are few (most neighbours sit beyond it): draw them as often as the rest
        near = y.norm(dim=-1) > 0
        if near.any() and not near.all():
            reps = max(1, int((~near).sum() // near.sum()))
            x, y = torch.cat((x, x[near].repeat(reps, 1))), torch.cat((y, y[near].repeat(reps, 1)))
        sets.append((net, x, y))
    if all(len(x) == 0 for _, x, _ in sets):
        raise ValueError("no observation holds an obstacle or a neighbour within the avoidance ranges; "
                         "collect observations among obstacles")
    opt = torch.optim.Adam(actor.avoidance_parameters(), lr=lr)

    def rms() -> list[float]:
        with torch.no_grad():
            return [float(((net(x) - y) * actor.avoidance_gain).pow(2).sum(-1).mean().sqrt()) if len(x) else None
                    for net, x, y in sets]

    start = rms()
    bar = tqdm(range(steps), desc="avoidance prior", disable=not progress, file=sys.stderr)
    for i in bar:
        loss = 0.0
        for net, x, y in sets:
            if not len(x):
                continue
            idx = torch.randint(0, len(x), (min(batch, len(x)),), generator=gen)
            loss = loss + (net(x[idx]) - y[idx]).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        for g in opt.param_groups:
            g["lr"] = lr * max(0.05, 1.0 - i / steps)
    end = rms()
    return {"obstacle_rows": int(len(sets[0][1])), "neighbour_rows": int(len(sets[1][1])),
            "rms_start_m_s": start, "rms_end_m_s": end}
