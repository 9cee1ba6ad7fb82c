"""End to end: real processes, real UDP, real MAVLink, the shipped weights.

The swarm launcher with sitl, the radio shim and one agent per UAV; companion mode against
sitl in both flavours; fault injection (a follower or the leader killed mid-run).
"""

import json
import signal
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as M

from autonomy.flight.launcher import usable_cores
from tests.mav_client import Gcs, free_port_block, start_sitl, stop

pytestmark = pytest.mark.slow


def _launch(tmp_path, name, *args, timeout_s=420):
    out = tmp_path / name
    base = free_port_block(8)
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--out", str(out), "--base-port", str(base), *args],
                       capture_output=True, text=True, timeout=timeout_s)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    return r, summary, out


def test_launcher_n4_sparse_lockstep_flies_the_mission_safely(tmp_path):
    # The mission as the issue states it: the swarm reaches the target in formation, with no
    # collision of any kind, and the launcher exits 0.
    r, s, out = _launch(tmp_path, "semantic", "-n", "4", "--scenario", "sparse", "--seed", "3", "--timeout", "90")
    assert s is not None, r.stderr
    assert s["result"] == "success", (s, r.stdout[-2000:])
    assert r.returncode == 0
    assert s["collisions"] == 0 and s["collisions_by_kind"] == {"obstacle": 0, "uav": 0, "bounds": 0}, s
    assert s["min_separation_m"] >= 0.2 and s["formation_error_final_m"] <= 0.6
    assert s["map_error_mean_m"] is not None and s["map_error_mean_m"] < 0.3
    assert s["map_recall_min"] is not None and s["map_recall_min"] >= 0.8, s  # every follower mapped what the leader saw
    assert s["payloads_sent"] > 5 and s["payloads_received"] >= 3 * s["payloads_sent"] - 6
    assert s["crashed"] is None and s["faults_injected"] == []
    # a valid recording: every process wrote one, and they merge and verify
    rv = subprocess.run([sys.executable, "-m", "viz.review", str(out)], capture_output=True, text=True, timeout=180)
    assert rv.returncode == 0, rv.stdout + rv.stderr
    assert "verified" in rv.stdout and (out / "run.rrd").stat().st_size > 10_000
    assert (out / "plots" / "formation.png").exists()
    names = sorted(p.name for p in (out / "rrd").glob("*.rrd"))
    # one recording per agent process (in lockstep one per core: an agent host named after its
    # first UAV when it flies several) and the launcher's
    k = s["agents_per_process"]
    assert s["agent_processes"] == -(-4 // k) and k == -(-4 // min(4, usable_cores()))
    procs = [f"agent{i}.rrd" for i in range(4)] if k == 1 else [f"host{i}.rrd" for i in range(0, 4, k)]
    assert names == sorted(procs + ["launcher.rrd"])


def test_low_snr_semantic_maps_the_obstacles_decaf_maps_none_both_reach_the_target_safely(tmp_path):
    # What this shows, measured (4 flights, seed 5): at 0 dB Rayleigh the semantic followers
    # still map the obstacles the leader's camera covered (recall 1.00 / 0.83 worst follower,
    # 6 obstacles; mean error 0.073 / 0.056 m); DecAF's followers have no map; both reach the
    # target with no contact (t_sim 39-46 s of 60). The semantic swarm was also faster to the
    # target (20.3 / 19.4 s vs 24.8 / 22.6 s) with a smaller mean formation error (0.52 / 0.48
    # vs 0.60 / 0.62 m), but two runs each do not make that a robust test, so it is not asserted.
    _, sem, _ = _launch(tmp_path, "sem", "-n", "4", "--scenario", "sparse", "--seed", "5", "--timeout", "60",
                        "--scheme", "semantic", "--channel", "rayleigh", "--snr-db", "0", "--no-rerun")
    _, dec, _ = _launch(tmp_path, "decaf", "-n", "4", "--scenario", "sparse", "--seed", "5", "--timeout", "60",
                        "--scheme", "none", "--no-rerun")
    for s in (sem, dec):  # both reach the target (no timeout) with no contact of any kind
        assert s is not None and s["crashed"] is None and s["result"] == "success", s
        assert s["collisions"] == 0 and s["min_separation_m"] >= 0.2, s
    # the semantic maps are right despite the channel: most covered obstacles, each within 0.3 m
    assert sem["map_obstacles_covered"] >= 3 and sem["payloads_received"] > 0, sem
    assert sem["map_recall_mean"] >= 0.75 and sem["map_error_mean_m"] < 0.3, sem
    assert dec["payloads_sent"] == 0 and dec["map_tracks_mean"] == 0 and dec["map_recall_mean"] is None, dec


def test_follower_killed_enters_failsafe_and_the_rest_continue(tmp_path):
    _, s, out = _launch(tmp_path, "kill", "-n", "4", "--scenario", "sparse", "--seed", "2", "--timeout", "25",
                        "--kill", "agent2@4", "--no-rerun")
    assert s["crashed"] is None and [f["process"] for f in s["faults_injected"]] == ["agent2"]
    v3 = s["sitl_vehicles"][2]
    assert v3["failsafe_brake"] >= 1  # setpoints stopped: brake and hold
    rows = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    kill_t = s["faults_injected"][0]["t_s"]
    later = [r for r in rows if r["t_s"] > kill_t + 3]
    moved = [abs(later[-1]["pos_ned_m"][i][0] - later[0]["pos_ned_m"][i][0]) for i in (0, 1, 3)]
    assert max(moved) > 1.0  # the others kept flying


def test_leader_killed_followers_fall_back_to_local_sensing(tmp_path):
    _, s, out = _launch(tmp_path, "leader", "-n", "4", "--scenario", "sparse", "--seed", "2", "--timeout", "25",
                        "--kill", "agent0@4", "--no-rerun")
    assert s["crashed"] is None and s["fallback_events"] >= 3  # each follower fell back once
    for i in (1, 2, 3):
        text = (out / "logs" / f"agent{i}.log").read_text()
        assert "local sensing only (DecAF)" in text


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_companion_mode_against_sitl_and_pilot_takeover(tmp_path, flavour):
    """Agents as separate processes against sitl as a real autopilot would be; the pilot
    takes vehicle 2 over by a mode change: its agent stops commanding (it stays up, broadcasting
    its state flagged piloted, so the swarm flies round it) and, stopped, does not land it."""
    n = 4
    sim, base = start_sitl(n, "--flavour", flavour, "--clock", "realtime")
    shim = subprocess.Popen([sys.executable, "-m", "comms.radio.shim", "--port", "0"], stdout=subprocess.PIPE, text=True)
    addr = shim.stdout.readline().strip().rsplit(" ", 1)[-1]
    agents = []
    try:
        for i in range(n):
            agents.append(subprocess.Popen(
                [sys.executable, "-m", "autonomy.flight.agent", "--role", "leader" if i == 0 else "follower", "--uav", str(i),
                 "--n-uavs", str(n), "--autopilot", f"udpout:127.0.0.1:{base + i}", "--radio", addr,
                 "--target", "18,0", "--log-dir", str(tmp_path)],
                stdout=open(tmp_path / f"agent{i}.out", "w"), stderr=subprocess.STDOUT))
        g = Gcs(base + 1, target=2)
        offboard = 4 if flavour == "ardupilot" else 6 << 16
        assert g.wait("HEARTBEAT", lambda m: m.custom_mode == offboard and m.base_mode & 128, timeout_s=120) is not None
        up = g.wait("LOCAL_POSITION_NED", lambda m: m.z < -4.7, timeout_s=120)
        assert up is not None
        g.pump(6.0)
        lp = g.wait("LOCAL_POSITION_NED")
        assert lp.z < -4.5 and lp.x > up.x + 0.5  # flying the policy towards the target (north)
        # the pilot takes over: LOITER / HOLD
        hold = (1, 5) if flavour == "ardupilot" else (1, 4, 3)
        assert g.command(M.MAV_CMD_DO_SET_MODE, *hold).result == 0
        end = time.monotonic() + 30
        while "pilot has control" not in (tmp_path / "agent1.out").read_text() and time.monotonic() < end:
            g.pump(0.5)
        assert "taken over" in (tmp_path / "agent1.out").read_text()
        g.pump(3.0)
        hb = g.wait("HEARTBEAT")
        assert hb.custom_mode != offboard  # the agent did not fight the pilot
        for i in (0, 2, 3):
            assert agents[i].poll() is None  # the rest fly on
        end = time.monotonic() + 15
        while time.monotonic() < end and "UAV 1 was taken over" not in (tmp_path / "agent2.out").read_text():
            g.pump(0.5)
        assert "UAV 1 was taken over" in (tmp_path / "agent2.out").read_text()  # the swarm heard it
        agents[1].send_signal(signal.SIGINT)
        assert agents[1].wait(timeout=30) == 0
        assert "commanding LAND" not in (tmp_path / "agent1.out").read_text()  # the pilot's vehicle, not the agent's
        assert g.wait("HEARTBEAT").custom_mode != offboard
        g.close()
    finally:
        for p in agents:
            if p.poll() is None:
                p.terminate()
        for p in agents:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
        shim.terminate()
        shim.wait(timeout=10)
        stop(sim)


def test_agent_reports_missing_autopilot_and_bad_model(tmp_path):
    port = free_port_block(1)
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.agent", "--autopilot", f"udpout:127.0.0.1:{port}",
                        "--heartbeat-timeout", "2", "--scheme", "none", "--role", "follower", "--uav", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no heartbeat" in (r.stdout + r.stderr)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.agent", "--policy", str(bad)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "cannot load a model" in r.stderr
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.agent", "--autopilot", "nonsense://x"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "error" in r.stderr


def test_launcher_refuses_bad_input_and_leaves_nothing_behind(tmp_path):
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "-n", "40"], capture_output=True, text=True)
    assert r.returncode == 2 and "n_uavs" in r.stderr
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--policy", str(tmp_path / "missing.pt")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "missing" in r.stderr
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--kill", "agent9@3"], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "fault" in r.stderr


