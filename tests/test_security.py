"""Trust on every link: MAVLink 2 signing, ArduPilot GCS system-id enforcement, per-datagram
parsing, bounded peers, the shim's rules and the receivers' field checks. Real UDP sockets on
127.0.0.1 and real processes wherever a server is involved."""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from comms.radio.datagram import new_parser, parse_datagram
from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.client import NeighbourState, RadioConfig, RadioProtocol, UavState
from comms.radio.reassembly import ReceivedPayload
from comms.radio.shim_config import load_config
from comms.radio.shim_core import ShimCore
from comms.radio.signing import (LINK_STATION, KeyError_, Verifier, key_file_for_tests, load_key, mavlink_timestamp,
                           new_key, sign_outgoing)
from tests.mav_client import Gcs, free_port_block, start_sitl, stop

VEL_ONLY = 0x0DC7


def signed_mav(key, sysid=255, compid=190, link=LINK_STATION):
    return sign_outgoing(M.MAVLink(None, srcSystem=sysid, srcComponent=compid), key, link)


def parse_one(frame):
    msgs, bad, _ = parse_datagram(new_parser(), frame)
    assert not bad and len(msgs) == 1
    return msgs[0]


def heartbeat(mav):
    return mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)


# ---- signing, pure ---------------------------------------------------------------------------

def test_verifier_accepts_fresh_signed_frames_and_refuses_unsigned_forged_replayed_stale():
    key = new_key()
    v = Verifier(key)
    mav = signed_mav(key)
    f1, f2 = heartbeat(mav), heartbeat(mav)
    assert v.check(parse_one(f1)) is None and v.check(parse_one(f2)) is None
    assert v.check(parse_one(f1)) == "replayed"          # a replay of an accepted frame
    unsigned = M.MAVLink(None, srcSystem=255, srcComponent=190)
    assert v.check(parse_one(heartbeat(unsigned))) == "unsigned"
    assert v.check(parse_one(heartbeat(signed_mav(new_key())))) == "bad_signature"  # another key
    old = signed_mav(key, sysid=7)
    old.signing.timestamp = mavlink_timestamp() - 2 * 60 * 100_000  # a new stream two minutes behind
    assert v.check(parse_one(heartbeat(old))) == "stale"
    assert v.refused == {"replayed": 1, "unsigned": 1, "bad_signature": 1, "stale": 1}
    assert Verifier(key, accept_unsigned=frozenset({M.MAVLINK_MSG_ID_HEARTBEAT})).check(
        parse_one(heartbeat(unsigned))) is None


def test_a_forged_frame_cannot_silence_the_genuine_stream():
    """pymavlink's own check stores a new stream's timestamp before it checks the signature:
    one forged frame with timestamp 2^48-1 would refuse the genuine stream for good. Ours
    checks the signature first, so the forgery changes nothing."""
    key = new_key()
    genuine = signed_mav(key)
    forged = bytearray(heartbeat(signed_mav(new_key())))
    forged[-12:-6] = b"\xff" * 6  # the genuine stream's (sysid, compid, link id), timestamp at the top
    msg = parse_one(bytes(forged))
    ours = Verifier(key)
    assert ours.check(msg) == "bad_signature"
    assert ours.check(parse_one(heartbeat(genuine))) is None
    theirs = M.MAVLink(None)
    theirs.signing.secret_key = key
    assert not theirs.check_signature(bytearray(forged), 255, 190)
    assert not theirs.check_signature(bytearray(heartbeat(genuine)), 255, 190)  # pymavlink: silenced


def test_load_key_formats_and_one_line_errors(tmp_path):
    key = new_key()
    assert load_key(key_file_for_tests(tmp_path / "k.hex", key)) == key
    (tmp_path / "k.bin").write_bytes(key)
    assert load_key(tmp_path / "k.bin") == key
    for name, data in (("short", b"abc"), ("zeros", b"00" * 32)):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(KeyError_):
            load_key(tmp_path / name)
    with pytest.raises(KeyError_, match="cannot read"):
        load_key(tmp_path / "missing")


# ---- sitl: signing -----------------------------------------------------------------------------

