"""A keyed ground station takes one UAV over in a launched flight (both flavours).

An N = 8 ``swarm-launch`` run with per-vehicle keys; 20 simulated s into the mission a station
holding only UAV 3's autopilot key (derived from the run's master key, as a user does) runs
``scripts/takeover_station.py --mode LAND`` against vehicle 3's link. The vehicle lands in its
flavour's normal time, UAV 3's agent logs the take-over and stops commanding it, the other
agents hear it and fly round it, the other 7 reach the target with no contact, and the summary
reports UAV 3 as taken over, not lost.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from comms.radio.signing import key_file_for_tests, new_key
from tests.autopilots import interrupt

ROOT = Path(__file__).resolve().parents[1]
N, UAV, AT_S = 8, 3, 20.0


def _truth_rows(path: Path, pos: int) -> tuple[list[dict], int]:
    if not path.exists():
        return [], pos
    with open(path) as f:
        f.seek(pos)
        chunk = f.read()
    cut = chunk.rfind("\n") + 1
    return [json.loads(x) for x in chunk[:cut].splitlines() if x.strip()], pos + cut


@pytest.mark.timeout(900)
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_keyed_station_lands_uav3_mid_flight_and_the_swarm_flies_on(tmp_path, flavour):
    master = key_file_for_tests(tmp_path / "fleet.key", new_key())
    run = tmp_path / "run"
    from tests.mav_client import free_port_block
    base = free_port_block(N)
    launcher = subprocess.Popen(
        [sys.executable, "-m", "autonomy.flight.launcher", "-n", str(N), "--scenario", "sparse", "--seed", "5",
         "--flavour", flavour, "--keys", "per-vehicle", "--signing-key", str(master), "--base-port", str(base),
         "--no-rerun", "--out", str(run), "--timeout", "120"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    station_out = None
    started = took_s = None
    try:
        uav_key = tmp_path / "uav3.key"
        subprocess.run([sys.executable, "-m", "comms.radio.signing", "derive", str(master), "--uav", str(UAV),
                        "-o", str(uav_key)], check=True, capture_output=True, timeout=60)
        pos, t_end = 0, time.monotonic() + 600
        while time.monotonic() < t_end and launcher.poll() is None:
            rows, pos = _truth_rows(run / "truth.jsonl", pos)
            for r in rows:
                if started is None and (np.asarray(r["pos_ned_m"])[:, 2] < -2.5).all():
                    started = r["t_s"]
            if started is not None and rows and rows[-1]["t_s"] - started >= AT_S:
                took_s = rows[-1]["t_s"]
                station_out = subprocess.run(
                    [sys.executable, str(ROOT / "scripts" / "takeover_station.py"), "--connect",
                     f"udpout:127.0.0.1:{base + UAV}", "--key", str(uav_key), "--mode", "LAND"],
                    capture_output=True, text=True, timeout=120)
                break
            time.sleep(0.2)
        assert station_out is not None, "the mission never ran 20 s"
        assert station_out.returncode == 0, station_out.stdout + station_out.stderr
        out, _ = launcher.communicate(timeout=600)
    finally:
        if launcher.poll() is None:
            interrupt(launcher)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["success"], out[-3000:]
    assert summary["collisions"] == 0
    assert [t["uav"] for t in summary["taken_over"]] == [UAV] and summary["taken_over"][0]["by_sysid"] == 255
    assert summary["taken_over"][0]["mode"] == "LAND"
    assert summary["lost_uavs"] == [] and summary["crashed"] is None
    assert "taken over" in out  # the summary's human lines say so
    # UAV 3 landed in the flavour's normal time: 3 m at sitl's descent rates, well inside 20 s
    rows, _ = _truth_rows(run / "truth.jsonl", 0)
    after = [r for r in rows if r["t_s"] >= took_s]
    down = [r["t_s"] for r in after if r["pos_ned_m"][UAV][2] > -0.1]
    assert down and down[0] - took_s <= 20.0, "UAV 3 did not land"
    # its agent logged the take-over and stopped commanding; the others heard it
    logs = {p.stem: p.read_text() for p in (run / "agents").glob("agent_*.jsonl")}
    agent3 = [json.loads(x) for x in logs[f"agent_{UAV}"].splitlines()]
    summ3 = [r["summary"] for r in agent3 if "summary" in r][0]
    assert summ3["taken_over"] and summ3["taken_over"]["mode"] == ("LAND" if flavour == "ardupilot" else "AUTO.LAND")
    steps_after = [r for r in agent3 if "accel_cmd" in r and r["t_s"] > summ3["taken_over"]["t_s"]]
    assert not steps_after  # no setpoint after the take-over
    heard = [name for name, text in logs.items() if name != f"agent_{UAV}" and f"UAV {UAV} was taken over" in text]
    assert len(heard) >= N - 2, heard
