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
