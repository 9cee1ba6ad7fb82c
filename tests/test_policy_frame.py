"""The policy's route frame (PolicyConfig.frame = 'route'): a swarm told to fly a route in any
direction sees the same inputs as one told to fly it north, so the action turns with the world.

The observation is built by the one build_observation (as in training and flight) from a world
and from the same world turned about the UAV; the actions must be the same turned vector."""

import dataclasses

import numpy as np
import pytest
import torch

from autonomy.policy.model import Actor, FormationPolicy, PolicyConfig
from autonomy.policy.observation import build_observation

torch.set_num_threads(1)


def _turn(v: np.ndarray, ang: float) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    return np.stack((c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]), -1)


def _world(rng: np.random.Generator, ang: float, cfg: PolicyConfig, target_m: tuple = (5.0, 12.0)) -> np.ndarray:
    """One UAV at the origin among neighbours and obstacles, everything turned by ``ang``; the
    target ``target_m`` away (beyond route_frame_far_m: on the way, not arriving)."""
    nb = rng.uniform(-2.5, 2.5, (5, 2))
    nv = rng.uniform(-1, 1, (5, 2))
    ob = rng.uniform(-3, 3, (8, 2))
    ob = ob[np.linalg.norm(ob, axis=1) > 1.0]
    rad = rng.uniform(0.3, 0.6, len(ob))
    bearing = rng.uniform(-np.pi, np.pi)
    tgt = rng.uniform(*target_m) * np.array([np.cos(bearing), np.sin(bearing)])
    vel = rng.uniform(-0.8, 0.8, 2)
    return build_observation(np.zeros(2), _turn(vel, ang), _turn(nb, ang), _turn(nv, ang), np.ones(5, bool),
                             _turn(tgt, ang), _turn(ob, ang), rad, np.ones(len(ob), bool), 8, cfg.observation)


def _policy(frame: str, seed: int = 0) -> FormationPolicy:
    cfg = PolicyConfig(action="velocity", avoidance_arch="per_obstacle", formation_bounded=True, avoidance_gain=2.0,
                       frame=frame)
    torch.manual_seed(seed)
    actor = Actor(cfg)
    with torch.no_grad():  # heads start near zero (gain 0.01): make the outputs large enough to compare
        for net in (actor.formation, actor.avoidance, actor.avoidance_nb):
            net[-1].weight.mul_(60.0)
    return FormationPolicy(cfg, actor)


@pytest.mark.parametrize("seed", range(4))
def test_route_frame_policy_turns_its_action_with_the_world(seed):
    pol = _policy("route", seed)
    worst = 0.0
    for ang in np.linspace(0.3, 2 * np.pi - 0.3, 7):  # the same seeded world, unturned and turned
        o0, o1 = _world(np.random.default_rng(seed), 0.0, pol.cfg), _world(np.random.default_rng(seed), ang, pol.cfg)
        f0, a0 = pol.act_parts(o0[None])
        f1, a1 = pol.act_parts(o1[None])
        assert np.linalg.norm(f0) > 0.05 and np.linalg.norm(a0) > 1e-3  # both parts act in this world
        np.testing.assert_allclose(f1, _turn(f0, ang), atol=2e-5)
        np.testing.assert_allclose(a1, _turn(a0, ang), atol=2e-5)
        np.testing.assert_allclose(pol.act(o1[None]), _turn(pol.act(o0[None]), ang), atol=2e-5)
        worst = max(worst, float(np.abs(pol.act(o1[None]) - pol.act(o0[None])).max()))
    assert worst > 0.05  # the action really turned: the test would catch a frame that does nothing


def test_ned_frame_policy_is_not_equivariant():
    """The control: the same networks in the north/east frame do not turn their action with
    the world (which is why the shipped networks learnt a heading bias)."""
    pol = _policy("ned", 1)
    o0, o1 = _world(np.random.default_rng(1), 0.0, pol.cfg), _world(np.random.default_rng(1), 1.7, pol.cfg)
    f0, _ = pol.act_parts(o0[None])
    f1, _ = pol.act_parts(o1[None])
    assert np.abs(f1 - _turn(f0, 1.7)).max() > 1e-3


def test_route_frame_sees_the_target_straight_ahead():
    """In the route frame the networks' target direction is always the first axis."""
    pol = _policy("route")
    obs = _world(np.random.default_rng(3), 0.9, pol.cfg)
    assert obs[4] * pol.cfg.observation.target_distance_clip_m > pol.cfg.route_frame_far_m
    x, cs = pol.actor.to_frame(torch.from_numpy(obs[None]))
    np.testing.assert_allclose(x[0, 2:4].numpy(), [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(cs[0].numpy(), obs[2:4], atol=1e-6)
    # distances, radii, flags and the swarm size are not touched
    lay = pol.cfg.layout
    scalars = [4, 5] + [lay.neighbours_start + k * lay.neighbour_row + 4 for k in range(lay.max_neighbours)] + \
              [lay.obstacles_start + k * lay.obstacle_row + j for k in range(lay.max_obstacles) for j in (2, 3, 4)]
    np.testing.assert_array_equal(x[0, scalars].numpy(), obs[scalars])


def test_route_frame_turns_back_to_north_at_the_target():
    """Within route_frame_near_m of the target the swarm arranges itself into the north-up
    template: there the route-frame policy is exactly the same networks in north/east, and in
    the blend band it is neither (continuously between)."""
    route, ned = _policy("route", 2), _policy("ned", 2)
    near, far = route.cfg.route_frame_near_m, route.cfg.route_frame_far_m
    for ang in (0.4, 2.0, -2.9):
        obs = _world(np.random.default_rng(5), ang, route.cfg, target_m=(0.2, near - 0.1))
        np.testing.assert_allclose(route.act(obs[None]), ned.act(obs[None]), atol=1e-6)
        mid = _world(np.random.default_rng(5), ang, route.cfg, target_m=(near + 0.5, far - 0.5))
        assert np.abs(route.act(mid[None]) - ned.act(mid[None])).max() > 1e-4
    # continuous across the band: small steps in target distance make small steps in action
    acts = []
    for d in np.linspace(near - 0.3, far + 0.3, 60):
        obs = _world(np.random.default_rng(7), 2.5, route.cfg, target_m=(d, d))
        acts.append(route.act(obs[None])[0])
    assert np.abs(np.diff(np.array(acts), axis=0)).max() < 0.1


def test_policy_files_without_a_frame_keep_north_east():
    """Files made before the field existed load as 'ned' (their networks were trained so)."""
    d = dataclasses.asdict(PolicyConfig())
    d.pop("frame")
    assert PolicyConfig.from_dict(d).frame == "ned"
    with pytest.raises(ValueError, match="frame"):
        PolicyConfig(frame="body")
    with pytest.raises(ValueError, match="route_frame_near_m"):
        PolicyConfig(frame="route", route_frame_near_m=4.0, route_frame_far_m=3.0)
