"""The route planner, the leader-footprint map source and the scenes where the route matters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autonomy.policy.env_config import EnvConfig
from autonomy.policy.formation_env import FormationEnv
from autonomy.policy.map_source import perception_rates
from autonomy.policy.geodesic import RouteConfig, geodesic_field, segment_blocked
from autonomy.policy.route import route_targets
from sitl.world import SCENARIOS, generate_worlds

CFG = RouteConfig()


def _gap_east(world, b=0):
    """East centre of the wall's passage (the widest east gap of its first row)."""
    c, _ = world.obstacles(b)
    row = c[np.abs(c[:, 0] - c[:, 0].min()) < 0.1]
    e = np.sort(row[:, 1])
    i = int(np.argmax(np.diff(e)))
    return 0.5 * (e[i] + e[i + 1])


def test_wall_scene_spans_the_arena_with_one_gap_of_the_configured_width():
    sc = SCENARIOS["wall"]
    w = generate_worlds(sc, 20, np.random.default_rng(1))
    gaps = []
    for b in range(20):
        c, r = w.obstacles(b)
        row = c[np.abs(c[:, 0] - c[:, 0].min()) < 0.1]
        e = np.sort(row[:, 1])
        surface_gaps = np.diff(e) - 2 * r[0]
        assert (surface_gaps > 1.0).sum() == 1          # exactly one passage per row
        assert surface_gaps.max() >= sc.corridor_width_m - 1e-6
        assert e.min() - r[0] <= sc.arena_east_m[0] + 0.2 and e.max() + r[0] >= sc.arena_east_m[1] - 0.2
        gaps.append(_gap_east(w, b))
    assert np.std(gaps) > 2.0                            # the offset is random


def test_cul_de_sac_blocks_the_direct_line_and_lane_leaves_one_clear_lane():
    u = generate_worlds(SCENARIOS["cul_de_sac"], 5, np.random.default_rng(2))
    for b in range(5):
        c, r = u.obstacles(b)
        assert segment_blocked(np.zeros(2), u.target_ne_m[b], c, r, np.ones(len(r), bool), 0.0)
    lane = generate_worlds(SCENARIOS["lane"], 5, np.random.default_rng(3))
    for b in range(5):
        c, r = lane.obstacles(b)
        assert len(r) >= 30
        # some straight north-south line through the obstacle band clears every disc by >= 1 m
        free = [e for e in np.arange(-11, 11, 0.1)
                if not segment_blocked(np.array([4.0, e]), np.array([14.0, e]), c, r, np.ones(len(r), bool), 1.0)]
        assert free


def test_route_target_is_the_mission_target_when_nothing_known_blocks_the_line():
    own = np.array([[0.0, 0.0]])
    tgt = np.array([[18.0, 0.0]])
    far = np.array([[[5.0, 6.0]]])  # a disc well off the line
    out = route_targets(own, tgt, far, np.array([[0.6]]), np.ones((1, 1), bool), arena_north=(-4, 24),
                        arena_east=(-12, 12), cfg=CFG)
    np.testing.assert_array_equal(out, tgt)


def test_route_through_the_wall_gap_with_full_knowledge():
    sc = SCENARIOS["wall"]
    w = generate_worlds(sc, 8, np.random.default_rng(4))
    for b in range(8):
        c, r = w.obstacles(b)
        gap = _gap_east(w, b)
        own = np.array([[0.0, 0.0]])
        rt = route_targets(own, w.target_ne_m[b][None], c[None], r[None], np.ones((1, len(r)), bool),
                           arena_north=sc.arena_north_m, arena_east=sc.arena_east_m, cfg=CFG)[0]
        d = rt - own[0]
        # heads towards the gap's side, and the distance is the detour, not the straight line
        if abs(gap) > 2.0:
            assert np.sign(d[1]) == np.sign(gap)
        assert np.linalg.norm(d) >= np.linalg.norm(w.target_ne_m[b]) - 1e-6
        # following the route targets reaches the target without touching a disc
        p = own[0].copy()
        for _ in range(400):
            t = route_targets(p[None], w.target_ne_m[b][None], c[None], r[None], np.ones((1, len(r)), bool),
                              arena_north=sc.arena_north_m, arena_east=sc.arena_east_m, cfg=CFG)[0]
            v = t - p
            p = p + 0.15 * v / max(np.linalg.norm(v), 1e-9)
            assert (np.linalg.norm(c - p, axis=1) - r).min() > 0.1
            if np.linalg.norm(p - w.target_ne_m[b]) < 0.3:
                break
        assert np.linalg.norm(p - w.target_ne_m[b]) < 0.3


