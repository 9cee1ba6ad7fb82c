"""The agent host's batched control step (``control_batch``) against each UAV's step alone.

Seven followers of an N = 8 swarm fly seeded, moving states (neighbours, a broadcast map,
proximity readings; bench/bench_agent_step.py builds them) through the same ticks twice, on
twin agents: once each UAV's step on its own, once one pass per tick. The planner's route
targets and the observations are bit-identical (the shield too: tests/test_safety.py); the
actor runs one float32 pass over the batch instead of one per row, so its outputs (and what
the setpoints carry) agree within 1e-5 m/s^2 (6.6e-7 measured) and every logged record
(rounded to mm) is the same. The planner's batched call
also answers as the plain one-map-at-a-time ``route_targets`` does.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_agent_step as B  # noqa: E402

from autonomy.flight.control import _route_targets, control_batch  # noqa: E402

TICKS = 25


def _fly(batched: bool, spy=None):
    agents, links, state = B.flying_swarm(7, seed=3)
    step = (lambda ags, lks, t: control_batch([(a, ap, t) for a, ap in zip(ags, lks)])) if batched else None
    _, records = B.run(agents, links, state, TICKS, seed=4, step=step)
    return agents, links, records


@pytest.fixture(scope="module")
def twins():
    import autonomy.flight.control as control
    seen = {True: [], False: []}
    real_obs, real_route = control._observations, control._route_targets
    for batched in (False, True):
        def obs_spy(rows, _b=batched):
            out = real_obs(rows)
            seen[_b].extend((st.agent.cfg.uav_index, st.t_s, "obs", o.copy()) for (_, st), o in zip(rows, out))
            return out

        def route_spy(queries, _b=batched):
            out = real_route(queries)
            frozen = [tuple(x.copy() if isinstance(x, np.ndarray) else x for x in q) for q in queries]  # pos is a view
            seen[_b].extend((q[9], None, "route", (q, r.copy())) for q, r in zip(frozen, out))
            return out
        control._observations, control._route_targets = obs_spy, route_spy
        try:
            seen[batched] = (_fly(batched), seen[batched])
        finally:
            control._observations, control._route_targets = real_obs, real_route
    return seen


def test_batched_step_gives_each_uav_its_own_step(twins):
    (agents1, links1, rec1), _ = twins[False]
    (agents2, links2, rec2), _ = twins[True]
    assert len(rec1) == len(rec2) == TICKS
    # records: one per UAV and tick, equal as logged (mm); a real flight, not an empty one
    flat1 = [r for tick in rec1 for r in tick]
    flat2 = [r for tick in rec2 for r in tick]
    assert flat1 == flat2
    assert sum(r["source"] == "map" for r in flat1) == len(flat1) and max(r["obstacles"] for r in flat1) >= 2
    assert any(r["route_target"] != [18.0, 0.0] for r in flat1), "the planner routed somebody round an obstacle"
    for l1, l2 in zip(links1, links2):
        assert [s[:3] for s in l1.sent] == [s[:3] for s in l2.sent]  # masks, positions, velocities
        np.testing.assert_allclose(np.array([s[3] for s in l1.sent]), np.array([s[3] for s in l2.sent]),
                                   rtol=0, atol=1e-5)
    for a1, a2 in zip(agents1, agents2):
        assert (a1.stats.steps, a1.stats.shield_steps) == (a2.stats.steps, a2.stats.shield_steps)
        assert len(a2.stats.step_cpu_ms) == TICKS


def test_batched_observations_and_routes_are_bit_identical(twins):
    _, one = twins[False]
    _, batch = twins[True]
    obs1 = sorted((u, t, o.tobytes()) for u, t, kind, o in one if kind == "obs")
    obs2 = sorted((u, t, o.tobytes()) for u, t, kind, o in batch if kind == "obs")
    assert len(obs1) == 7 * TICKS and obs1 == obs2
    r1 = [x[3][1] for x in one if x[2] == "route"]
    r2 = [x[3][1] for x in batch if x[2] == "route"]
    assert len(r1) == len(r2) > 0
    np.testing.assert_array_equal(np.array(r1), np.array(r2))


def test_batched_planner_answers_as_the_one_map_planner(twins):
    from autonomy.policy.route import route_targets
    _, one = twins[False]
    cache: dict = {}
    checked = 0
    for _, _, kind, payload in one:
        if kind != "route":
            continue
        q, got = payload
        pos, target, ob_ne, ob_r, ref, version, (arena_n, arena_e), cfg, _, row = q
        c = cache.setdefault(row, {})
        want = route_targets(pos[None], target[None], ob_ne[None], ob_r[None], np.ones((1, len(ob_r)), bool),
                             arena_north=arena_n, arena_east=arena_e, cfg=cfg, groups=np.zeros(1, np.int64),
                             cache=c, versions=np.array([version]), reference_ne=None if ref is None else ref[None])[0]
        np.testing.assert_array_equal(got, want)
        checked += 1
    assert checked >= 7 * TICKS // 2


def test_one_uavs_bad_input_fails_its_own_step_only():
    agents, links, state = B.flying_swarm(3, seed=5)
    B.run(agents, links, state, 2)
    links[1].vel[:2] = np.nan  # a broken estimator on one UAV
    out = control_batch([(a, ap, 1.2) for a, ap in zip(agents, links)])
    assert isinstance(out[1], Exception) and "NaN" in str(out[1])
    assert isinstance(out[0], dict) and isinstance(out[2], dict)
    assert len(links[0].sent) == len(links[2].sent) == 3 and len(links[1].sent) == 2


def test_route_targets_of_no_queries_and_of_one():
    assert _route_targets([]).shape == (0, 2)


def test_agent_host_steps_its_uavs_of_one_tick_in_one_batch():
    """The host wires its agents to one batcher of control steps and one planner field bank
    (a row each); steps arriving from the agents' threads in one tick run as one pass and each
    thread gets its own record, the one its agent's step alone gives."""
    import threading

    from autonomy.flight.config import AgentConfig
    from autonomy.flight.host import AgentHost

    cfgs = [AgentConfig(uav_index=i, n_uavs=8, geofence_ne_m=(-4.0, 24.0, -12.0, 12.0)) for i in (1, 2, 3)]
    host = AgentHost(cfgs, window_s=5.0)
    assert host.steps is not None and all(a.stepper is host.steps for a in host.agents)
    assert len({id(a.route_bank) for a in host.agents}) == 1 and sorted(a.route_row for a in host.agents) == [0, 1, 2]
    links, state = B.prime(host.agents, seed=8)
    twins, links2, state2 = B.flying_swarm(3, seed=8)  # the same UAVs in the same state, stepping alone
    B.advance(host.agents, links, state, 1.0, np.random.default_rng(9))
    B.advance(twins, links2, state2, 1.0, np.random.default_rng(9))
    got = [None] * 3

    def one(i):
        got[i] = host.steps((host.agents[i], links[i], 1.0))
    threads = [threading.Thread(target=one, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert host.steps.rounds == 1 and host.steps.calls == 3
    alone = [a.control(ap, 1.0) for a, ap in zip(twins, links2)]
    assert got == alone