def armed(g):
    """The arm state in the first heartbeat the vehicle sends from now on."""
    g.drain()
    hb = g.wait("HEARTBEAT", fresh=True, timeout_s=3.0)
    return bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def test_signed_vehicle_obeys_only_fresh_signed_frames_and_counts_the_rest(tmp_path):
    key = new_key()
    p, base = start_sitl(1, "--signing-key", str(key_file_for_tests(tmp_path / "key", key)),
                         "--summary", str(tmp_path / "summary.json"))
    try:
        attacker = Gcs(base)              # no key: sysid 255 like the station
        forger = Gcs(base, key=new_key())  # signs with the wrong key
        # a forgery that names the station's stream with the highest timestamp, before it speaks
        f = bytearray(heartbeat(signed_mav(new_key())))
        f[-12:-6] = b"\xff" * 6
        attacker.send_raw(bytes(f))
        g = Gcs(base, key=key)
        assert g.connect() is not None
        assert g.verifier.accepted > 0 and not g.verifier.refused  # the vehicle signs what it sends
        for bad in (attacker, forger):
            assert bad.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, retries=1) is None
        assert attacker.pump(0.3) == []  # the unsigned sender is not even a peer: no telemetry
        assert not armed(g)
        # the genuine station arms, then disarms; a replay of its ARM frame changes nothing
        arm = g.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(g.mav)
        g.send_raw(arm)
        assert g.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM).result == 0
        assert armed(g)
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0
        assert not armed(g)
        attacker.send_raw(arm)
        g.send_raw(arm)
        assert g.wait("COMMAND_ACK", timeout_s=0.6, fresh=True) is None
        assert not armed(g)
        # the genuine stream still works after all that
        assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
        for c in (g, attacker, forger):
            c.close()
    finally:
        assert stop(p) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["signing"] is True and s["vehicles"][0]["armed"] is False
    assert s["refused"]["unsigned"] >= 2 and s["refused"]["bad_signature"] >= 3 and s["refused"]["replayed"] >= 2


# ---- sitl: authorisation without signing --------------------------------------------------------

def test_ardupilot_sysid_enforce_obeys_only_the_gcs_and_its_own_companions():
    p, base = start_sitl(1, "--sysid-enforce")
    try:
        stranger, gcs, companion = Gcs(base, sysid=42), Gcs(base, sysid=255), Gcs(base, sysid=1, compid=191)
        assert gcs.connect() is not None
        assert stranger.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, retries=1) is None
        stranger.send(stranger.mav.param_set_encode(1, 1, b"WPNAV_SPEED", 2000.0, M.MAV_PARAM_TYPE_REAL32))
        stranger.send(stranger.mav.param_set_encode(1, 1, b"SYSID_ENFORCE", 0.0, M.MAV_PARAM_TYPE_REAL32))
        assert not armed(gcs)
        gcs.send(gcs.mav.param_request_read_encode(1, 1, b"WPNAV_SPEED", -1))
        assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED").param_value == pytest.approx(100.0)
        gcs.send(gcs.mav.param_request_read_encode(1, 1, b"SYSID_ENFORCE", -1))
        assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "SYSID_ENFORCE").param_value == 1.0
        assert companion.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == 0   # own system id: a companion
        assert companion.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        assert armed(gcs)
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0    # the GCS takes over
        assert not armed(gcs)
        for c in (stranger, gcs, companion):
            c.close()
    finally:
        assert stop(p) == 0


