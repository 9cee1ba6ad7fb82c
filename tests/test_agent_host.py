"""The agent host: K UAVs in one process, sharing the models and batching their calls.

Unit level: the micro-batcher, batched model calls giving each caller what a call of its own
gives, the host's arguments, the missed-step count. End to end (real processes, real UDP,
real MAVLink, the shipped weights): the launcher flying a swarm with two UAVs per process in
both flavours, and a host killed mid-flight — its vehicles' failsafes act, the launcher names
the UAVs lost and the others fly on.
"""

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from autonomy.flight.agent import AgentStats, missed_steps
from autonomy.flight.host import _autopilots, parse_uavs
from autonomy.flight.launcher import LaunchConfig, default_agents_per_process, usable_cores
from autonomy.flight.models import MicroBatcher, Models
from tests.mav_client import free_port_block


def _call_from_threads(fn, items):
    out = [None] * len(items)
    errors = []

    def one(i):
        try:
            out[i] = fn(items[i])
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(items))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return out, errors


def test_micro_batcher_runs_concurrent_calls_as_one_batch_and_returns_each_its_row():
    sizes = []

    def square(rows):
        sizes.append(len(rows))
        return [r * r for r in rows]

    b = MicroBatcher(square, window_s=2.0, expected=lambda: 6)
    out, errors = _call_from_threads(b, list(range(6)))
    assert not errors and out == [0, 1, 4, 9, 16, 25]
    assert sizes == [6] and b.rounds == 1 and b.calls == 6  # all six in one batch, no wait for the window


def test_micro_batcher_does_not_wait_past_its_window_for_callers_that_never_come():
    sizes = []
    b = MicroBatcher(lambda rows: sizes.append(len(rows)) or [r + 1 for r in rows], window_s=0.05, expected=lambda: 8)
    assert b(1) == 2  # one caller of eight: it returns at all, alone, once the window is over
    assert sizes == [1] and b.rounds == 1


def test_micro_batcher_fails_every_caller_of_a_round_whose_function_raises():
    def boom(rows):
        raise RuntimeError("bad batch")

    b = MicroBatcher(boom, window_s=2.0, expected=lambda: 3)
    out, errors = _call_from_threads(b, [1, 2, 3])
    assert len(errors) == 3 and all(isinstance(e, RuntimeError) for e in errors)
    with pytest.raises(ValueError):
        MicroBatcher(boom, window_s=-1)


def test_batched_policy_decode_and_detect_give_each_agent_what_its_own_call_gives():
    single = Models()
    shared = Models(window_s=2.0, expected=lambda kind: 4)
    policy = single.policy("models/policy_semanticbc.pt")
    assert shared.policy("models/policy_semanticbc.pt") is shared.policy("models/policy_semanticbc.pt")  # loaded once
    rng = np.random.default_rng(0)
    obs = [rng.normal(0, 0.5, policy.cfg.observation.obs_dim).astype(np.float32) for _ in range(4)]
    for o in obs:
        o[5] = 8 / policy.cfg.observation.n_uavs_scale  # the swarm-size entry: N = 8
    got, errors = _call_from_threads(lambda o: shared.act_parts(policy, o), obs)
    assert not errors
    for o, g in zip(obs, got):
        want = single.act_parts(policy, o)
        for w, x in zip(want, g):
            np.testing.assert_allclose(x, w, atol=1e-5)
    assert shared.batch_stats()["act"] == {"calls": 4, "batches": 1}
    # one agent's bad observation fails its own call only
    bad = obs[0].copy()
    bad[5] = 40 / policy.cfg.observation.n_uavs_scale
    got, errors = _call_from_threads(lambda o: shared.act_parts(policy, o), [bad] + obs[1:])
    assert len(errors) == 1 and "outside the trained range" in str(errors[0]) and got[1:] != [None] * 3
    # the codec: four receivers of one image, each with its own noise and erasures
    codec = single.codec("models/codec_ppo.pt")
    n = codec.config.n_real
    clean = codec.encode(np.full((1, 64, 64, 3), 200, np.uint8))[0]
    items = [(clean + rng.normal(0, 0.3, n).astype(np.float32), rng.random(n) < 0.1) for _ in range(4)]
    got, errors = _call_from_threads(lambda it: shared.decode(codec, it[0], 0, it[1]), items)
    assert not errors
    images = []
    for (v, e), g in zip(items, got):
        want = single.decode(codec, v, 0, e)
        assert g.shape == want.shape and np.abs(g.astype(int) - want.astype(int)).max() <= 1
        images.append(want)
    det = single.detector("models/detector.pt")
    got, errors = _call_from_threads(lambda im: shared.detect(det, im), images)
    assert not errors
    for im, g in zip(images, got):
        np.testing.assert_allclose(g, det.detect(im), atol=1e-4)


