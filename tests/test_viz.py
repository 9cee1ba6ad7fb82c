"""viz: recordings written, merged and verified with the rerun CLI; covariance ellipses; review errors."""

import subprocess
import sys
import uuid

import numpy as np
import pytest

from viz.rerun_log import RunLogger, covariance_ellipse
from viz.review import merge_and_verify


def test_covariance_ellipse_matches_the_covariance():
    cov = np.array([[0.09, 0.03], [0.03, 0.04]])
    pts = covariance_ellipse(np.array([1.0, 2.0]), cov, sigma=1.0, n=400)[:-1] - [1.0, 2.0]
    # points of the 1-sigma ellipse satisfy x^T P^-1 x = 1
    q = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)
    np.testing.assert_allclose(q, 1.0, atol=1e-9)


def test_two_processes_merge_into_one_verified_recording(tmp_path):
    rec = str(uuid.uuid4())
    (tmp_path / "rrd").mkdir()
    for name in ("launcher", "agent1"):
        log = RunLogger(recording_id=rec, process=name, path=tmp_path / "rrd" / f"{name}.rrd", n_uavs=4)
        for k in range(20):
            log.time(0.1 * k)
            log.vehicles(np.random.default_rng(k).normal(size=(4, 3)))
            log.scalars("summary", {"formation_error_m": 0.1 * k, "nan_is_skipped": float("nan")})
        log.decoded(1, np.zeros((64, 64, 3), np.uint8), np.array([[10.0, 12.0, 3.0, 0.9]]))
        log.obstacle_map(1, ne_m=np.array([[5.0, 0.0]]), radius_m=np.array([0.6]), cov_ne=np.eye(2)[None] * 0.01,
                         track_ids=[7], altitude_m=5.0, confidence=np.array([0.8]))
        log.obstacle_map(1, ne_m=np.zeros((0, 2)), radius_m=np.zeros(0), cov_ne=np.zeros((0, 2, 2)), track_ids=[],
                         altitude_m=5.0, confidence=np.zeros(0))
        log.close()
    r = merge_and_verify(tmp_path)
    assert r["verified"], r
    assert (tmp_path / "run.rrd").stat().st_size > (tmp_path / "rrd" / "agent1.rrd").stat().st_size