def test_acks_go_only_to_the_link_the_command_came_from_and_non_finite_used_params_are_denied():
    p, base = start_sitl(1)
    try:
        a, b = Gcs(base), Gcs(base)
        assert a.connect() is not None and b.connect() is not None
        # NaN where the command reads a number with no NaN meaning (arm/disarm), and inf in a
        # used parameter (the force value), are refused; sitl.command_params has the rules
        ack = a.command(M.MAV_CMD_COMPONENT_ARM_DISARM, float("nan"), 0)
        assert ack is not None and ack.result == M.MAV_RESULT_DENIED
        assert a.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, float("inf")).result == M.MAV_RESULT_DENIED
        assert a.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
        got = b.pump(0.5)
        assert not [m for m in got if m.get_type() == "COMMAND_ACK"]
        assert [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]  # b still gets the telemetry
        a.close()
        b.close()
    finally:
        assert stop(p) == 0


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_a_forced_disarm_in_flight_does_not_brick_the_vehicle(flavour):
    p, base = start_sitl(1, "--flavour", flavour, "--speedup", "4")
    try:
        g = Gcs(base)
        g.connect()
        assert g.take_off(flavour, 2.0) is not None
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == 0
        assert g.wait("LOCAL_POSITION_NED", lambda m: m.z > -0.05, timeout_s=10) is not None
        assert g.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND,
                      timeout_s=5) is not None
        assert g.take_off(flavour, 2.0) is not None  # armed and flying again
        g.close()
    finally:
        assert stop(p) == 0


# ---- sitl: frames per datagram, bounded peers ----------------------------------------------------

def test_a_command_split_across_datagrams_is_not_assembled():
    p, base = start_sitl(1)
    try:
        g = Gcs(base)
        g.connect()
        frame = g.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(g.mav)
        for cut in (1, 10, len(frame) // 2, len(frame) - 1):
            g.send_raw(frame[:cut])
            g.send_raw(frame[cut:])
        assert g.wait("COMMAND_ACK", timeout_s=0.8) is None
        assert not armed(g)
        g.send_raw(frame)  # whole, it works
        assert g.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM).result == 0
        g.close()
    finally:
        assert stop(p) == 0


def test_garbage_and_newcomers_from_many_ports_never_evict_the_station():
    p, base = start_sitl(1)
    try:
        g = Gcs(base)
        g.connect()
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(48)]
        hb = Gcs(base, sysid=77).mav  # valid frames from other systems, one per port
        for k, s in enumerate(socks):
            s.sendto(os.urandom(60), ("127.0.0.1", base))
            if k >= 16:  # 32 valid newcomers: more than the peer table holds
                s.sendto(heartbeat(hb), ("127.0.0.1", base))
        got = g.pump(2.0)
        lp = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
        assert len(lp) >= 10  # 10/s at speed-up 1: the station kept its link (>= 5/s over 2 s)
        garbage_only = socks[:16]
        for s in garbage_only:  # ports that sent only garbage are no peers: no telemetry
            s.settimeout(0.05)
            with pytest.raises(socket.timeout):
                s.recvfrom(65535)
        for s in socks:
            s.close()
        g.close()
    finally:
        assert stop(p) == 0


# ---- the shim's rules (pure core, fake clock) ---------------------------------------------------

class Air:
    def __init__(self, n_uavs=4, key=None, **overrides):
        self.core = ShimCore(load_config(None, {"n_uavs": n_uavs, "latency.latency_s": 0, "latency.jitter_s": 0,
                                                **overrides}), signing_key=key)
        self.key = key
        self.t = 0.0

    def proto(self, sysid, **kw):
        return RadioProtocol(sysid, RadioConfig(n_uavs=4, **kw), signing_key=self.key)

    def send(self, frames, addr):
        for f in frames:
            self.core.ingest(f, addr, self.t)

    def deliver(self, protos_by_addr):
        events = {a: [] for a in protos_by_addr}
        for addr, dg in self.core.poll_due(self.t):
            if addr in protos_by_addr:
                events[addr] += protos_by_addr[addr].receive(dg, self.t)
        return events


def addr(port):
    return ("127.0.0.1", port)


