"""The agent as a companion computer (issue 14): it asks a stock autopilot for what it needs,
waits for the estimator, lands on SIGINT in every phase after arming, takes over a vehicle that
already flies; and three agent defects (the ground guard of the capture pose, the map's time,
one actor pass per step). Real sitl processes over UDP, the real shipped models."""

from __future__ import annotations

import numpy as np
import pytest

from autonomy.flight import Agent, AgentConfig, AutopilotLink, FolderCamera
from tests import autopilots as aps
from tests.mav_client import free_port_block, start_sitl, stop


class _SitlAutopilot(aps.Autopilot):
    """sitl as the autopilot: the agent and an observing GCS share the vehicle's one link."""

    def __init__(self, proc, base: int, flavour: str):
        super().__init__(flavour, proc, f"udpout:127.0.0.1:{base}", f"udpout:127.0.0.1:{base}", sysid=1, uav=0)

    def close(self) -> None:
        self.gcs.close()
        stop(self.proc)


@pytest.fixture(params=["ardupilot", "px4"])
def sitl_ap(request):
    # a stock start-up: streams as the flavour has them, a 3 s estimator start
    p, base = start_sitl(1, "--flavour", request.param, "--speedup", "2", "--estimator-delay", "3")
    ap = _SitlAutopilot(p, base, request.param)
    yield ap
    ap.close()


@pytest.mark.slow
def test_sigint_during_the_climb_lands(sitl_ap, tmp_path):
    agent, out = aps.start_agent(sitl_ap, tmp_path, target=(6.0, 0.0), tag="climb")
    try:
        assert aps.wait_text(out, "taking off", 120, agent), out.read_text()[-2000:]
        assert aps.interrupt(agent) == 0
        assert "commanding LAND" in out.read_text()
        land = aps.ARDU_LAND if sitl_ap.flavour == "ardupilot" else aps.PX4_LAND
        assert sitl_ap.wait_mode(land, 10)
    finally:
        if agent.poll() is None:
            agent.kill()


@pytest.mark.slow
def test_restarted_agent_takes_over_in_guided_or_leaves_it_to_the_pilot(sitl_ap, tmp_path):
    first, out = aps.start_agent(sitl_ap, tmp_path, target=(6.0, 0.0), tag="first")
    try:
        assert aps.wait_text(out, "flying the formation policy", 120, first), out.read_text()[-2000:]
        first.kill()  # a crash: no LAND, the vehicle keeps flying
        first.wait()
        second, out2 = aps.start_agent(sitl_ap, tmp_path, target=(6.0, 0.0), tag="second")
        if sitl_ap.flavour == "px4":
            # PX4 left OFFBOARD (HOLD) on the setpoint loss: the new agent leaves it to the pilot
            assert second.wait(timeout=120) == 2
            text = out2.read_text()
            assert "not taking over" in text and "commanding LAND" not in text
            return
        assert aps.wait_text(out2, "taking over without a take-off", 120, second), out2.read_text()[-2000:]
        assert aps.wait_text(out2, "flying the formation policy", 30, second)
        assert aps.interrupt(second) == 0
        text = out2.read_text()
        assert "refused to take off" not in text and "commanding LAND" in text
        land = aps.ARDU_LAND if sitl_ap.flavour == "ardupilot" else aps.PX4_LAND
        assert sitl_ap.wait_mode(land, 10)
    finally:
        for p in (first,):
            if p.poll() is None:
                p.kill()


def test_agent_asks_for_its_streams_and_says_what_it_waits_for(tmp_path, capsys):
    """A stock ArduPilot whose estimator is not ready within the (short) ready timeout: the
    agent's error names what it waited for; before it, it asked for the streams (SYS_STATUS
    arrived although sitl streams nothing unasked)."""
    p, base = start_sitl(1, "--estimator-delay", "600")
    try:
        cfg = AgentConfig(role="leader", uav_index=0, n_uavs=4, scheme="none",
                          autopilot=f"udpout:127.0.0.1:{base}", ready_timeout_s=4.0)
        code = Agent(cfg).run()
        out = capsys.readouterr().out
        assert code == 2
        assert "not ready within 4 s" in out and "LOCAL_POSITION_NED" in out
        assert "GPS health in SYS_STATUS" in out  # SYS_STATUS came: the agent asked for it
    finally:
        stop(p)


