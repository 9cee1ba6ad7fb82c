"""One agent against a real, stock autopilot (companion-computer mode, issue 14): a stock
ArduCopter SITL (copter.parm, the agent on SERIAL2 with stream rates 0, started together at
boot) and a stock PX4 SIH SITL (agent on the onboard link). Take-off, flight to the target,
LAND on SIGINT during the climb and in flight, and an agent restarted while the vehicle flies
(it takes over without a take-off). Skipped with a message where the builds are absent (see
tests/autopilots.py); CI has them beside the repository."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests import autopilots as aps

pytestmark = pytest.mark.slow
TARGET = (10.0, 0.0)
ALT = 5.0


def _ardupilot_or_skip():
    found = aps.ardupilot_sitl()
    if isinstance(found, str):
        pytest.skip(found)


def _start(flavour: str, run_dir: Path, px4_dir=None) -> aps.Autopilot:
    if flavour == "ardupilot":
        _ardupilot_or_skip()
        return aps.start_ardupilot(run_dir)
    return aps.start_px4(run_dir, px4_dir)


def _steps(log: Path) -> list[dict]:
    if not log.exists():
        return []
    return [r for r in map(json.loads, log.read_text().splitlines()) if "pos_ned_m" in r]


def _ground_z(log: Path) -> float:
    """The local z the agent took off from (its altitudes are above it): PX4's EKF origin sits
    off the ground (seen 0.2-0.4 m above the vehicle at arming), ArduPilot's on it."""
    rows = [r for r in map(json.loads, log.read_text().splitlines()) if "ground_z_m" in r]
    assert rows, f"no take-off record (ground_z_m) in {log}"
    return rows[0]["ground_z_m"]


