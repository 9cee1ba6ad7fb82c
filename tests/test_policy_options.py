"""The policy options added after the first shipped files: the velocity action, the bounded
formation part, the per-row avoidance part, the analytic avoidance prior, the closing-speed
reward term, and a trainer run that uses them all."""

import json

import numpy as np
import pytest
import torch

from autonomy.policy.avoidance_prior import PriorConfig, field_per_row, fit_prior
from autonomy.policy.env_config import EnvConfig, RewardConfig
from autonomy.policy.formation_env import FormationEnv
from autonomy.policy.mappo import collect_prior_observations, main
from autonomy.policy.mappo_args import Args
from autonomy.policy.observation import ObservationConfig, build_observation
from autonomy.policy.model import Actor, FormationPolicy, PolicyConfig
from sitl.dynamics import AIRFRAMES

VEL = PolicyConfig(action="velocity", avoidance_gain=2.0, avoidance_arch="per_obstacle", formation_bounded=True)


def _obs(vel=(0.0, 0.0), obstacles=(), neighbours=(), target=(10.0, 0.0), n=8):
    ob = np.array([o[:2] for o in obstacles], float).reshape(-1, 2)
    rad = np.array([o[2] for o in obstacles], float)
    nb = np.array(neighbours, float).reshape(-1, 2)
    return build_observation(np.zeros(2), np.asarray(vel, float), nb, np.zeros_like(nb), np.ones(len(nb), bool),
                             np.asarray(target, float), ob, rad, np.ones(len(rad), bool), n, ObservationConfig())


def test_velocity_action_reaches_the_asked_velocity_through_the_simulator_dynamics():
    """Actor.to_accel imitates the airframe's own velocity loop: held for 3 s, a desired
    velocity of 0.6 m/s east is flown at that speed by sitl's acceleration-mode dynamics."""
    torch.manual_seed(0)
    actor = Actor(VEL)
    env = FormationEnv(EnvConfig(n_uavs=4, batch_size=2, scenario="empty", obstacle_source="none"),
                       np.random.default_rng(0))
    obs = env.reset()
    u = torch.tensor([0.0, 0.6]).expand(8, 2)
    for _ in range(30):
        o = torch.from_numpy(obs.reshape(8, -1))
        obs = env.step(actor.to_accel(u, o).numpy().reshape(2, 4, 2).astype(np.float64)).obs
    np.testing.assert_allclose(env.state.vel_ned_m_s[..., :2].reshape(-1, 2), [[0.0, 0.6]] * 8, atol=0.01)


def test_velocity_action_clips_speed_and_acceleration():
    actor = Actor(VEL)
    o = torch.from_numpy(_obs()[None].astype(np.float32))
    a = actor.to_accel(torch.tensor([[5.0, 0.0]]), o)  # asks for 5 m/s from rest
    assert abs(float(a.norm()) - AIRFRAMES["quad_1kg"].max_accel_m_s2) < 1e-5
    # already at the speed limit, asking for more adds only the drag feed-forward
    o = torch.from_numpy(_obs(vel=(1.0, 0.0))[None].astype(np.float32))
    a = actor.to_accel(torch.tensor([[5.0, 0.0]]), o)
    assert float(a[0, 0]) == pytest.approx(VEL.drag_per_s * 1.0, abs=1e-5)


def test_bounded_formation_part_stays_below_the_limit():
    actor = Actor(VEL)
    with torch.no_grad():
        actor.formation[-1].weight.mul_(1e4)
    f, _ = actor.parts(torch.randn(64, VEL.layout.obs_dim))
    assert (f.norm(dim=-1) <= 1.0 + 1e-6).all() and (f.norm(dim=-1) > 0.5).any()


def test_per_row_avoidance_ignores_invalid_rows_and_row_order():
    torch.manual_seed(1)
    actor = Actor(VEL)
    with torch.no_grad():
        actor.avoidance[-1].weight.normal_()
        actor.avoidance_nb[-1].weight.normal_()
    lay = VEL.layout
    none = torch.from_numpy(_obs()[None].astype(np.float32))
    assert torch.equal(actor.parts(none)[1], torch.zeros(1, 2))  # nothing in view: exactly zero
    o = _obs(obstacles=[(1.5, 0.3, 0.6), (0.5, -2.0, 0.8)], neighbours=[(0.4, 0.2)])
    swapped = o.copy()
    s, w = lay.obstacles_start, lay.obstacle_row
    swapped[s:s + w], swapped[s + w:s + 2 * w] = o[s + w:s + 2 * w], o[s:s + w]
    # neighbour rows act in open space too, even with avoidance_gated (which gates 'mlp' parts only)
    gated = Actor(PolicyConfig(**{**VEL.to_dict(), "avoidance_gated": True}))
    gated.load_state_dict(actor.state_dict())
    close = torch.from_numpy(_obs(neighbours=[(0.3, 0.0)])[None].astype(np.float32))
    assert float(gated.parts(close)[1].detach().norm()) > 0
    far = torch.from_numpy(_obs(obstacles=[(3.0, 0.0, 0.6)], neighbours=[(1.2, 0.0)])[None].astype(np.float32))
    assert torch.equal(actor.parts(far)[1], torch.zeros(1, 2))  # beyond the cut-off ranges: exactly zero
    a1 = actor.parts(torch.from_numpy(o[None].astype(np.float32)))[1]
    a2 = actor.parts(torch.from_numpy(swapped[None].astype(np.float32)))[1]
    torch.testing.assert_close(a1, a2)
    assert float(a1.detach().norm()) > 0