# ---- the three defects ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def agent():
    return Agent(AgentConfig(role="leader", uav_index=0, n_uavs=4, scheme="semantic"))


def _link(pos, vel=(0.0, 0.0, 0.0)) -> AutopilotLink:
    ap = AutopilotLink(f"udpout:127.0.0.1:{free_port_block(1)}", sysid=1)  # a real socket; nobody answers
    ap.pos, ap.vel, ap.yaw = np.array(pos, float), np.array(vel, float), 0.0
    return ap


def test_leader_on_the_ground_does_not_perceive_with_a_fallback_pose(agent, tmp_path):
    """A frame without a pose on a vehicle still on the ground: the fallback pose used to clamp
    the altitude to 0.5 m, so the on-the-ground guard never fired and the map was fed."""
    from PIL import Image
    Image.fromarray(np.full((64, 64, 3), 128, np.uint8)).save(tmp_path / "a.png")
    cam = FolderCamera(str(tmp_path))
    ap = _link((0.0, 0.0, -0.1))
    before = agent.stats.capture_to_map_ms[:]
    agent.leader_step(ap, agent.radio, cam, 1.0)
    assert agent.stats.frames_captured >= 1 and agent.stats.capture_to_map_ms == before
    ap.close()


def test_payload_obstacles_enter_the_map_at_their_capture_time(agent):
    agent.map.predict(0.0) if agent.map.time_s is None else None
    t0 = agent.map.time_s
    assert agent._map_time(t0 + 2.0, t0 + 2.4) == pytest.approx(t0 + 2.0)  # our clock: the capture time
    assert agent._map_time(t0 + 1e6, t0 + 2.4) == pytest.approx(t0 + 2.4)   # another clock: receive time
    assert agent._map_time(t0 - 1.0, t0 + 0.5) == pytest.approx(t0)        # never before the map's time


def test_one_actor_pass_per_control_step(agent):
    calls = []
    parts = agent.policy.actor.parts
    agent.policy.actor.parts = lambda o: calls.append(1) or parts(o)
    try:
        ap = _link((0.0, 0.0, -5.0), (0.2, 0.0, 0.0))
        rec = agent.control(ap, 3.0)
        ap.close()
    finally:
        agent.policy.actor.parts = parts
    assert len(calls) == 1
    assert len(rec["policy_accel"]) == 2


def test_a_control_step_acts_on_the_newest_queued_position():
    """Positions that queued up while the agent was busy: one recv returns with the newest as
    the state (it used to return at the oldest, and every later step lagged further)."""
    import socket

    from pymavlink.dialects.v20 import common as M
    port = free_port_block(1)
    ap = AutopilotLink(f"udpin:127.0.0.1:{port}", sysid=1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        for k in range(5):
            tx.sendto(mav.local_position_ned_encode(100 * k, float(k), 0.0, -5.0, 0.0, 0.0, 0.0).pack(mav),
                      ("127.0.0.1", port))
        import time
        time.sleep(0.2)
        msgs = ap.recv(1.0)
        assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs) == 5
        assert ap.pos[0] == 4.0
    finally:
        tx.close()
        ap.close()


# ---- PX4's EVENT messages (id 410: not in pymavlink 2.4.50's dialects) -------------------------

# one EVENT as PX4 SIH sent it (system 6): "Armed by {1}", sequence 5, info
_PX4_EVENT = bytes.fromhex("fd0e0000bd06019a0100f3ca9001b41500000500000066047f4c")


def _event_frame(mav_seq: int, event_id: int, seq: int, levels: int, args: bytes, sysid: int = 1,
                 time_ms: int = 1234) -> bytes:
    """An EVENT frame built by the MAVLink rules (trailing zeros of the payload trimmed)."""
    import struct

    from pymavlink.generator.mavcrc import x25crc

    from autonomy.flight.autopilot import EVENT_CRC_EXTRA
    payload = (struct.pack("<IIHBBB", event_id, time_ms, seq, 0, 0, levels) + args.ljust(40, b"\0")).rstrip(b"\0")
    head = bytes([0xFD, len(payload), 0, 0, mav_seq, sysid, 1]) + (410).to_bytes(3, "little")
    crc = x25crc(head[1:] + payload)
    crc.accumulate([EVENT_CRC_EXTRA])
    return head + payload + crc.crc.to_bytes(2, "little")


