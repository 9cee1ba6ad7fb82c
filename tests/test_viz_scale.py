"""viz at swarm scale (issue 27, N up to 64): the blueprint stays navigable and swarm-review's
plots stay readable, on entities the loggers really write and on a synthetic 64-UAV run folder
in the launcher's formats (summary.json, config.json, truth.jsonl, agents/agent_<i>.jsonl,
shim_stats.jsonl)."""

import json

import numpy as np
import pytest

from tests.test_viz import _blueprint_rules, logged_entities


def _walk(bp):
    """(views, containers) of an rrb.Blueprint, from the Python objects."""
    views, containers, stack = [], [], [bp.root_container]
    while stack:
        c = stack.pop()
        if hasattr(c, "class_identifier"):
            views.append(c)
        else:
            containers.append(c)
            stack.extend(c.contents)
    return views, containers


@pytest.mark.parametrize("n", [4, 16, 64])
def test_blueprint_scales_and_reaches_every_uav(tmp_path, n):
    from viz.rerun_log import GROUP_SIZE, blueprint, map_subset
    from viz.web_check import filters_matching_nothing, view_entities

    bp = blueprint(n, arena_north_m=(-4, 24), arena_east_m=(-12, 12))
    views, containers = _walk(bp)
    names = [str(v.name) for v in views]
    assert len(names) == len(set(names)), "view names are what a user (and the checks) find views by"
    widest = max(len(c.contents) for c in containers)
    assert widest <= max(16, n + 1 if n <= GROUP_SIZE else 0), widest  # today's flat layout up to 8
    if n > GROUP_SIZE:
        assert widest <= 16 and len(views) <= 5 * n + 40
    ents = logged_entities(tmp_path, n)
    rules = _blueprint_rules(bp)
    assert {name: bad for name, r in rules.items() if (bad := filters_matching_nothing(r, ents))} == {}
    shown = {e for r in rules.values() for e in view_entities(r, ents)}
    needed = ["/leader/camera", "/run/events", "/summary/formation_error_m", "/comms/payloads/sent_by_leader"]
    for i in range(n):
        needed += [f"/uav/{i}/obstacle_map/outline", f"/uav/{i}/decoded", f"/uav/{i}/decoded/detections",
                   f"/uav/{i}/events", f"/policy/{i}/accel/command_n", f"/policy/{i}/inputs/neighbours",
                   f"/comms/radio_bytes_out/uav{i}", f"/comms/symbols_erased/uav{i}"]
        needed += [f"/comms/payloads/received_uav{i}"] if i else []
    assert [e for e in needed if e not in shown] == []
    # the first world tab: the truth and the maps it names, no others
    first = next(x for x in names if x.startswith("world: truth"))
    subset = map_subset(n)
    world = view_entities(rules[first], ents)
    assert {f"/uav/{i}/obstacle_map" for i in range(n) if f"/uav/{i}/obstacle_map" in world} == \
        {f"/uav/{i}/obstacle_map" for i in subset}
    assert {"/world/obstacles", "/world/uav/0", f"/world/uav/{n - 1}"} <= set(world)
    if n <= GROUP_SIZE:
        assert first == "world: truth + every UAV's map" and subset == list(range(n))
    else:
        assert subset == list(range(0, n, n // 4)) and first == f"world: truth + maps of UAVs {', '.join(map(str, subset))}"
        for a in range(0, n, GROUP_SIZE):  # each group's maps together, exactly that group's
            grp = view_entities(rules[f"world: maps of UAVs {a}-{a + GROUP_SIZE - 1}"], ents)
            assert {e for e in grp if e.endswith("/obstacle_map")} == \
                {f"/uav/{i}/obstacle_map" for i in range(a, a + GROUP_SIZE)}
        assert "events: warnings and errors only" in names


def test_blueprint_names_the_maps_a_caller_picks():
    from viz.rerun_log import blueprint, map_subset, uav_groups

    views, _ = _walk(blueprint(64, maps_shown=[0, 5, 63]))
    assert "world: truth + maps of UAVs 0, 5, 63" in {str(v.name) for v in views}
    assert map_subset(64) == [0, 16, 32, 48] and map_subset(20) == [0, 5, 10, 15] and map_subset(3) == [0, 1, 2]
    assert [list(g)[::len(g) - 1] for g in uav_groups(20)] == [[0, 7], [8, 15], [16, 19]]


# ---- swarm-review on a synthetic 64-UAV run folder (the launcher's formats) ------------------------

def _swarm_run(root, n: int = 64, *, close_pair=(37, 38), bad_map=50, contact_uav=37):
    """A run folder as swarm-launch writes it, for ``n`` UAVs flying a grid to the target:
    ``close_pair`` come within 0.15 m, ``contact_uav`` touches an obstacle once, agent
    ``bad_map``'s map is 1 m off; links are every ordered pair of system ids 1..n."""
    from sitl.world import generate_worlds, scenario_by_name

    run = root / f"n{n}"
    (run / "agents").mkdir(parents=True)
    cfg = {"scenario": "sparse", "seed": 0, "n_uavs": n, "scheme": "semantic"}
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "summary.json").write_text(json.dumps({
        "result": "timeout", "time_to_target_s": None, "min_separation_m": 0.15, "collisions": 1,
        "map_error_mean_m": 0.1, "formation_error_final_m": 0.6, "formation_error_mean_m": 0.9, "channel": "awgn",
        "snr_db": 10.0, "t_sim_s": 30.0, "wall_s": 60.0, "sim_s_per_wall_s": 0.5, "map_tracks_mean": 4.0,
        "payloads_sent": 20, "payloads_received": 1200, "payloads_incomplete": 0, "fallback_events": 0,
        "radio_bytes_sent": 10_000, "step_ms_median": 1.0, "capture_to_map_ms_median": 2.0, "agent_max_rss_mb": 100.0,
        "run_dir": str(run), **cfg}))
    scen = scenario_by_name("sparse")
    world = generate_worlds(scen, 1, np.random.default_rng(0), n_uavs=n)
    obstacles, _ = world.obstacles(0)
    side = int(np.ceil(np.sqrt(n)))
    start = np.array([[0.9 * (k // side) - 3.0, 0.9 * (k % side) - 3.0] for k in range(n)])
    goal = world.target_ne_m[0] + start - start.mean(0)  # the grid translated: 0.9 m apart throughout
    rng = np.random.default_rng(1)
    wobble = rng.normal(0, 0.05, (n, 2))
    rows = []
    for k in range(151):
        t = 0.2 * k
        a = np.clip((t - 6.0) / 22.0, 0, 1)
        ne = (1 - a) * start + a * goal + np.sin(t) * wobble
        a0, a1 = close_pair
        ne[a1] = ne[a0] + [0.0, 0.15]  # a follower glued 0.15 m beside another
        up = -min(5.0, t)
        rows.append({"t_s": round(t, 2), "wall_s": 100.0 + t,
                     "pos_ned_m": np.column_stack((ne, np.full(n, up))).round(3).tolist(),
                     "vel_ned_m_s": [[0.0, 0.0, 0.0]] * n, "armed": [True] * n,
                     "contacts": [contact_uav] if k == 120 else [], "control": []})
    (run / "truth.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    for i in range(n):
        lines = [{"t_s": 4.999, "event": f"autopilot ardupilot system {i + 1} found", "level": "INFO"}]
        for s in range(12, 30):
            off = 1.0 if i == bad_map else 0.02 * (1 + i % 5) * 12 / s
            lines.append({"t_s": s + 0.001 * i, "map": [{"id": j, "ne_m": (obstacles[j] + off).round(3).tolist(),
                                                         "radius_m": 0.6} for j in range(len(obstacles))]})
        lines.append({"summary": {"steps": 188, "payloads_received": 0 if i == 0 else 20 - i % 3,
                                  "payloads_sent": 20 if i == 0 else 0, "deadline_misses": i % 2}})
        (run / "agents" / f"agent_{i}.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    links = [{"src": s, "dst": d, "packets": 5, "bytes": 400 + 3 * s, "drops_loss": int(d == 39) * 7,
              "drops_queue": 0} for s in range(1, n + 1) for d in range(1, n + 1) if s != d]
    links.append({"src": 2, "dst": 3, "retired": True, "packets": 1, "bytes": 34, "drops_loss": 0, "drops_queue": 0})
    (run / "shim_stats.jsonl").write_text(json.dumps({"endpoints": [], "links": links, "elapsed_s": 30.0}) + "\n")
    return run


@pytest.fixture
def saved_figures(monkeypatch):
    """What every figure swarm-review saves holds: legend entries and lines per axes, and size."""
    from matplotlib.figure import Figure

    seen, save = {}, Figure.savefig

    def spy(fig, path, *a, **kw):
        seen[str(path).rsplit("/", 1)[-1]] = {
            "legend": [len(leg.get_texts()) for ax in fig.axes if (leg := ax.get_legend())],
            "legend_texts": [t.get_text() for ax in fig.axes if (leg := ax.get_legend()) for t in leg.get_texts()],
            "lines": [len(ax.lines) for ax in fig.axes], "px": (fig.get_size_inches() * kw.get("dpi", fig.dpi)).tolist()}
        return save(fig, path, *a, **kw)
    monkeypatch.setattr(Figure, "savefig", spy)
    return seen


def test_review_of_64_uavs_is_bounded(tmp_path, saved_figures):
    from viz.review import format_per_uav, review

    run = _swarm_run(tmp_path, 64)
    r = review(run)
    names = [p.rsplit("/", 1)[-1] for p in r["plots"]]
    assert names == ["trajectories.png", "formation.png", "map_error.png", "links.png"]
    for name in names:
        assert (run / "plots" / name).stat().st_size > 20_000, name
        fig = saved_figures[name]
        assert all(k <= 14 for k in fig["legend"]), (name, fig["legend"])
        assert max(fig["px"]) <= 2000, (name, fig["px"])  # the old links plot was 0.35 in per link: 4 000 links
    traj = saved_figures["trajectories.png"]["legend_texts"]
    # the leader and the worst UAVs named, with why; the rest one entry
    assert any(t.startswith("uav 37 (1 contact, closest 0.15 m)") for t in traj), traj
    assert any(t.startswith("uav 38 (closest 0.15 m)") for t in traj) and "leader" in " ".join(traj)
    assert "the other 58 UAVs" in traj and not any(t.endswith("more") for t in traj)  # nothing cut
    mapleg = saved_figures["map_error.png"]["legend_texts"]
    assert mapleg[:3] == ["min-max of 64 agents", "10-90th percentile", "median"], mapleg
    assert any(t.startswith("agent_50 (mean 1.") for t in mapleg), mapleg
    assert saved_figures["map_error.png"]["lines"] == [1 + 5]  # the median and the worst 5, not 64 lines
    # the per-UAV table: all 64 in the csv, the worst 5 printed and a count of the rest
    csv = (run / "plots" / "per_uav.csv").read_text().splitlines()
    assert len(csv) == 1 + 64 and csv[1].split(",")[:3] == ["37", "1", "0.15"]
    text = format_per_uav(r["per_uav"]).splitlines()
    assert "the worst 5 of 64" in text[0] and text[-1].strip().startswith("... and 59 more UAVs")
    assert len(text) == 1 + 1 + 5 + 1 and text[2].split()[:3] == ["uav", "37", "1"]


def test_review_of_a_small_swarm_keeps_every_uav(tmp_path, saved_figures):
    from viz.review import format_per_uav, review

    run = _swarm_run(tmp_path, 4, close_pair=(1, 2), bad_map=3, contact_uav=1)
    r = review(run)
    traj = saved_figures["trajectories.png"]["legend_texts"]
    assert {"leader", "uav 1", "uav 2", "uav 3"} <= set(traj)  # one entry per UAV, as before
    assert saved_figures["map_error.png"]["legend_texts"] == [f"agent_{i}" for i in range(4)]
    assert saved_figures["links.png"]["lines"] == [0, 1]  # bars per link and the drops' dots
    text = format_per_uav(r["per_uav"]).splitlines()
    assert len(text) == 2 + 4 and "more UAVs" not in text[-1]