def test_geodesic_field_windowed_matches_the_whole_arena():
    sc = SCENARIOS["cul_de_sac"]
    w = generate_worlds(sc, 1, np.random.default_rng(5))
    c, r = w.obstacles(0)
    q = np.array([[0.0, 0.0], [8.0, 0.5], [3.0, -6.0]])
    full = geodesic_field(c, r, w.target_ne_m[0], q, sc.arena_north_m, sc.arena_east_m, CFG, window=False)
    win = geodesic_field(c, r, w.target_ne_m[0], q, sc.arena_north_m, sc.arena_east_m, CFG, window=True)
    a, _ = full.distance_at(q)
    b_, _ = win.distance_at(q)
    np.testing.assert_allclose(a, b_, rtol=0.05)
    assert (a > np.linalg.norm(q - w.target_ne_m[0], axis=1)).all()  # all three must go round the U


def _footprint_env(scene: str, scheme: str, snr: float, b: int = 6, n: int = 4, seed: int = 0) -> FormationEnv:
    cfg = EnvConfig(n_uavs=n, batch_size=b, scenario=scene, obstacle_source="footprint", perception_scheme=scheme,
                    channel="awgn", snr_db=snr, autoreset=False, end_on_collision=False)
    return FormationEnv(cfg, np.random.default_rng(seed))


@pytest.mark.parametrize("scheme,snr", [("clean", 10.0), ("codec_ppo", -5.0)])
def test_footprint_map_never_holds_an_obstacle_the_footprint_never_covered(scheme, snr):
    env = _footprint_env("wall", scheme, snr)
    env.reset()
    rng = np.random.default_rng(1)
    seen_any = 0
    for t in range(120):
        a = np.zeros((env.b, env.n, 2))
        a[..., 0] = 1.5  # fly north: the footprint sweeps over the wall
        a[..., 1] = rng.uniform(-0.5, 0.5, (env.b, env.n))
        env.step(a)
        c, r, v = env.maps.arrays()
        for w in range(env.b):
            true_c = env.obstacle_ne_m[w][env.obstacle_valid[w]]
            covered = env.maps.covered[w][env.obstacle_valid[w]]
            for trk in c[w][v[w]]:
                d = np.linalg.norm(true_c - trk, axis=1)
                j = int(np.argmin(d))
                if d[j] < 0.5:  # a track on a true obstacle: only one the camera covered
                    assert covered[j], f"step {t}: world {w} map holds obstacle {j} never in a footprint"
                else:  # otherwise a (confirmed) false positive: impossible with a clean detector
                    assert scheme != "clean"
            seen_any += int(v[w].sum())
    assert seen_any > 0  # the wall did enter the maps


def test_footprint_map_degrades_with_snr():
    """Fewer true obstacles enter the map at -5 dB than at 20 dB (same worlds, same flight)."""
    found = {}
    for snr in (-5.0, 20.0):
        env = _footprint_env("lane", "codec_ppo", snr, b=8, seed=3)
        env.reset()
        for _ in range(60):
            a = np.zeros((env.b, env.n, 2))
            a[..., 0] = 1.5
            env.step(a)
        c, r, v = env.maps.arrays()
        hits = 0
        for w in range(env.b):
            true_c = env.obstacle_ne_m[w][env.obstacle_valid[w]]
            for trk in c[w][v[w]]:
                hits += int(np.linalg.norm(true_c - trk, axis=1).min() < 0.5)
        found[snr] = hits
    assert found[20.0] > found[-5.0]


def test_digital_scheme_below_its_cliff_leaves_the_map_empty():
    rates = perception_rates("digital", "awgn", -5.0)
    assert rates.image_loss == 1.0
    env = _footprint_env("wall", "digital", -5.0)
    env.reset()
    for _ in range(80):
        a = np.zeros((env.b, env.n, 2))
        a[..., 0] = 1.5
        env.step(a)
    assert not env.maps.arrays()[2].any()
    assert env.maps.frames > 0 and env.maps.lost_frames == env.maps.frames