def test_launcher_names_the_child_that_died(tmp_path):
    bad = tmp_path / "codec.pt"
    bad.write_bytes(b"\x00" * 100)
    r, s, _ = _launch(tmp_path, "crash", "-n", "4", "--codec", str(bad), "--no-rerun", timeout_s=300)
    assert r.returncode == 1 and s["crashed"]["process"].startswith(("agent", "host"))  # host: in lockstep, 2 cores
    assert "died with exit code 2" in r.stderr and "cannot load a model" in r.stderr


def test_launcher_ctrl_c_stops_every_child(tmp_path):
    import signal
    out = tmp_path / "ctrlc"
    base = free_port_block(4)
    p = subprocess.Popen([sys.executable, "-m", "autonomy.flight.launcher", "-n", "4", "--out", str(out), "--base-port",
                          str(base), "--no-rerun"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 180
    # every child up (agent logs open), then Ctrl-C at once, long before any mission could end
    # (waiting 2 s more let a fast lockstep run reach its target first under CI's load)
    while time.monotonic() < deadline and len(list((out / "agents").glob("agent_*.jsonl"))) < 4:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    p.wait(timeout=60)
    time.sleep(0.5)
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
    assert left == [], f"orphans: {left}"
    assert json.loads((out / "summary.json").read_text())["result"] == "interrupted"