def test_shim_binds_one_sysid_per_address_and_refuses_payloads_from_followers_and_unknown_ids():
    air = Air()
    leader, f2, f3 = air.proto(1), air.proto(2), air.proto(3)
    for p, port in ((leader, 1), (f2, 2), (f3, 3)):
        air.send([p.encode_heartbeat()], addr(port))
    # address 2 now tries to speak as system 3, another address claims 2, and 9 is not in the run
    air.send([air.proto(3).encode_state(UavState(0.1, (0, 0, -5), (0, 0, 0)))], addr(2))
    air.send([air.proto(2).encode_heartbeat()], addr(22))
    air.send([RadioProtocol(9).encode_heartbeat()], addr(9))
    # a follower's payload must not go on air
    pl = Payload.from_values(np.zeros(64), image_id=1, capture_time_us=0, pose=LeaderPose(0, 0, -5, 0),
                             footprint=Footprint(((1, -1), (1, 1), (-1, 1), (-1, -1))), bits_per_symbol=8, scale=2.0)
    air.send(f2.encode_payload(pl), addr(2))
    air.t = 1.0
    ev = air.deliver({addr(1): leader, addr(3): f3})
    assert not any(isinstance(e, ReceivedPayload) for e in ev[addr(3)])
    s = air.core.stats()
    ep2 = next(e for e in s["endpoints"] if e["addr"].endswith(":2"))
    assert ep2["sysid"] == 2 and ep2["dropped"]["sysid_changed"] == 1 and ep2["dropped"]["not_leader"] >= 1
    assert s["garbage_reasons"]["sysid_taken"] == 1 and s["garbage_reasons"]["unknown_sysid"] == 1
    assert len(s["endpoints"]) == 3
    air.send(leader.encode_payload(pl), addr(1))  # the leader's does
    air.t = 2.0
    assert any(isinstance(e, ReceivedPayload) for e in air.deliver({addr(3): f3})[addr(3)])


def test_one_forged_timestamp_cannot_stop_the_sim_clock():
    air = Air()
    protos = {addr(k): air.proto(k) for k in (1, 2, 3)}
    for k in (1, 2, 3):
        air.send([protos[addr(k)].encode_state(UavState(1.0, (k, 0, -5), (0, 0, 0)))], addr(k))
    air.send([protos[addr(2)].encode_state(UavState(0xFFFFFFFF / 1000.0, (2, 0, -5), (0, 0, 0)))], addr(2))
    assert air.core.sim_time_s == pytest.approx(1.0)  # one sender alone does not move the median
    for k in (1, 3):
        air.send([protos[addr(k)].encode_state(UavState(1.1, (k, 0, -5), (0, 0, 0)))], addr(k))
    assert air.core.sim_time_s == pytest.approx(1.1)  # genuine time still moves it


def test_non_finite_states_never_go_on_air():
    air = Air()
    a, b = air.proto(1), air.proto(2)
    air.send([a.encode_heartbeat()], addr(1))
    air.send([b.encode_heartbeat()], addr(2))
    air.send([a.encode_state(UavState(0.5, (math.nan, 0, -5), (0, 0, 0)))], addr(1))
    air.send([a.encode_state(UavState(0.5, (1e9, 0, -5), (0, 0, 0)))], addr(1))
    air.t = 0.1
    ev = air.deliver({addr(2): b})
    assert not any(isinstance(e, NeighbourState) for e in ev[addr(2)])
    assert next(e for e in air.core.stats()["endpoints"] if e["sysid"] == 1)["dropped"]["bad_state"] == 2


def test_endpoint_cap_and_300_would_be_endpoints():
    air = Air(n_uavs=0, max_endpoints=32)
    for port in range(300):
        air.send([RadioProtocol(1 + port % 250).encode_heartbeat()], addr(30000 + port))
    s = air.core.stats()
    assert len(s["endpoints"]) == 32 and s["garbage_reasons"]["endpoints_full"] > 0


def test_a_flooder_cannot_take_the_others_share_of_the_air():
    air = Air()
    leader, f2, f3 = air.proto(1), air.proto(2), air.proto(3)
    for p, port in ((leader, 1), (f2, 2), (f3, 3)):
        air.send([p.encode_heartbeat()], addr(port))
    got = 0
    for step in range(100):  # 10 s at 10 Hz: f3 floods 60 states per step (~2.4 kB, 3x the air)
        air.t = step * 0.1
        air.send([f3.encode_state(UavState(air.t, (3, 0, -5), (0, 0, 0))) for _ in range(60)], addr(3))
        air.send([f2.encode_state(UavState(air.t, (2, 0, -5), (0, 0, 0)))], addr(2))
        if step % 10 == 0:
            air.send([leader.encode_heartbeat()], addr(1))  # the receiver stays registered
        ev = air.deliver({addr(1): leader})
        got += sum(isinstance(e, NeighbourState) and e.sysid == 2 for e in ev[addr(1)])
    air.t += 1.0
    got += sum(isinstance(e, NeighbourState) and e.sysid == 2 for e in air.deliver({addr(1): leader})[addr(1)])
    assert got >= 99  # f2's states all made it (the last may be in flight)
    assert next(e for e in air.core.stats()["endpoints"] if e["sysid"] == 3)["dropped"]["air_share"] > 1000


