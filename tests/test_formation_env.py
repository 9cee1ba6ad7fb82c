"""The batched formation env: formation error, penalties, episode rules, config validation,
PettingZoo conformance."""

import dataclasses

import numpy as np
import pytest

from autonomy.policy.env_config import EnvConfig, EnvConfigError, RewardConfig
from autonomy.policy.formation_env import FormationEnv, proximity_penalty
from autonomy.policy.formation_geometry import anchored_template_distance, formation_error, template_ne_m, template_radius_m
from sitl.world import SCENARIOS


def _hausdorff_oracle(p, q):
    d = np.linalg.norm(p[:, None] - q[None], axis=-1)
    return max(d.min(1).max(), d.min(0).max())


@pytest.mark.parametrize("n", [4, 7, 16])
def test_template_is_evenly_spaced_and_scaled_to_n(n):
    t = template_ne_m(n, 0.8)
    d = np.linalg.norm(t[:, None] - t[None], axis=-1) + np.eye(n) * 9
    assert np.median(d.min(1)) == pytest.approx(0.8)
    assert d.min() > 0.5  # no two template points inside the warning distance
    assert np.allclose(t.mean(0), 0.0)
    assert template_radius_m(16, 0.8) > template_radius_m(8, 0.8) > template_radius_m(4, 0.8)


@pytest.mark.parametrize("n", [4, 7, 16])
def test_formation_error_zero_on_shifted_permuted_template(n):
    p = np.random.default_rng(n).permutation(template_ne_m(n, 0.8)) + [5.0, -2.0]
    h, own = formation_error(p, 0.8)
    assert h == pytest.approx(0.0, abs=1e-9) and np.allclose(own, 0.0, atol=1e-9)
    np.testing.assert_allclose(anchored_template_distance(p, np.array([5.0, -2.0]), 0.8), 0.0, atol=1e-9)


def test_formation_error_matches_hausdorff_oracle_and_batches():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(5, 8, 2))
    h, own = formation_error(p, 0.8)
    for b in range(5):
        c = p[b] - p[b].mean(0)
        t = template_ne_m(8, 0.8)
        assert h[b] == pytest.approx(_hausdorff_oracle(c, t))
        np.testing.assert_allclose(own[b], np.linalg.norm(c[:, None] - t[None], axis=-1).min(1))


def test_proximity_penalty_piecewise():
    rc = RewardConfig()
    d = np.array([0.0, 0.1, 0.2, 0.3, 0.5, 1.0])
    np.testing.assert_allclose(proximity_penalty(d, rc), [24 * 0.2 + 3, 24 * 0.1 + 3, 8 * 0.3 + 1, 8 * 0.2 + 1, 0, 0])


def test_collision_ends_episode_with_penalty():
    cfg = EnvConfig(n_uavs=4, batch_size=2, scenario="empty", autoreset=False)
    env = FormationEnv(cfg, np.random.default_rng(0))
    env.reset()
    # drive UAV 0 and 1 of world 0 into each other; world 1 holds still
    p = env.state.pos_ned_m
    p[0, 1, :2] = p[0, 0, :2] + [0.25, 0.0]
    a = np.zeros((2, 4, 2))
    a[0, 0] = [2.0, 0.0]
    a[0, 1] = [-2.0, 0.0]
    done = False
    for _ in range(5):
        r = env.step(a)
        if r.done[0]:
            done = True
            break
    assert done and r.collision[0] and not r.success[0]
    assert not r.done[1]
    assert r.reward[0, 0] < -cfg.reward.collision_penalty + 1  # the one-off penalty dominates


def test_success_when_formed_at_target():
    cfg = EnvConfig(n_uavs=6, batch_size=1, scenario="empty", autoreset=False)
    env = FormationEnv(cfg, np.random.default_rng(0))
    env.reset()
    env.state.pos_ned_m[0, :, :2] = template_ne_m(6, cfg.formation_spacing_m) + env.target_ne_m[0]
    r = env.step(np.zeros((1, 6, 2)))
    assert r.success[0] and r.done[0] and not r.collision[0]
    assert r.formation_error_m[0] < 0.05
    assert np.all(r.reward[0] > cfg.reward.success_bonus - 1)
    # a finished world stays frozen without autoreset
    r2 = env.step(np.ones((1, 6, 2)))
    assert not r2.done[0] and np.all(r2.reward == 0)


def test_timeout_and_autoreset():
    cfg = EnvConfig(n_uavs=4, batch_size=3, scenario="sparse", max_steps=5, route_time_scale=False)
    env = FormationEnv(cfg, np.random.default_rng(2))
    env.reset()
    start = env.state.pos_ned_m.copy()
    for t in range(5):
        r = env.step(np.zeros((3, 4, 2)))
    assert r.done.all() and r.timeout.all() and (r.episode_steps == 5).all()
    np.testing.assert_allclose(env.state.pos_ned_m[..., 2], start[..., 2])  # back at the start altitude
    assert (env.steps == 0).all()