def test_host_arguments_and_the_launchers_process_layout():
    assert parse_uavs("0-3") == [0, 1, 2, 3] and parse_uavs("4,5,7") == [4, 5, 7] and parse_uavs("0-1,8") == [0, 1, 8]
    for bad in ("", "a", "3-1", "1-"):
        with pytest.raises(ValueError):
            parse_uavs(bad)
    assert _autopilots("udpout:127.0.0.1:{port}", [2, 3], 15760) == ["udpout:127.0.0.1:15762", "udpout:127.0.0.1:15763"]
    assert _autopilots("udpin:0.0.0.0:1,udpin:0.0.0.0:2", [0, 1], 0) == ["udpin:0.0.0.0:1", "udpin:0.0.0.0:2"]
    with pytest.raises(ValueError):
        _autopilots("udpout:127.0.0.1:15760", [0, 1], 0)  # two UAVs on one autopilot link
    with pytest.raises(ValueError):
        _autopilots("a,b,c", [0, 1], 0)
    assert default_agents_per_process(4, 2) == 1 and default_agents_per_process(8, 2) == 1
    # real time beyond 8 UAVs: max(cores, N / 8) processes, hosts of at most 8
    assert default_agents_per_process(16, 2) == 8 and default_agents_per_process(64, 2) == 8
    assert default_agents_per_process(12, 2) == 6 and default_agents_per_process(9, 2) == 5
    assert default_agents_per_process(64, 16) == 4 and default_agents_per_process(16, 16) == 1
    assert all(default_agents_per_process(n, c) <= 8 for n in range(1, 65) for c in (1, 2, 4, 16))
    # lockstep: one process per core; a --kill naming an agent: one UAV per process
    assert default_agents_per_process(4, 2, clock="lockstep") == 2
    assert default_agents_per_process(9, 2, clock="lockstep") == 5
    assert default_agents_per_process(8, 16, clock="lockstep") == 1
    assert default_agents_per_process(16, 2, clock="lockstep", agent_faults=True) == 1
    per = -(-8 // usable_cores())  # ceil(N / cores) UAVs per process: 6 cores give 4 processes of 2
    assert len(LaunchConfig(n_uavs=8, clock="lockstep").uav_groups) == -(-8 // per)
    assert LaunchConfig(n_uavs=8, clock="lockstep", faults=("agent2@5",)).uav_groups == [[i] for i in range(8)]
    assert LaunchConfig(n_uavs=8, clock="lockstep", faults=("shim@5",)).uav_groups == LaunchConfig(
        n_uavs=8, clock="lockstep").uav_groups
    assert LaunchConfig(n_uavs=10, agents_per_process=4).uav_groups == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    with pytest.raises(ValueError):
        LaunchConfig(agents_per_process=-1)


def test_host_refuses_bad_uav_lists_with_a_clear_message():
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.host", "--uavs", "2-1", "--n-uavs", "4"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "runs backwards" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.host", "--uavs", "0-1", "--n-uavs", "4",
                        "--autopilot", "udpout:127.0.0.1:15760"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "several autopilots" in r.stderr, r.stderr


def test_missed_steps_count_late_merged_and_skipped_steps_against_those_due():
    st = AgentStats()
    assert missed_steps(st, [])["missed_step_fraction"] is None  # never flew the policy
    st.control_first_s, st.control_last_s = 10.0, 19.9  # 100 steps due at 10 Hz
    ran = [20.0] * 90 + [150.0] * 5  # 95 ran, 5 of them late; 5 never ran (merged or skipped)
    m = missed_steps(st, ran)
    assert m == {"expected_steps": 100, "missed_steps": 10, "missed_step_fraction": 0.1}
    assert missed_steps(st, [20.0] * 100)["missed_step_fraction"] == 0.0


def _launch(tmp_path, name, *args, timeout_s=420):
    out = tmp_path / name
    base = free_port_block(8)
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--out", str(out), "--base-port", str(base),
                        *args], capture_output=True, text=True, timeout=timeout_s)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    return r, summary, out