def test_prior_field_turns_away_from_an_obstacle_toward_the_target_side():
    cfg = ObservationConfig()
    # obstacle ahead (north), slightly to the east; the target is north-west
    o = torch.from_numpy(_obs(obstacles=[(1.0, 0.2, 0.6)], target=(10.0, -3.0))[None].astype(np.float32))
    f_obs, f_nb = field_per_row(o, cfg)
    v = f_obs[0, 0]
    assert v[0] < 0 and v[1] < 0  # back off and slip west, round the side the target is on
    assert torch.equal(f_obs[0, 1:], torch.zeros(5, 2)) and torch.equal(f_nb, torch.zeros(1, 6, 2))
    far = torch.from_numpy(_obs(obstacles=[(5.0, 0.0, 0.6)])[None].astype(np.float32))
    assert torch.equal(field_per_row(far, cfg)[0], torch.zeros(1, 6, 2))  # beyond the influence distance
    close_nb = torch.from_numpy(_obs(neighbours=[(0.35, 0.0)])[None].astype(np.float32))
    nb = field_per_row(close_nb, cfg, PriorConfig())[1][0, 0]
    assert nb[0] < -0.5 and abs(float(nb[1])) < 1e-6  # pushed straight away from the neighbour


def test_fit_prior_learns_the_field():
    torch.manual_seed(2)
    actor = Actor(VEL)
    args = Args(action="velocity", avoidance_arch="per_obstacle", formation_bounded=True, avoidance_gain=2.0,
                n_uavs_min=4, n_uavs_max=4, scenarios_bc="dense")
    with torch.no_grad():
        actor.formation[-1].bias.copy_(torch.tensor([2.0, 0.0]))  # fly north, into the obstacle zone
    obs = collect_prior_observations(actor, args, np.random.default_rng(0), worlds=4, steps=100)
    fit = fit_prior(actor, obs, VEL.observation, steps=400, seed=0, progress=False)
    assert fit["obstacle_rows"] > 1000
    assert fit["rms_end_m_s"][0] < 0.35 * fit["rms_start_m_s"][0]
    assert fit["rms_end_m_s"][1] < fit["rms_start_m_s"][1]


def test_closing_weight_penalises_flying_at_an_obstacle_more_than_away_from_it():
    rewards = []
    for sign in (1.0, -1.0):
        env = FormationEnv(EnvConfig(n_uavs=2, batch_size=1, scenario="sparse", obstacle_source="global",
                                     reward=RewardConfig(closing_weight=4.0)), np.random.default_rng(3))
        env.reset()
        p = env.state.pos_ned_m[0, :, :2]
        env.obstacle_ne_m[0, 0] = p[0] + [0.9, 0.0]  # 0.4 m surface gap ahead of UAV 0
        env.obstacle_radius_m[0, 0] = 0.5
        env.obstacle_valid[0] = False
        env.obstacle_valid[0, 0] = True
        env.state.vel_ned_m_s[0, 0, :2] = [sign * 0.8, 0.0]
        rewards.append(env.step(np.zeros((1, 2, 2))).reward[0, 0])
    assert rewards[0] < rewards[1] - 0.5


def test_uav_closing_weight_prices_closing_on_a_neighbour_and_nothing_else():
    """Two UAVs 0.3 m apart (inside the 0.5 m warning band): closing on each other costs more
    with the weight than without; moving apart, or the same closing 0.7 m apart, costs the same."""
    def reward(weight, sign, gap_m):
        env = FormationEnv(EnvConfig(n_uavs=2, batch_size=1, scenario="empty", obstacle_source="none",
                                     reward=RewardConfig(uav_closing_weight=weight)), np.random.default_rng(3))
        env.reset()
        env.state.pos_ned_m[0, 1, :2] = env.state.pos_ned_m[0, 0, :2] + [0.0, gap_m]
        env.state.vel_ned_m_s[0, 0, :2] = [0.0, sign * 0.5]
        return env.step(np.zeros((1, 2, 2))).reward[0, 0]
    assert reward(8.0, 1.0, 0.3) < reward(0.0, 1.0, 0.3) - 0.2
    assert reward(8.0, -1.0, 0.3) == pytest.approx(reward(0.0, -1.0, 0.3))
    assert reward(8.0, 1.0, 0.7) == pytest.approx(reward(0.0, 1.0, 0.7))