def test_signed_shim_and_radios_refuse_unsigned_and_carry_signed_payloads_through_the_channel():
    key = new_key()
    air = Air(key=key, **{"snr.snr_db": 20.0})
    leader, f2 = air.proto(1), air.proto(2)
    air.send([leader.encode_heartbeat()], addr(1))
    air.send([f2.encode_heartbeat()], addr(2))
    intruder = RadioProtocol(3, RadioConfig(n_uavs=4))  # no key
    air.send([intruder.encode_heartbeat(), intruder.encode_state(UavState(0.1, (0, 0, -5), (0, 0, 0)))], addr(3))
    pl = Payload.from_values(np.random.default_rng(0).standard_normal(256) * 0.7, image_id=4, capture_time_us=0,
                             pose=LeaderPose(0, 0, -5, 0), footprint=Footprint(((1, -1), (1, 1), (-1, 1), (-1, -1))),
                             bits_per_symbol=8, scale=3.0)
    air.send(leader.encode_payload(pl) + [leader.encode_state(UavState(0.2, (1, 0, -5), (0, 0, 0)))], addr(1))
    air.t = 1.0
    ev = air.deliver({addr(2): f2})[addr(2)]
    ev += f2.poll_timeouts(5.0)
    assert [e.header.image_id for e in ev if isinstance(e, ReceivedPayload) and e.complete] == [4]
    assert [e.sysid for e in ev if isinstance(e, NeighbourState)] == [1]
    s = air.core.stats()
    assert len(s["endpoints"]) == 2 and s["garbage_reasons"]["unsigned"] == 2
    assert not f2.stats.refused  # everything the shim sent (forwarded or re-framed) verified


def test_radio_drops_non_finite_states_follower_payloads_and_unknown_uavs():
    rx = RadioProtocol(2, RadioConfig(n_uavs=4))
    frames = [RadioProtocol(1).encode_state(UavState(0.1, (math.inf, 0, -5), (0, 0, 0))),
              RadioProtocol(7).encode_state(UavState(0.1, (0, 0, -5), (0, 0, 0))),
              RadioProtocol(3).encode_state(UavState(0.1, (0, 0, -5), (math.nan, 0, 0)))]
    pl = Payload.from_values(np.zeros(64), image_id=1, capture_time_us=0, pose=LeaderPose(0, 0, -5, 0),
                             footprint=Footprint(((1, -1), (1, 1), (-1, 1), (-1, -1))), bits_per_symbol=8, scale=2.0)
    frames += RadioProtocol(3).encode_payload(pl)
    ev = rx.receive(b"".join(frames), 0.0) + rx.poll_timeouts(10.0)
    assert ev == []
    assert rx.stats.refused["bad_state"] == 2 and rx.stats.refused["unknown_sysid"] == 1
    assert rx.stats.refused["not_leader"] >= 1


# ---- the CLI defects: one line, exit 2 ---------------------------------------------------------

def _run(*cmd, cwd=None):
    return subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=120, cwd=cwd)


def _flat(text: str) -> str:
    """stderr as one line of words: tyro boxes its errors (box characters, wrapped at 80 columns)."""
    return " ".join(text.replace("\u2502", " ").split())