def _agent_summaries(out):
    got = {}
    for f in sorted((out / "agents").glob("agent_*.jsonl")):
        for line in reversed(f.read_text().splitlines()):
            if line.startswith('{"summary"'):
                got[int(f.stem.split("_")[1])] = json.loads(line)["summary"]
                break
    return got


@pytest.mark.slow
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_swarm_with_two_uavs_per_process_flies_the_mission(tmp_path, flavour):
    r, s, out = _launch(tmp_path, flavour, "-n", "4", "--scenario", "sparse", "--seed", "3", "--timeout", "90",
                        "--flavour", flavour, "--agents-per-process", "2", "--no-rerun")
    assert s is not None, r.stderr
    assert s["result"] == "success", (s, r.stdout[-2000:])
    assert s["collisions"] == 0 and s["min_separation_m"] >= 0.2, s
    assert s["agent_processes"] == 2 and s["agents_per_process"] == 2 and s["lost_uavs"] == []
    assert s["map_recall_min"] is not None and s["map_recall_min"] >= 0.8, s  # the hosted followers mapped too
    agents = _agent_summaries(out)
    assert sorted(agents) == [0, 1, 2, 3] and all(a["steps"] > 50 for a in agents.values())
    # two processes, two UAVs each; each UAV its own autopilot link (the sim saw every one armed)
    assert agents[0]["pid"] == agents[1]["pid"] != agents[2]["pid"] == agents[3]["pid"]
    assert all(v["armed"] for v in s["sitl_vehicles"]), s["sitl_vehicles"]
    assert s["missed_step_fraction"] is not None and s["rss_mb_per_uav"] > 0
    log = (out / "logs" / "host0.log").read_text()
    assert "flying UAVs 0,1" in log and "batched calls" in log and " act " in log


@pytest.mark.slow
def test_killing_a_host_fails_safe_its_uavs_and_the_launcher_names_them(tmp_path):
    _, s, out = _launch(tmp_path, "kill", "-n", "4", "--scenario", "sparse", "--seed", "2", "--timeout", "25",
                        "--agents-per-process", "2", "--kill", "agent3@4", "--no-rerun")
    assert s["crashed"] is None, s["crashed"]
    assert [(f["process"], f["uavs"]) for f in s["faults_injected"]] == [("host2", [2, 3])]
    assert s["lost_uavs"] == [2, 3]
    for i in (2, 3):  # both vehicles of the killed host: setpoints stopped, brake and hold
        assert s["sitl_vehicles"][i]["failsafe_brake"] >= 1, s["sitl_vehicles"]
    rows = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    kill_t = s["faults_injected"][0]["t_s"]
    later = [r for r in rows if r["t_s"] > kill_t + 3]
    moved = [abs(later[-1]["pos_ned_m"][i][0] - later[0]["pos_ned_m"][i][0]) for i in (0, 1)]
    assert max(moved) > 1.0  # the other host's UAVs kept flying