def test_a_px4_event_frame_is_read():
    from autonomy.flight.autopilot import parse_event_frame
    ev = parse_event_frame(_PX4_EVENT)
    assert (ev.sysid, ev.compid, ev.id, ev.time_boot_ms, ev.sequence, ev.level) == (6, 1, 0x0190CAF3, 5556, 5, 6)
    assert ev.arguments[:1] == b"\x04" and len(ev.arguments) == 40
    assert "0x0190caf3" in ev.describe() and "info" in ev.describe()
    assert parse_event_frame(_PX4_EVENT[:-1] + bytes([_PX4_EVENT[-1] ^ 1])) is None  # checksum
    assert _event_frame(0xBD, 0x0190CAF3, 5, 0x66, b"\x04", sysid=6, time_ms=5556) == _PX4_EVENT


def test_an_event_refusal_reaches_the_agents_log():
    """PX4 gives some refusals only as EVENTs: pymavlink hands them over as UNKNOWN_410 with an
    empty header (they were dropped as from another system); now each is kept, and one of level
    warning or worse is reported like a STATUSTEXT warning."""
    import socket
    import time
    port = free_port_block(1)
    ap = AutopilotLink(f"udpin:127.0.0.1:{port}", sysid=1)
    notes = []
    ap.on_notice = lambda text, level: notes.append((text, level))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(_event_frame(0, 0x012F1DC7, 7, 0x33, b"\x00\x40"), ("127.0.0.1", port))  # error level
        tx.sendto(_event_frame(1, 0x01414569, 8, 0x66, b""), ("127.0.0.1", port))          # info: kept, not reported
        tx.sendto(_event_frame(2, 0x012F1DC7, 9, 0x33, b"", sysid=2), ("127.0.0.1", port))  # another system
        time.sleep(0.2)
        ap.recv(0.5)
        assert [e.sequence for e in ap.events] == [7, 8]
        assert len(notes) == 1 and "0x012f1dc7" in notes[0][0] and notes[0][1] == "WARN"
        assert ap.texts[-1].startswith("EVENT id 0x01414569")
    finally:
        tx.close()
        ap.close()


@pytest.mark.slow
def test_policy_steps_at_its_own_period_when_positions_stream_faster(tmp_path):
    """PX4's onboard link streams LOCAL_POSITION_NED at ~30 Hz; the policy was trained at 10 Hz
    (its velocity command integrates accel x 0.1 s), so it must not step on every position."""
    import json
    import time

    from pymavlink.dialects.v20 import common as M

    # real time: the test counts policy steps per simulated second, and an agent sharing the
    # cores with other test workers fell behind at 2x (10 steps in 4 s instead of ~40)
    p, base = start_sitl(1, "--flavour", "px4", "--speedup", "1", "--estimator-delay", "3")
    ap = _SitlAutopilot(p, base, "px4")
    try:
        agent, out = aps.start_agent(ap, tmp_path, target=(12.0, 0.0), tag="fast")
        try:
            assert aps.wait_text(out, "flying the formation policy", 120, agent), out.read_text()[-2000:]
            for _ in range(3):  # then a GCS asks for positions at 30 Hz on the vehicle's one link
                ap.gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 33_333, 0, 0, 0, 0, 0)
                time.sleep(0.2)
            time.sleep(6.0)
            assert aps.interrupt(agent) == 0
        finally:
            if agent.poll() is None:
                agent.kill()
        rows = [json.loads(x) for x in (tmp_path / "fast" / "agent_0.jsonl").read_text().splitlines()]
        t = np.array([r["t_s"] for r in rows if "policy_accel" in r])
        t = t[t > t[-1] - 4.0]  # the last 4 s: positions at 30 Hz
        assert len(t) > 20
        gaps = np.diff(t)
        assert 0.075 <= np.median(gaps) <= 0.13, np.percentile(gaps, [10, 50, 90])
    finally:
        ap.close()