def test_review_refuses_a_folder_that_is_not_a_run(tmp_path):
    r = subprocess.run([sys.executable, "-m", "viz.review", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "not a run folder" in r.stderr


def test_merge_reports_missing_recordings(tmp_path):
    (tmp_path / "rrd").mkdir()
    r = merge_and_verify(tmp_path)
    assert not r["verified"] and r["error"] == "no recordings"


# ---- entity-path filters: Rerun's documented semantics (ViewContents docstring) ------------------

def test_filter_rules_follow_rerun_semantics():
    from viz.web_check import filters_matching_nothing, view_entities, view_rules

    ents = ["/world", "/world/house", "/world/car/hood", "/world/car/driver", "/uav/1/obstacle_map"]
    # the example of rerun.blueprint.archetypes.ViewContents, with its stated outcome
    rules = view_rules({"space_origin": "/"}, {"query": ["+ /world/**", "- /world", "- /world/car/**",
                                                          "+ /world/car/driver"]})
    assert view_entities(rules, ents) == ["/world/house", "/world/car/driver"]
    # '*' is not a wildcard inside a path: the old blueprint's rule matched nothing
    assert filters_matching_nothing(view_rules({"space_origin": "/"}, {"query": ["+ uav/*/obstacle_map/**"]}),
                                    ents) == ["+ /uav/*/obstacle_map/**"]
    # $origin is substituted; no sign means '+'; '/**' includes the path itself
    rules = view_rules({"space_origin": "uav/1"}, {"query": "$origin/obstacle_map/**"})
    assert rules == [("+", "/uav/1/obstacle_map/**")] and view_entities(rules, ents) == ["/uav/1/obstacle_map"]


def _blueprint_rules(bp) -> dict[str, list]:
    """Every view of an rrb.Blueprint with its rules, walked from the Python objects."""
    from viz.web_check import view_rules

    out, stack = {}, [bp.root_container]
    while stack:
        c = stack.pop()
        if hasattr(c, "class_identifier"):
            q = c.contents
            out[str(c.name)] = view_rules({"space_origin": str(c.origin)}, {"query": q if isinstance(q, str) else list(q)})
        else:
            stack.extend(c.contents)
    return out


def logged_entities(tmp_path, n) -> list[str]:
    """The entity paths the launcher's and ``n`` agents' loggers really write for a short run
    (read back from the .rrd files written into ``tmp_path``)."""
    from types import SimpleNamespace

    from rerun.chunk import RrdReader

    from sitl.camera import CameraModel, CameraPose
    from viz.agent_hooks import RerunAgentHooks

    rec = str(uuid.uuid4())
    launcher = RunLogger(recording_id=rec, process="launcher", path=tmp_path / "launcher.rrd", n_uavs=n,
                         arena_north_m=(-4, 24), arena_east_m=(-12, 12))
    launcher.world(obstacle_ne_m=np.array([[5.0, 0.0]]), obstacle_radius_m=np.array([0.6]), target_ne_m=np.array([18.0, 0]),
                   altitude_m=5.0, arena_north_m=(-4, 24), arena_east_m=(-12, 12), target_template_ne_m=np.zeros((n, 2)))
    launcher.text("run/events", "run started")
    mission = SimpleNamespace(started_s=1.0, success_s=None, collisions=[{"t_s": 1.0, "uav": 1}],
                              formation_error_m=[0.3], centroid_distance_m=[5.0], min_separation_m=0.5)
    for k in range(3):
        launcher.time(0.5 * k)
        launcher.vehicles(np.random.default_rng(k).normal(size=(n, 3)), np.zeros((n, 3)))
        launcher.formation(np.zeros((n, 2)), np.zeros(2), 5.0)
        launcher.mission(mission)
    launcher.close()
    track = SimpleNamespace(ne_m=np.array([5.0, 0.1]), radius_m=0.6, cov=np.eye(2) * 0.01, id=3, confidence=0.9)
    for i in range(n):
        agent = SimpleNamespace(stats=SimpleNamespace(steps=5, symbols_erased=0, payloads_sent=1, payloads_received=1),
                                radio=SimpleNamespace(stats=SimpleNamespace(bytes_out=100)), cam_model=CameraModel())
        hooks = RerunAgentHooks(RunLogger(recording_id=rec, process=f"agent{i}", path=tmp_path / f"agent{i}.rrd"),
                                uav=i, altitude_m=5.0)
        record = {"accel_cmd": [0.1, 0.2], "formation_part": [0.1, 0.0], "avoidance_part": [0.0, 0.2],
                  "neighbours": n - 1, "obstacles": 1, "source": "map"}
        hooks.step(agent, 1.0, record)
        if i == 0:
            hooks.camera(agent, 1.0, np.zeros((64, 64, 3), np.uint8), CameraPose(0.0, 0.0, -5.0, 0.0))
        hooks.decoded(agent, 1.0, np.zeros((64, 64, 3), np.uint8), np.array([[10.0, 12.0, 3.0, 0.9]]))
        hooks.obstacle_map(agent, 1.0, [track])
        hooks.event(agent, 1.0, "swarm assembled")
        hooks.close()
    return sorted({c.entity_path for f in tmp_path.glob("*.rrd") for c in RrdReader(f).stream()})


@pytest.mark.parametrize("n", [2, 4, 8])
def test_blueprint_matches_what_the_loggers_write(tmp_path, n):
    """Every rule of the run's blueprint matches an entity the launcher's and agents' loggers
    really write (read back from the .rrd files), and the world shows every UAV's map."""
    from rerun.chunk import RrdReader

    from viz.rerun_log import blueprint
    from viz.web_check import filters_matching_nothing, view_entities

    ents = logged_entities(tmp_path, n)
    rules = _blueprint_rules(blueprint(n))
    assert {name: bad for name, r in rules.items() if (bad := filters_matching_nothing(r, ents))} == {}
    world = view_entities(rules["world: truth + every UAV's map"], ents)
    assert all(f"/uav/{i}/obstacle_map/outline" in world for i in range(n))
    assert "/world/leader_footprint" in world and "/uav/0/decoded" not in world  # no 2-D entity in 3-D
    for i in range(n):  # one tab per UAV's map alone
        alone = view_entities(rules[f"world: {'leader' if i == 0 else f'uav {i}'}'s map"], ents)
        assert f"/uav/{i}/obstacle_map" in alone and not any(f"/uav/{j}/obstacle_map" in alone for j in range(n) if j != i)
    # the launcher's file carries the blueprint (active), the agents' none
    assert len(RrdReader(tmp_path / "launcher.rrd").blueprints()) == 1
    assert len(RrdReader(tmp_path / "agent1.rrd").blueprints()) == 0


# ---- swarm-review on a small run folder written by hand --------------------------------------------

def _fake_run(root, name: str, scheme: str, result: str, t_target) -> "Path":
    import json

    run = root / name
    (run / "agents").mkdir(parents=True)
    cfg = {"scenario": "sparse", "seed": 0, "n_uavs": 3, "scheme": scheme}
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "summary.json").write_text(json.dumps({
        "result": result, "time_to_target_s": t_target, "min_separation_m": 0.5, "collisions": 1,
        "map_error_mean_m": 0.03, "formation_error_final_m": 0.4, "formation_error_mean_m": 0.5, "channel": "awgn",
        "snr_db": 10.0, "t_sim_s": 20.0, "wall_s": 10.0, "sim_s_per_wall_s": 2.0, "map_tracks_mean": 1.0,
        "payloads_sent": 1, "payloads_received": 2, "payloads_incomplete": 0, "fallback_events": 0,
        "radio_bytes_sent": 10, "step_ms_median": 1.0, "capture_to_map_ms_median": 2.0, "agent_max_rss_mb": 100.0,
        "run_dir": str(run), **cfg}))
    rows = []
    for k in range(200):
        t = 0.1 * k
        up = min(5.0, t)
        pos = [[0.5 * t, e, -up] for e in (-0.5, 0.0, 0.5)]
        rows.append({"t_s": t, "pos_ned_m": pos, "vel_ned_m_s": [[0.5, 0, 0]] * 3, "contacts": [1] if k == 150 else []})
    (run / "truth.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (run / "agents" / "agent_1.jsonl").write_text(json.dumps({"t_s": 10.0, "map": [{"id": 1, "ne_m": [5.0, 0.0],
                                                                                    "radius_m": 0.6}]}) + "\n")
    return run


