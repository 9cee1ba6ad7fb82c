"""The action's separation layer leaves out rows that are near nowhere in the batch: the
result must be bit-identical to the plain cyclic projection over every row."""

import numpy as np
import pytest
import torch

from autonomy.policy.model import FormationPolicy


def _all_rows(actor, v_des, v, obs):
    """The layer as first written: every row in every round (the reference)."""
    lead = obs.shape[:-1]
    nb = obs[..., actor.neighbours_start:actor.obstacles_start].reshape(*lead, actor.n_neighbours, actor.neighbour_row).clone()
    rel = nb[..., 0:2] * actor.neighbour_scale_m
    v_nb = v[..., None, :] + nb[..., 2:4] * (2.0 * actor.max_speed)
    d = rel.norm(dim=-1)
    u = [rel / d.clamp(min=1e-6)[..., None]]
    act = [(nb[..., -1] > 0.5) & (d < actor.separation_range_m)]
    cap = [actor.separation_gain * (d - actor.separation_min_m) + (v_nb * u[0]).sum(-1)]
    ob = obs[..., actor.obstacles_start:].reshape(*lead, actor.n_obstacles, actor.obstacle_row)
    gap = ob[..., 2] * actor.obstacle_clip_m
    u.append(ob[..., 0:2] / ob[..., 0:2].norm(dim=-1, keepdim=True).clamp(min=1e-6))
    act.append((ob[..., -1] > 0.5) & (gap < actor.separation_range_m))
    cap.append(actor.separation_gain * (gap - actor.separation_obstacle_margin_m))
    u, act, cap = torch.cat(u, -2), torch.cat(act, -1), torch.cat(cap, -1)
    for _ in range(actor.separation_rounds):
        for k in range(u.shape[-2]):
            excess = (v_des * u[..., k, :]).sum(-1) - cap[..., k]
            excess = torch.where(act[..., k], excess.clamp(min=0.0), torch.zeros_like(excess))
            v_des = v_des - excess[..., None] * u[..., k, :]
    return v_des


@pytest.mark.parametrize("batch", [1, 3, 257])
def test_skipping_rows_near_nowhere_is_bit_identical(batch):
    actor = FormationPolicy.load("models/policy_semanticbc.pt").actor
    assert actor.separation_gain > 0 and actor.n_obstacles
    g = torch.Generator().manual_seed(batch)
    dim = actor.obstacles_start + actor.n_obstacles * actor.obstacle_row
    obs = torch.rand(batch, dim, generator=g) * 2 - 1
    # validity flags mostly off, a few rows near (as in flight), and distances spread over the range
    lead = (batch,)
    nb = obs[:, actor.neighbours_start:actor.obstacles_start].reshape(*lead, actor.n_neighbours, actor.neighbour_row).clone()
    nb[..., -1] = (torch.rand(*lead, actor.n_neighbours, generator=g) < 0.3).float()
    nb[..., 0:2] *= 0.3
    ob = obs[:, actor.obstacles_start:].reshape(*lead, actor.n_obstacles, actor.obstacle_row).clone()
    ob[..., -1] = (torch.rand(*lead, actor.n_obstacles, generator=g) < 0.2).float()
    ob[..., 2] = ob[..., 2].abs() * 0.5
    # the first UAV closes fast on a neighbour 0.05 m inside the layer's range: a row that must act
    nb[0, 0, :] = 0.0
    nb[0, 0, 0] = (actor.separation_range_m - 0.05) / actor.neighbour_scale_m
    nb[0, 0, -1] = 1.0
    obs[:, actor.neighbours_start:actor.obstacles_start] = nb.reshape(batch, -1)
    obs[:, actor.obstacles_start:] = ob.reshape(batch, -1)
    v_des = torch.rand(batch, 2, generator=g) * 2 - 1
    v = torch.rand(batch, 2, generator=g) * 2 - 1
    v_des[0], v[0] = torch.tensor([actor.max_speed, 0.0]), 0.0
    ref = _all_rows(actor, v_des.clone(), v, obs)
    got = actor.separate(v_des.clone(), v, obs)
    assert not torch.equal(ref, v_des), "no row was active: the test would prove nothing"
    assert torch.equal(got, ref)
    # and with nothing near at all, the layer passes the velocity through untouched
    obs_far = obs.clone()
    obs_far[:, actor.neighbours_start:] = 0.0
    assert torch.equal(actor.separate(v_des.clone(), v, obs_far), v_des)
    assert np.isfinite(got.numpy()).all()
