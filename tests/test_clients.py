"""Conformance with real clients from PyPI, each flown as its users fly it: MAVSDK-Python's
offboard flow on both simulator flavours and on the real ArduCopter and PX4 builds (one script,
``tests/clients/mavsdk_flow.py``, so the simulator and the firmware are held to the same
steps; a step that passes on the firmware and fails on the simulator is a simulator bug),
MAVProxy's scripted session on the ArduPilot flavour, and pymavlink's ground-station flow
with REQUEST_DATA_STREAM and SET_MESSAGE_INTERVAL on both flavours."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from tests import autopilots as aps
from tests.mav_client import start_sitl, stop

ROOT = Path(__file__).resolve().parents[1]
FLOW = ROOT / "tests" / "clients" / "mavsdk_flow.py"
pytestmark = pytest.mark.slow


def _run_mavsdk_flow(url: str, *, ready_timeout_s: float = 90.0) -> list[dict]:
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (mavsdk >= 4) is in the test extra: bash scripts/setup.sh")
    r = subprocess.run([sys.executable, str(FLOW), url, "--ready-timeout", str(ready_timeout_s)],
                       capture_output=True, text=True, timeout=ready_timeout_s * 2 + 180)
    steps = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    failed = [s for s in steps if not s["ok"]]
    assert not failed and [s["step"] for s in steps] == list(_flow_steps()), \
        f"MAVSDK flow on {url}: {steps}\nstderr tail:\n{r.stderr[-2000:]}"
    assert r.returncode == 0
    return steps


def _flow_steps() -> tuple[str, ...]:
    sys.path.insert(0, str(FLOW.parent))
    try:
        import mavsdk_flow
    finally:
        sys.path.pop(0)
    return mavsdk_flow.STEPS


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_flies_the_simulator(flavour):
    p, base = start_sitl(1, "--flavour", flavour, "--speedup", "4")
    try:
        steps = _run_mavsdk_flow(f"udpout://127.0.0.1:{base}")
        assert len(steps) == 9
    finally:
        assert stop(p) == 0


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_flies_the_real_firmware(flavour, tmp_path, request):
    if flavour == "ardupilot":
        found = aps.ardupilot_sitl()
        if isinstance(found, str):
            pytest.skip(found)
        ap = aps.start_ardupilot(tmp_path / "ap")
        url = f"udpin://127.0.0.1:{ap.client_port}"  # SERIAL1, a second ground-station link
    else:
        ap = aps.start_px4(tmp_path / "ap", request.getfixturevalue("px4_dir"))
        url = ap.companion.replace("udpin:", "udpin://")  # the onboard link, where MAVSDK listens on PX4
    try:
        steps = _run_mavsdk_flow(url, ready_timeout_s=120.0)
        assert len(steps) == 9
    finally:
        ap.close()


def _mavproxy() -> tuple[Path, dict] | str:
    site = Path(os.environ.get("SWARM_MAVPROXY", ROOT / ".venv" / "mavproxy"))
    script = site / "bin" / "mavproxy.py"
    if not script.is_file():
        return f"no MAVProxy at {site} (scripts/setup.sh installs it there; or set SWARM_MAVPROXY)"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    return script, env


class _MavproxySession:
    """MAVProxy driven as its users script it: commands typed on its console, its printed
    answers read back."""

    def __init__(self, master: str) -> None:
        found = _mavproxy()
        if isinstance(found, str):
            pytest.skip(found)
        script, env = found
        self.proc = subprocess.Popen([sys.executable, str(script), f"--master={master}", "--no-state",
                                      "--default-modules=param,mode,arm,cmdlong,misc"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env, bufsize=1)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait(self, text: str, timeout_s: float, since: int = 0) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in line for line in self.lines[since:]):
                return True
            time.sleep(0.1)
        return False

    def type(self, command: str) -> int:
        mark = len(self.lines)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def arm(self, tries: int = 30) -> bool:
        """``arm throttle`` until ACCEPTED: the firmware refuses until its EKF uses GPS, and
        users type it again."""
        for _ in range(tries):
            mark = self.type("arm throttle")
            if self.wait("COMPONENT_ARM_DISARM: ACCEPTED", 5, mark):
                return self.wait("ARMED", 5, mark)
            time.sleep(2)
        return False

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


def _vehicle_for(target: str, flavour: str, tmp_path: Path, request):
    """(MAVProxy --master, closer) for the simulator's flavour or the real firmware."""
    if target == "sim":
        p, base = start_sitl(1, "--flavour", flavour, "--speedup", "2")
        return f"udpout:127.0.0.1:{base}", lambda: stop(p) == 0
    if flavour == "ardupilot":
        found = aps.ardupilot_sitl()
        if isinstance(found, str):
            pytest.skip(found)
        ap = aps.start_ardupilot(tmp_path / "ap")
        master = f"udpin:127.0.0.1:{ap.client_port}"
    else:
        ap = aps.start_px4(tmp_path / "ap", request.getfixturevalue("px4_dir"))
        master = ap.companion
    return master, lambda: ap.close() is None