def test_review_draws_the_flight_from_above_and_compares_runs(tmp_path):
    from viz.review import compare, review

    a = _fake_run(tmp_path, "a", "semantic", "success", 12.5)
    b = _fake_run(tmp_path, "b", "none", "timeout", None)
    r = review(a)
    assert r["plots"][0].endswith("trajectories.png") and (a / "plots" / "trajectories.png").stat().st_size > 20_000
    c = compare([a, b], tmp_path / "cmp")
    table = (tmp_path / "cmp" / "comparison.md").read_text().splitlines()
    assert table[2].startswith("| a | semantic |") and "| success | 12.50 |" in table[2]
    assert table[3].startswith("| b | none |") and "| timeout | - |" in table[3]
    assert (tmp_path / "cmp" / "comparison.png").stat().st_size > 20_000 and len(c["rows"]) == 2
    # the CLI: several runs give a comparison; a bad folder is one line and exit 2
    p = subprocess.run([sys.executable, "-m", "viz.review", "--no-plots", str(a), str(b), "--out",
                        str(tmp_path / "cmp2")], capture_output=True, text=True)
    assert "== comparison" in p.stdout and (tmp_path / "cmp2" / "comparison.csv").exists(), p.stderr
    p = subprocess.run([sys.executable, "-m", "viz.review", str(a), str(tmp_path / "nope")], capture_output=True, text=True)
    assert p.returncode == 2 and "not a run folder" in p.stderr.strip().splitlines()[-1] and "Traceback" not in p.stderr