def test_trainer_runs_with_every_new_option(tmp_path):
    out = tmp_path / "v.pt"
    argv = ["--iters-a", "2", "--iters-b", "2", "--iters-c", "2", "--num-envs", "4", "--num-steps", "8",
            "--eval-every", "2", "--eval-episodes", "2", "--checkpoint-every", "2", "--n-uavs-min", "4",
            "--n-uavs-max", "8", "--epochs", "1", "--minibatches", "2", "--final-eval-episodes", "2", "--no-progress",
            "--action", "velocity", "--avoidance-gain", "2", "--avoidance-arch", "per_obstacle", "--formation-bounded",
            "--frame", "route", "--avoidance-prior-steps", "20", "--closing-weight", "4", "--uav-closing-weight", "8", "--eval-at-start", "--eval-n-uavs", "4,8", "--c-avoidance-lr-scale", "0", "--groups-per-iter", "2",
            "--run-dir", str(tmp_path / "run"), "--out", str(out)]
    assert main(argv) == 0
    man = json.loads(out.with_name("v.manifest.json").read_text())
    assert man["avoidance_prior"]["neighbour_rows"] > 0  # a 2-iteration stage (a) may not reach an obstacle
    assert man["config"]["env"]["reward"]["closing_weight"] == 4.0
    assert man["config"]["env"]["reward"]["uav_closing_weight"] == 8.0
    pol = FormationPolicy.load(out)
    # stage (c) with the avoidance part frozen leaves it as stage (b) ended
    b_end = torch.load(tmp_path / "run" / "stage_b_best.ckpt", weights_only=True)["actor"]
    for k, v in pol.actor.state_dict().items():
        if k.startswith("avoidance"):
            torch.testing.assert_close(v, b_end[k])
    assert pol.cfg.action == "velocity" and pol.cfg.avoidance_arch == "per_obstacle" and pol.part_units == "m/s"
    assert pol.cfg.frame == "route"
    obs = np.zeros((2, pol.cfg.layout.obs_dim), np.float32)
    obs[:, 5] = 5 / 16
    assert pol.act(obs).shape == (2, 2)


def test_prior_needs_the_per_row_architecture():
    with pytest.raises(ValueError, match="per_obstacle"):
        Args(avoidance_prior_steps=10, avoidance_arch="mlp")


def test_training_keeps_a_scenarios_own_larger_target_jitter():
    from autonomy.policy.mappo_envs import env_config

    a = Args()
    assert env_config(a, "configs/empty_wide.toml", 4, 1, train=True).scenario_config.target_jitter_m == 6.0
    assert env_config(a, "empty", 4, 1, train=True).scenario_config.target_jitter_m == 2.0
    assert env_config(a, "empty", 4, 1, train=False).scenario_config.target_jitter_m == 0.0
    # the wide variant puts targets abeam as well as ahead
    env = FormationEnv(env_config(a, "configs/empty_wide.toml", 4, 256, train=True), np.random.default_rng(0))
    env.reset()
    bearing = np.degrees(np.arctan2(env.target_ne_m[:, 1], env.target_ne_m[:, 0]))
    assert bearing.min() < -60 and bearing.max() > 60


def test_action_layer_shield_and_observation_read_the_airframe_not_a_copy():
    """The airframe's constants live in sitl.dynamics only: the policy's action layer, the
    shield and the observation default to them, and every shipped policy was trained on them
    (a change to the airframe must show up here, not silently de-sync the action model)."""
    from autonomy.flight.safety import ShieldConfig
    from autonomy.policy.model import FormationPolicy, PolicyConfig
    from autonomy.policy.observation import ObservationConfig
    from sitl.dynamics import AIRFRAMES, DEFAULT_AIRFRAME

    af = DEFAULT_AIRFRAME
    pc, sc, oc = PolicyConfig(), ShieldConfig(), ObservationConfig()
    assert (pc.max_accel_m_s2, pc.tau_s, pc.drag_per_s) == (af.max_accel_m_s2, af.tau_s, af.drag_per_s)
    assert sc.max_accel_m_s2 == af.max_accel_m_s2 and oc.max_speed_m_s == af.max_speed_m_s
    for name in ("policy_semanticbc", "policy_decaf"):
        pol = FormationPolicy.load(f"models/{name}.pt")
        env_af = AIRFRAMES[pol.manifest.get("config", {}).get("env", {}).get("airframe", af.name)]
        assert (pol.cfg.max_accel_m_s2, pol.cfg.tau_s, pol.cfg.drag_per_s, pol.cfg.observation.max_speed_m_s) == \
            (env_af.max_accel_m_s2, env_af.tau_s, env_af.drag_per_s, env_af.max_speed_m_s), name