@pytest.mark.parametrize("target", ["sim", "firmware"])
def test_mavproxy_scripted_session_flies_ardupilot(target, tmp_path, request):
    master, close = _vehicle_for(target, "ardupilot", tmp_path, request)
    s = None
    try:
        s = _MavproxySession(master)
        assert s.wait("online system 1", 60), s.lines
        assert s.wait("parameters", 60), s.lines  # its parameter fetch at connect
        mark = s.type("param fetch")
        assert s.wait("Received", 30, mark), s.lines
        mark = s.type("param show WPNAV_SPEED")
        assert s.wait("WPNAV_SPEED", 5, mark), s.lines
        mark = s.type("mode guided")
        assert s.wait("Mode GUIDED", 10, mark) or s.wait("GUIDED>", 1, mark), s.lines
        assert s.arm(), s.lines[-30:]
        mark = s.type("takeoff 3")
        assert s.wait("NAV_TAKEOFF: ACCEPTED", 10, mark), s.lines[-30:]
        time.sleep(6)
        mark = s.type("mode land")
        assert s.wait("Mode LAND", 10, mark), s.lines[-30:]
        assert s.wait("DISARMED", 60, mark), s.lines[-30:]
    finally:
        if s is not None:
            s.close()
        assert close()


@pytest.mark.parametrize("target", ["sim", "firmware"])
def test_mavproxy_scripted_session_flies_px4(target, tmp_path, request):
    """MAVProxy 1.8.75's ``mode TAKEOFF`` / ``mode LAND`` fail inside MAVProxy on PX4 ("required
    argument is not a float", the real SIH too), and its ``takeoff N`` sends latitude/longitude
    0, 0 and N m above sea level, which PX4 reads literally: PX4 users send the commands with
    ``long``, NaN for the defaults."""
    master, close = _vehicle_for(target, "px4", tmp_path, request)
    s = None
    try:
        s = _MavproxySession(master)
        assert s.wait("online system", 60), s.lines
        assert s.wait("parameters", 60), s.lines
        s.type("param set MIS_TAKEOFF_ALT 3")
        time.sleep(1.0)
        mark = s.type("param show MIS_TAKEOFF_ALT")
        assert s.wait("MIS_TAKEOFF_ALT  3.0", 10, mark), s.lines[-30:]
        assert s.arm(), s.lines[-30:]
        mark = s.type("long NAV_TAKEOFF 0 0 0 nan nan nan nan")
        assert s.wait("NAV_TAKEOFF: ACCEPTED", 10, mark), s.lines[-30:]
        assert s.wait("Mode TAKEOFF", 10, mark) or s.wait("TAKEOFF>", 1, mark), s.lines[-30:]
        assert not s.wait("Already higher", 3, mark), s.lines[-30:]
        time.sleep(5)
        mark = s.type("long NAV_LAND")
        assert s.wait("NAV_LAND: ACCEPTED", 10, mark), s.lines[-30:]
        assert s.wait("Mode LAND", 10, mark) or s.wait("LAND>", 1, mark), s.lines[-30:]
        assert s.wait("DISARMED", 60, mark), s.lines[-30:]
    finally:
        if s is not None:
            s.close()
        assert close()


def _rate_hz(m, msg_type: str, seconds: float) -> float:
    end, n = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        if m.recv_match(type=msg_type, blocking=True, timeout=0.2) is not None:
            n += 1
    return n / seconds


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_pymavlink_ground_station_flow(flavour):
    """mavutil as a ground-station script uses it: heartbeat, stream requests, mode, arm,
    take-off, land, disarmed."""
    p, base = start_sitl(1, "--flavour", flavour)
    m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base}", source_system=255, source_component=190)
    try:
        m.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # udpout: speak first
        assert m.wait_heartbeat(timeout=10) is not None
        assert m.target_system == 1

        # the old way (ArduPilot's SRn_ rates) and the new one (per message), as GCSs send them
        m.mav.request_data_stream_send(m.target_system, m.target_component, M.MAV_DATA_STREAM_POSITION, 4, 1)
        m.mav.command_long_send(m.target_system, m.target_component, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000, float("nan"), float("nan"),
                                float("nan"), float("nan"), 0)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.command == M.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == 0
        assert 7.0 <= _rate_hz(m, "LOCAL_POSITION_NED", 2.0) <= 13.0
        assert _rate_hz(m, "GLOBAL_POSITION_INT", 2.0) >= 2.0

        def heartbeat_keepalive():
            m.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        if flavour == "ardupilot":  # ArduCopter takes off from GUIDED; PX4 switches to TAKEOFF itself
            m.set_mode("GUIDED")
            hb = None
            deadline = time.monotonic() + 10
            while hb is None and time.monotonic() < deadline:
                heartbeat_keepalive()
                got = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                hb = got if got is not None and got.get_srcSystem() == 1 and got.custom_mode == 4 else None
            assert hb is not None, "no GUIDED heartbeat after set_mode"
        m.arducopter_arm()
        deadline = time.monotonic() + 10
        while not m.motors_armed() and time.monotonic() < deadline:
            heartbeat_keepalive()
            m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        assert m.motors_armed()

        alt_param = 3.0 if flavour == "ardupilot" else float("nan")  # PX4: NaN is MIS_TAKEOFF_ALT
        m.mav.command_long_send(m.target_system, m.target_component, M.MAV_CMD_NAV_TAKEOFF, 0,
                                0, 0, 0, float("nan"), float("nan"), float("nan"), alt_param)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.command == M.MAV_CMD_NAV_TAKEOFF and ack.result == 0, ack
        up = None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and up is None:
            heartbeat_keepalive()
            pos = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.5)
            up = pos if pos is not None and pos.z < -2.0 else None
        assert up is not None

        m.mav.command_long_send(m.target_system, m.target_component, M.MAV_CMD_NAV_LAND, 0,
                                0, 0, 0, float("nan"), float("nan"), float("nan"), 0)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.command == M.MAV_CMD_NAV_LAND and ack.result == 0, ack
        deadline = time.monotonic() + 30
        while m.motors_armed() and time.monotonic() < deadline:
            heartbeat_keepalive()
            m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        assert not m.motors_armed()
    finally:
        m.close()
        assert stop(p) == 0