@pytest.mark.parametrize("cmd, reason", [
    (("sitl", "--telemetry-hz", "0"), "telemetry_hz must be > 0"),
    (("sitl", "--telemetry-hz", "-5"), "telemetry_hz must be > 0"),
    (("sitl", "--telemetry-hz", "nan"), "telemetry_hz must be a finite number"),
    (("sitl", "--signing-key", "/nonexistent/key"), "cannot read signing key /nonexistent/key"),
    (("sitl", "--flavour", "px4", "--sysid-enforce"), "enforcement is an ArduPilot option"),
    (("sitl", "--flavour", "inav"), "inav"),
    (("sitl", "--vehicels", "3"), "--vehicles"),  # a typo: the flag it meant is suggested
    (("comms.radio.shim", "--port", "70000"), "70000"),
    (("comms.radio.shim", "--signing-key", "/nonexistent/key"), "cannot read signing key"),
    (("autonomy.flight.agent", "--radio", "localhost"), "--radio wants HOST:PORT"),
    (("autonomy.flight.agent", "--radio", "h:x"), "--radio wants HOST:PORT"),
    (("autonomy.flight.agent", "--target", "18"), "--target wants NORTH,EAST"),
    (("autonomy.flight.agent", "--geofence=-1,1,2"), "--geofence wants n_min,n_max,e_min,e_max"),
    (("autonomy.flight.agent", "--signing-key", "/nonexistent/key"), "cannot read signing key"),
    (("autonomy.flight.agent", "--role", "leader", "--uav", "2"), "the leader is uav_index 0"),
    (("autonomy.flight.launcher", "-n", "2"), "n_uavs must be in 4..16"),
    (("autonomy.flight.launcher", "--signing-key", "/nonexistent/key"), "cannot read signing key"),
    (("autonomy.flight.launcher", "--kill", "agent9@3"), "expected NAME@SECONDS"),
    (("autonomy.policy.mappo", "--stages", "ca"), "--stages must be an ordered subset"),
])
def test_bad_cli_input_exits_2_with_the_reason_and_no_traceback(cmd, reason):
    r = _run(*cmd)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and reason in _flat(r.stderr), r.stderr


def test_shim_on_an_occupied_port_is_one_line_and_exit_2():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        r = _run("comms.radio.shim", "--port", str(s.getsockname()[1]))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "cannot bind" in r.stderr


def test_agent_checks_the_swarm_size_against_the_policy_and_finds_models_from_any_directory(tmp_path):
    port = free_port_block(1)
    r = _run("autonomy.flight.agent", "--n-uavs", "2", "--uav", "1", "--autopilot", f"udpout:127.0.0.1:{port}",
             "--heartbeat-timeout", "1", cwd=tmp_path)
    assert r.returncode == 2 and "4..16" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_frames_signed_at_the_socket_verify_in_sending_order():
    """The simulator packs a command's output before its ACK but sends the ACK first: frames
    are signed when sent, so the receiver sees rising timestamps (signed at packing, the
    later-sent frame was refused as a replay)."""
    from comms.radio.signing import FrameSigner

    key = new_key()
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    packed = [heartbeat(mav), mav.command_ack_encode(400, 0, 0, 0, 255, 190).pack(mav)]
    signer, v = FrameSigner(key, 1), Verifier(key)
    for frame in reversed(packed):  # sent in the other order
        msg = parse_one(signer.sign(frame))
        assert v.check(msg) is None
    assert v.accepted == 2


def test_the_launcher_hands_each_child_the_key_through_a_pipe_never_argv_or_log(tmp_path):
    import hashlib

    from autonomy.flight.children import Children as _Children

    key = new_key()
    kids = _Children(tmp_path)
    child = ("import hashlib, os, sys; from comms.radio.signing import load_key; "
             "print(hashlib.sha256(load_key(sys.argv[-1])).hexdigest(), sys.argv[1:], 'SIGNING' in str(os.environ))")
    kids.start("child", [sys.executable, "-c", child], key=key)
    assert kids.procs["child"].wait(timeout=60) == 0
    log = (tmp_path / "child.log").read_text()
    assert hashlib.sha256(key).hexdigest() in log          # the child got the key
    assert key.hex() not in log and "/dev/fd/" in log      # by an inherited pipe, not in argv
    assert kids.procs["child"].args[-1].startswith("/dev/fd/") and key.hex() not in " ".join(kids.procs["child"].args)