def _one_neighbour_obs(cfg: PolicyConfig, rel_ne, nb_vel_ne, own_vel_ne=(0.0, 0.0)):
    """One UAV's observation with a single neighbour at ``rel_ne`` (m) flying ``nb_vel_ne``."""
    obs = build_observation(own_pos_ne=np.zeros(2), own_vel_ne=np.asarray(own_vel_ne, float), target_ne=np.array([10.0, 0.0]),
                            neighbour_pos_ne=np.asarray([rel_ne], float), neighbour_vel_ne=np.asarray([nb_vel_ne], float),
                            neighbour_valid=np.ones(1, bool), obstacle_ne=np.zeros((0, 2)), obstacle_radius=np.zeros(0),
                            obstacle_valid=np.zeros(0, bool), n_uavs=8, cfg=cfg.observation)
    return torch.as_tensor(obs, dtype=torch.float32)[None]


@pytest.mark.parametrize("rel, nb_vel, capped", [
    ((0.3, 0.0), (0.0, 0.0), True),     # 0.3 m ahead, hovering: closing capped at 2 x 0.05 m/s
    ((0.3, 0.0), (1.0, 0.0), False),    # flying away as fast as we want to follow: nothing to cap
    ((0.0, 0.7), (0.0, 0.0), False),    # beyond the 0.6 m range
    ((0.0, -0.3), (0.0, 0.0), False),   # beside us, and we fly north: no closing at all
])
def test_separation_layer_caps_only_the_closing_speed_on_a_near_neighbour(rel, nb_vel, capped):
    cfg = PolicyConfig(action="velocity", separation_gain_per_s=2.0)
    actor = Actor(cfg)
    obs = _one_neighbour_obs(cfg, rel, nb_vel)
    v_des = torch.tensor([[1.0, 0.0]])
    out = actor.separate(v_des, torch.zeros(1, 2), obs)
    u = torch.tensor(rel) / torch.tensor(rel).norm()
    closing = float((out[0] - torch.tensor(nb_vel)) @ u)
    if capped:
        assert closing == pytest.approx(2.0 * (0.3 - 0.25), abs=1e-4)
        # only the component toward the neighbour changed
        assert float(out[0] @ torch.tensor([-u[1], u[0]])) == pytest.approx(float(v_des[0] @ torch.tensor([-u[1], u[0]])), abs=1e-5)
    else:
        assert torch.allclose(out, v_des)


def test_separation_layer_off_is_the_old_action_map():
    cfg_off, cfg_on = PolicyConfig(action="velocity"), PolicyConfig(action="velocity", separation_gain_per_s=2.0)
    a_off, a_on = Actor(cfg_off), Actor(cfg_on)
    a_on.load_state_dict(a_off.state_dict())
    obs = _one_neighbour_obs(cfg_off, (0.3, 0.0), (0.0, 0.0), own_vel_ne=(0.5, 0.0))
    u = torch.tensor([[1.0, 0.0]])
    assert not torch.allclose(a_off.to_accel(u, obs), a_on.to_accel(u, obs))
    far = _one_neighbour_obs(cfg_off, (2.0, 0.0), (0.0, 0.0), own_vel_ne=(0.5, 0.0))
    assert torch.allclose(a_off.to_accel(u, far), a_on.to_accel(u, far))
    with pytest.raises(ValueError, match="velocity"):
        PolicyConfig(action="accel", separation_gain_per_s=2.0)


def test_policy_eval_separation_ablation_adds_a_row_per_gain(tmp_path):
    from pathlib import Path

    from autonomy.policy.evaluate import main as eval_main
    shipped = Path(__file__).resolve().parents[1] / "models" / "policy_decaf.pt"
    assert eval_main([str(shipped), "--scenes", "sparse", "--n-uavs", "4", "--episodes", "2",
                      "--separation-ablation", "0", "4", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "policy_eval.json").read_text())
    assert [r["separation_gain_per_s"] for r in rows] == [FormationPolicy.load(shipped).cfg.separation_gain_per_s, 0.0, 4.0]
    assert len({r["policy"] for r in rows}) == 3