def test_obstacle_sources():
    cfg = EnvConfig(n_uavs=4, batch_size=4, scenario="dense", obstacle_source="local", sensing_radius_m=1.0)
    env = FormationEnv(cfg, np.random.default_rng(3))
    env.reset()
    _, _, val = env.visible_obstacles("local")
    p = env.state.pos_ned_m[..., :2]
    d = np.linalg.norm(env.obstacle_ne_m[:, None] - p[:, :, None], axis=-1) - env.obstacle_radius_m[:, None]
    assert np.array_equal(val, env.obstacle_valid[:, None] & (d <= 1.0))
    ctr, _, gval = env.visible_obstacles("global")
    assert gval.sum() > 0.9 * env.obstacle_valid.sum() * 4  # 2 % misses
    err = (ctr[:, 0] - env.obstacle_ne_m)[env.obstacle_valid]
    assert 0.05 < err.std() < 0.2  # the 0.1 m placeholder noise
    assert env.global_state().shape == (4, 4, cfg.observation.obs_dim + 8)


def test_same_seed_same_episode():
    def run():
        env = FormationEnv(EnvConfig(n_uavs=5, batch_size=2, scenario="sparse"), np.random.default_rng(7))
        obs = [env.reset()]
        for _ in range(3):
            obs.append(env.step(np.full((2, 5, 2), 0.5)).obs)
        return np.stack(obs)
    assert np.array_equal(run(), run())


def test_config_validation():
    with pytest.raises(EnvConfigError, match=r"unknown keys \['n_uav'\]; allowed keys are .*'n_uavs'"):
        EnvConfig.from_dict({"n_uav": 4})
    with pytest.raises(EnvConfigError, match="obstacle_source"):
        EnvConfig(obstacle_source="perfect")
    with pytest.raises(EnvConfigError, match="n_uavs"):
        EnvConfig(n_uavs=1)
    with pytest.raises(EnvConfigError, match=r"EnvConfig.reward: unknown keys \['formation'\]"):
        EnvConfig(reward={"formation": 1.0})
    with pytest.raises(EnvConfigError, match="start_jitter_m"):
        EnvConfig(start_jitter_m=0.4)
    with pytest.raises(Exception, match="unknown scenario"):
        EnvConfig(scenario="nowhere")
    env = FormationEnv(EnvConfig(n_uavs=4, batch_size=1), np.random.default_rng(0))
    env.reset()
    with pytest.raises(EnvConfigError, match="shape"):
        env.step(np.zeros((1, 5, 2)))
    with pytest.raises(EnvConfigError, match="NaN"):
        env.step(np.full((1, 4, 2), np.nan))


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_every_scenario_runs(scenario):
    env = FormationEnv(EnvConfig(n_uavs=4, batch_size=2, scenario=scenario), np.random.default_rng(0))
    obs = env.reset()
    r = env.step(np.zeros((2, 4, 2)))
    assert obs.shape == r.obs.shape and np.isfinite(r.reward).all()


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from autonomy.policy.pettingzoo_env import parallel_env
    parallel_api_test(parallel_env(EnvConfig(n_uavs=4, scenario="sparse", max_steps=30), seed=3), num_cycles=100)


def test_assigned_template_distance_is_the_optimal_assignment():
    import itertools

    from autonomy.policy.formation_geometry import assigned_template_distance
    rng = np.random.default_rng(5)
    p = rng.normal(size=(3, 5, 2)) + [2.0, 1.0]
    tgt = np.array([[2.0, 1.0]] * 3)
    got = assigned_template_distance(p, tgt, 0.8)
    t = template_ne_m(5, 0.8) + [2.0, 1.0]
    for b in range(3):
        d = np.linalg.norm(p[b][:, None] - t[None], axis=-1)
        best = min(sum(d[i, perm[i]] for i in range(5)) for perm in itertools.permutations(range(5)))
        assert got[b].sum() == pytest.approx(best)
    skipped = assigned_template_distance(p, tgt, 0.8, np.array([True, False, True]))
    assert np.isinf(skipped[1]).all() and np.allclose(skipped[[0, 2]], got[[0, 2]])


def test_critic_state_reuses_the_steps_formation_error_only_for_the_same_positions():
    env = FormationEnv(EnvConfig(n_uavs=6, batch_size=8, scenario="dense", max_steps=12, world_pool_size=0),
                       np.random.default_rng(2))
    env.reset()
    rng = np.random.default_rng(3)
    resets = 0
    for _ in range(30):
        r = env.step(rng.uniform(-2, 2, (env.b, env.n, 2)))
        resets += int(r.done.sum())
        memo = env.global_state()
        env._formation_now = None
        np.testing.assert_array_equal(memo, env.global_state())
    env.step(np.zeros((env.b, env.n, 2)))
    env.state.pos_ned_m[0, 1, :2] += 0.3  # moved by hand: the step's figures no longer hold
    assert env._formation_now is not None
    moved = env.global_state()
    env._formation_now = None
    np.testing.assert_array_equal(moved, env.global_state())
    assert resets > 0