@pytest.mark.parametrize("planner", [False, True])
def test_decaf_observation_holds_nothing_beyond_its_sensing_radius(planner):
    """Moving every obstacle beyond the 1.5 m sensing radius changes nothing DecAF observes:
    neither its obstacle rows nor its route target."""
    cfg = EnvConfig(n_uavs=6, batch_size=8, scenario="lane", obstacle_source="local", planner=planner, autoreset=False)
    env = FormationEnv(cfg, np.random.default_rng(7))
    env.reset()
    a = np.zeros((env.b, env.n, 2))
    a[..., 0] = 1.5
    for _ in range(45):  # into the obstacle band
        env.step(a)
    obs = env.observe()
    p = env.state.pos_ned_m[..., :2]
    # per UAV, keep only obstacles within the radius (+ a margin) and push the rest far away
    for w in range(env.b):
        for i in range(env.n):
            d = np.linalg.norm(env.obstacle_ne_m[w] - p[w, i], axis=1) - env.obstacle_radius_m[w]
            near = env.obstacle_valid[w] & (d <= cfg.sensing_radius_m)
            e2 = FormationEnv(dataclasses.replace(cfg, batch_size=1), np.random.default_rng(0))
            e2.reset()
            e2.state.pos_ned_m[0] = env.state.pos_ned_m[w]
            e2.state.vel_ned_m_s[0] = env.state.vel_ned_m_s[w]
            e2.target_ne_m[0] = env.target_ne_m[w]
            moved = env.obstacle_ne_m[w].copy()
            moved[~near] += np.array([0.0, 500.0])  # far outside the sensing radius (and the arena)
            e2.obstacle_ne_m[0], e2.obstacle_radius_m[0], e2.obstacle_valid[0] = moved, env.obstacle_radius_m[w], env.obstacle_valid[w]
            o2 = e2.observe()
            np.testing.assert_allclose(o2[0, i], obs[w, i], atol=1e-5)
    lay = cfg.observation.layout
    rows = obs[..., lay.obstacles_start:].reshape(env.b, env.n, lay.max_obstacles, lay.obstacle_row)
    valid = rows[..., 4] > 0.5
    surface = rows[..., 2] * cfg.observation.obstacle_distance_clip_m
    assert valid.any() and (surface[valid] <= cfg.sensing_radius_m + 1e-5).all()


def test_time_limit_scales_with_the_route_the_scene_forces():
    cfg = EnvConfig(n_uavs=4, batch_size=6, scenario="wall", obstacle_source="local", max_steps=400)
    env = FormationEnv(cfg, np.random.default_rng(0))
    env.reset()
    assert (env.max_steps_w >= 400).all() and (env.max_steps_w > 400).any()
    flat = FormationEnv(dataclasses.replace(cfg, scenario="empty", obstacle_source="none"), np.random.default_rng(0))
    flat.reset()
    assert (flat.max_steps_w == 400).all()


def test_map_metric_counts_per_follower_recall_of_what_the_leader_covered(tmp_path):
    import json

    from autonomy.flight.run_summary import covered_obstacles, map_error as _map_error

    obstacles = np.array([[5.0, 0.0], [5.0, 3.0], [20.0, 9.0]])
    leader = np.array([[0.0, 0.0], [2.0, 0.0]])  # 10 m footprint: covers the first two only
    cov = covered_obstacles(leader, obstacles, 5.0)
    assert cov.tolist() == [True, True, False]
    rows = {"agent_0": [[5.0, 0.0], [5.0, 3.0]],   # the leader: left out of the metric
            "agent_1": [[5.02, 0.01], [5.0, 3.05]],  # a follower that decoded: recall 1
            "agent_2": []}                           # a follower that decoded nothing: recall 0
    files = []
    for name, tracks in rows.items():
        f = tmp_path / f"{name}.jsonl"
        f.write_text(json.dumps({"t_s": 1.0, "map": [{"id": i, "ne_m": t} for i, t in enumerate(tracks)]}) + "\n")
        files.append(f)
    m = _map_error(files, obstacles, cov)
    assert m["map_recall_mean"] == pytest.approx(0.5) and m["map_recall_min"] == 0.0
    assert m["map_precision_mean"] == 1.0 and m["map_obstacles_covered"] == 2
    assert m["map_error_mean_m"] < 0.06


def test_swarm_path_keeps_a_swarm_straddling_a_watershed_together():
    """A wall seen from its middle with both ends unknown: UAVs either side of the centre line
    each descend their own way round (the split that crossed UAVs in SITL flights); on the
    swarm's path, from its centroid, all go round the same end."""
    wall = np.array([[6.0, e] for e in np.arange(-3.0, 3.01, 1.2)])
    rad = np.full(len(wall), 0.6)
    own = np.array([[3.0, -0.9], [3.0, -0.3], [3.0, 0.3], [3.0, 0.9], [2.2, -0.5], [2.2, 0.5]])
    m = len(own)
    tgt = np.broadcast_to(np.array([18.0, 0.0]), (m, 2))
    args = (own, tgt, np.broadcast_to(wall, (m,) + wall.shape), np.broadcast_to(rad, (m, len(rad))), np.ones((m, len(rad)), bool))
    kw = dict(arena_north=(-4.0, 24.0), arena_east=(-12.0, 12.0), cfg=CFG, groups=np.zeros(m, np.int64))
    side_own = np.sign(route_targets(*args, **kw)[:, 1] - own[:, 1])
    assert set(side_own) == {-1.0, 1.0}                 # the split
    ref = np.broadcast_to(own.mean(0) + np.array([0.0, 0.05]), (m, 2))  # the centroid, a hair east of the line
    rt = route_targets(*args, **kw, reference_ne=ref)
    side = np.sign(rt[:, 1] - own[:, 1])
    assert len(set(side)) == 1                           # one way for the whole swarm
    # each UAV still flies to a point of its own (the swarm's path seen from where it is)
    assert len(np.unique(np.round(rt, 3), axis=0)) == m
