"""``swarm-launch --firmware ardupilot|px4``: the default mission flown by N = 4 real ArduCopter (or PX4) SITL
firmwares over our world (sitl.ardupilot_json as their physics, sitl.world_sensors as the
leader's camera and everyone's proximity, the agents in companion mode on SERIAL2).

Needs the stock build in ../shared/autopilots (tests/autopilots.py finds it; skipped with the
reason when absent). Each run boots four EKFs (~40 s) and flies in real time (~100 s wall).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.firmware_launch import find_ardupilot

ROOT = Path(__file__).resolve().parents[1]


def _arducopter_procs() -> list[str]:
    out = subprocess.run(["pgrep", "-af", "arducopter"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "--model JSON" in line]


@pytest.fixture(scope="module")
def arducopter():
    found = find_ardupilot()
    if isinstance(found, str):
        pytest.skip(found)
    return found


def _autopilot_warnings(run: Path) -> list[str]:
    """The firmwares' warnings the agents logged (STATUSTEXT of severity warning or worse), and
    the agents' own word on the autopilot's GUIDED settings."""
    return [line for f in (run / "logs").glob("agent*.log") for line in f.read_text().splitlines()
            if "autopilot says" in line or "GUID_OPTIONS" in line]


def _px4_procs() -> list[str]:
    out = subprocess.run(["pgrep", "-af", "bin/px4"], capture_output=True, text=True).stdout
    return out.splitlines()


def _launch(tmp_path: Path, *extra: str, firmware: str = "ardupilot") -> tuple[dict, str]:
    procs = _px4_procs if firmware == "px4" else _arducopter_procs
    before = set(procs())
    run = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--firmware", firmware, "-n", "4",
                        "--no-rerun", "--out", str(run), *extra], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert set(procs()) <= before, "a firmware process outlived the run"
    assert (run / "summary.json").exists(), r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads((run / "summary.json").read_text()), r.stdout + r.stderr


@pytest.mark.timeout(700)
def test_default_mission_on_four_real_arducopters(tmp_path, arducopter):
    """The mission succeeds without a contact, every follower's map complete, and no EKF or
    failsafe warning; GUIDED passes the accelerations through (sitl/params/companion_accel.parm:
    no GUID_OPTIONS warning) and the shield looks ahead by the firmware's lag (docs/firmware.md;
    bench/flight_matrix.py --firmware ardupilot flies 10 seeds)."""
    s, out = _launch(tmp_path)
    assert s["success"] and s["collisions"] == 0, out[-3000:]
    assert s["map_recall_min"] == 1.0  # the world's camera reached the leader, the broadcast every follower
    assert s["firmware"]["kind"] == "ardupilot" and all(t < 120 for t in s["firmware"]["ready_wall_s"])
    assert s["missed_step_fraction"] is not None and s["missed_step_fraction"] <= 0.05
    warnings = _autopilot_warnings(Path(s["run_dir"]))
    assert not [w for w in warnings if "EKF" in w or "ailsafe" in w or "GUID_OPTIONS" in w], warnings


@pytest.fixture(scope="module")
def px4():
    from sitl.px4_launch import find_px4
    found = find_px4()
    if isinstance(found, str):
        pytest.skip(found)
    return found


@pytest.mark.timeout(600)
def test_a_killed_firmware_is_reported_lost_and_the_others_fly_on(tmp_path, px4):
    """PX4 (its estimator is up in ~6 s; the mission is contact-free there): UAV 2's firmware
    killed 8 s into the mission; it is reported lost, its fall is not the swarm's contact, and
    the other three reach the target in formation."""
    s, out = _launch(tmp_path, "--kill", "fw2@8", firmware="px4")
    assert s["lost_uavs"] == [2], out[-3000:]
    assert s["crashed"] is None
    assert s["success"], out[-3000:]
    assert s["collisions"] == 0


@pytest.mark.timeout(600)
def test_default_mission_on_four_real_px4s(tmp_path, px4):
    s, out = _launch(tmp_path, firmware="px4")
    assert s["success"], out[-3000:]
    assert s["collisions"] == 0 and s["map_recall_min"] == 1.0
    assert s["firmware"]["kind"] == "px4"
