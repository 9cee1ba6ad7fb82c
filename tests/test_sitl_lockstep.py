"""Lockstep clock and the scripted-flight demo, as real processes over real UDP."""

import json
import subprocess
import sys

from pymavlink.dialects.v20 import common as M

from tests.mav_client import Gcs, free_port_block, start_sitl, stop


def test_lockstep_waits_for_the_controller_and_runs_fast_when_it_answers():
    p, base = start_sitl(1, "--clock", "lockstep", "--lockstep-timeout", "0.5", "--lockstep-period", "0.1")
    try:
        g = Gcs(base)
        assert g.connect() is not None
        # a slow controller, one message every 0.25 s wall: one 0.1 s step per message, so
        # simulated time crawls at ~0.4x instead of racing ahead or running at real time
        g.heartbeats = False
        first = g.wait("LOCAL_POSITION_NED", fresh=True)
        last = first
        for _ in range(8):
            g.send(g.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            for m in g.pump(0.25, heartbeat=False):
                if m.get_type() == "LOCAL_POSITION_NED":
                    last = m
        advanced_ms = last.time_boot_ms - first.time_boot_ms
        assert 500 <= advanced_ms <= 1000, advanced_ms
        # answering every step with a setpoint (and nothing else): time runs as fast as we answer
        g.heartbeats = False
        start = g.wait("LOCAL_POSITION_NED")
        n = 0
        last = start
        while n < 100:
            m = g.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > last.time_boot_ms, timeout_s=2.0)
            assert m is not None
            last = m
            g.setpoint(0x0DC7)
            n += 1
        steps = (last.time_boot_ms - start.time_boot_ms) / 100.0
        assert 95 <= steps <= 103  # one 0.1 s step per answer (a rare 0.5 s stall may add one)
        g.close()
    finally:
        assert stop(p) == 0


def test_scripted_flight_demo_lands_everyone_without_collision(tmp_path):
    base = free_port_block(3)
    r = subprocess.run([sys.executable, "-m", "sitl.demo", "-n", "3", "--base-port", str(base), "--out", str(tmp_path),
                        "--timeout", "90"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr + r.stdout
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["controllers_failed"] == [] and s["collisions"] == 0 and s["min_separation_m"] > 0.5
    assert s["t_sim_s"] > 8  # a box of 2 m sides at 0.8 m/s plus take-off and landing
    rows = [json.loads(x) for x in (tmp_path / "truth.jsonl").read_text().splitlines()]
    assert any(all(r["armed"]) for r in rows) and not any(rows[-1]["armed"])
    assert max(-p[2] for r in rows for p in r["pos_ned_m"]) > 2.8  # they did fly at 3 m


def test_cli_refuses_bad_scenario_and_busy_port(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sitl", "--scenario", "nowhere"], capture_output=True, text=True)
    assert r.returncode == 2 and "choose one of" in r.stderr
    bad = tmp_path / "s.toml"
    bad.write_text("n_obstacles = -1\n")
    r = subprocess.run([sys.executable, "-m", "sitl", "--scenario", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "n_obstacles" in r.stderr
    p, base = start_sitl(1)
    try:
        r = subprocess.run([sys.executable, "-m", "sitl", "--base-port", str(base)], capture_output=True, text=True)
        assert r.returncode == 2 and "choose another --base-port" in r.stderr
    finally:
        stop(p)


def test_sigint_shuts_down_cleanly(tmp_path):
    p, base = start_sitl(2)
    g = Gcs(base)
    assert g.connect() is not None
    p.send_signal(2)
    assert p.wait(timeout=10) == 0
    assert "stopped at t_sim" in p.stdout.read()
    g.close()


def test_camera_frames_reach_the_leader_link():
    import cv2
    import numpy as np

    from sitl.camera import read_png_pose

    p, base = start_sitl(2, "--speedup", "4", "--camera-hz", "2")
    try:
        g = Gcs(base)
        g.connect()
        assert g.take_off("ardupilot", 3.0) is not None
        hs = g.wait("DATA_TRANSMISSION_HANDSHAKE", timeout_s=5)
        assert hs.type == M.MAVLINK_DATA_STREAM_IMG_PNG and (hs.width, hs.height) == (64, 64)
        parts = {}
        for m in g.pump(1.0):
            if m.get_type() == "DATA_TRANSMISSION_HANDSHAKE" and parts:
                break
            if m.get_type() == "ENCAPSULATED_DATA":
                parts[m.seqnr] = bytes(m.data)
        hs2 = g.wait("DATA_TRANSMISSION_HANDSHAKE", timeout_s=5)
        frame = {}
        for m in g.pump(3.0):
            if m.get_type() == "DATA_TRANSMISSION_HANDSHAKE":  # the next frame began before this one
                hs2, frame = m, {}                             # was whole (a part lost): take that one
            elif m.get_type() == "ENCAPSULATED_DATA":
                frame.setdefault(m.seqnr, bytes(m.data))
            if len(frame) == hs2.packets:
                break
        assert len(frame) == hs2.packets, (len(frame), hs2.packets)
        png = b"".join(frame[k] for k in range(hs2.packets))[: hs2.size]
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (64, 64, 3)
        pose = read_png_pose(png)
        assert abs(pose["down_m"] + 3.0) < 0.3 and pose["t_s"] > 0
        g.close()
    finally:
        stop(p)