def _land_mode(ap: aps.Autopilot) -> int:
    return aps.ARDU_LAND if ap.flavour == "ardupilot" else aps.PX4_LAND


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_sigint_during_the_climb_lands(tmp_path, flavour, request):
    ap = _start(flavour, tmp_path / "ap", request.getfixturevalue("px4_dir") if flavour == "px4" else None)
    try:
        agent, out = aps.start_agent(ap, tmp_path, target=TARGET, tag="climb")
        assert aps.wait_text(out, "taking off", 400, agent), out.read_text()[-3000:]
        time.sleep(1.0)
        assert aps.interrupt(agent) == 0, out.read_text()[-3000:]
        assert "commanding LAND" in out.read_text()
        assert ap.wait_mode(_land_mode(ap), 30), f"{flavour} never reported LAND after SIGINT in the climb"
    finally:
        ap.close()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_flies_to_the_target_takes_over_after_a_restart_and_lands_on_sigint(tmp_path, flavour, request):
    # PX4 SIH's take-off was intermittent on a loaded machine ("take-off did not reach 5.0 m" in
    # about 3 of 12 runs, issue 14's note; not seen again in 16 take-offs of that agent nor in
    # 18 since OFFBOARD finishes the climb, loads 0.5-12): that one start-up failure still gets
    # one fresh autopilot and agent; any other failure, or a second one, fails the test
    for attempt in range(2 if flavour == "px4" else 1):
        ap = _start(flavour, tmp_path / f"ap{attempt}", request.getfixturevalue("px4_dir") if flavour == "px4" else None)
        agent, out = aps.start_agent(ap, tmp_path, target=TARGET, tag=f"first{attempt}")
        if aps.wait_text(out, "flying the formation policy", 400, agent):
            break
        text = out.read_text()
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        ap.close()
        assert attempt == 0 and flavour == "px4" and "take-off did not reach" in text, text[-3000:]
    try:
        log = tmp_path / f"first{attempt}" / f"agent_{ap.uav}.jsonl"
        end, best = time.monotonic() + 240, np.inf
        while time.monotonic() < end and agent.poll() is None:
            steps = _steps(log)
            if steps:
                d = [np.hypot(r["pos_ned_m"][0] - TARGET[0], r["pos_ned_m"][1] - TARGET[1]) for r in steps]
                best = min(d)
                if best < 1.0 and len(steps) - int(np.argmin(d)) > 30:
                    break  # reached, and 3 s more flown there
            time.sleep(1.0)
        steps = _steps(log)
        ground = _ground_z(log)
        # altitude above the take-off point, over every step of the flight (the first one comes
        # after the take-off has settled at the flight altitude)
        alt_err = max(abs(r["pos_ned_m"][2] - (ground - ALT)) for r in steps)
        origin_err = max(abs(r["pos_ned_m"][2] + ALT) for r in steps)
        print(f"{flavour}: closest to target {best:.2f} m, max altitude error {alt_err:.2f} m over {len(steps)} steps "
              f"(take-off point z {ground:+.2f} m; against the local origin {origin_err:.2f} m)")
        assert best < 1.0, f"{flavour}: came no closer than {best:.2f} m to the target"
        # issue 14's 0.3 m, for both. Measured on the autopilot's own estimate (LOCAL_POSITION_NED),
        # which is what the agent flies on: PX4 SIH's estimate itself strays from SIH's true
        # altitude by 0.4-0.9 m on a loaded machine, which no companion can see or correct
        assert alt_err < 0.3, f"{flavour}: altitude error up to {alt_err:.2f} m"
        if flavour == "px4":
            # PX4 leaves OFFBOARD for a failsafe ~1 s after its companion falls silent, so
            # there is nothing to take over after a crash (test_px4_restart_...): SIGINT in flight
            mark = ap.mark()
            assert aps.interrupt(agent) == 0, out.read_text()[-3000:]
            assert "commanding LAND" in out.read_text()
            assert ap.wait_mode(_land_mode(ap), 30, since=mark), "px4 never reported LAND after SIGINT in flight"
            return
        # a crash of the agent (no LAND): ArduPilot stays in GUIDED and holds; a new agent takes it over
        agent.kill()
        agent.wait()
        agent2, out2 = aps.start_agent(ap, tmp_path, target=TARGET, tag="second")
        assert aps.wait_text(out2, "taking over without a take-off", 400, agent2), out2.read_text()[-3000:]
        assert aps.wait_text(out2, "flying the formation policy", 60, agent2), out2.read_text()[-3000:]
        time.sleep(3.0)
        mark = ap.mark()
        assert aps.interrupt(agent2) == 0, out2.read_text()[-3000:]
        text = out2.read_text()
        assert "commanding LAND" in text and "refused to take off" not in text
        assert ap.wait_mode(_land_mode(ap), 30, since=mark), f"{flavour} never reported LAND after SIGINT in flight"
    finally:
        running = [locals().get("agent"), locals().get("agent2")]
        for proc in running:
            if proc is not None and proc.poll() is None:  # a failed assertion must not leave an agent running
                proc.kill()
                proc.wait()
        ap.close()


def test_px4_restart_after_a_crash_leaves_the_failsafe_alone(tmp_path, px4_dir):
    """The agent killed in flight (no LAND): PX4 leaves OFFBOARD for its offboard-loss failsafe.
    A new agent finds it airborne in that mode and refuses to take over, saying why."""
    # real time: the failsafe's return and landing must outlast the new agent's start-up
    ap = aps.start_px4(tmp_path / "ap", px4_dir, speedup=1.0)
    try:
        agent, out = aps.start_agent(ap, tmp_path, target=TARGET, tag="first")
        assert aps.wait_text(out, "flying the formation policy", 400, agent), out.read_text()[-3000:]
        time.sleep(2.0)
        agent.kill()
        agent.wait()
        agent2, out2 = aps.start_agent(ap, tmp_path, target=TARGET, tag="second")
        assert agent2.wait(timeout=300) == 2, out2.read_text()[-3000:]
        text = out2.read_text()
        assert "not taking over" in text and "commanding LAND" not in text and "taking off" not in text
    finally:
        ap.close()
