"""Per-vehicle signing keys (comms.radio.signing, ``swarm-launch --keys per-vehicle``).

The property: a key taken from UAV j signs nothing that another vehicle, or the shim as
another UAV, accepts. Tested for every ordered pair of an N = 4 run on the real processes
(sitl and the shim, started with the keyrings the launcher gives them), and below that on
the pieces: derivation, the keyring file, the verifier's per-sender keys, the shim's
re-signing per receiver.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as M

from autonomy.flight.launcher import process_keys
from comms.radio.client import RadioConfig, RadioLink, RadioProtocol, UavState
from comms.radio.shim_config import ShimConfig
from comms.radio.shim_core import ShimCore
from comms.radio.signing import (LINK_STATION, KeyError_, Keyring, Verifier, derive_key, key_file_for_tests,
                                 load_keyring, new_key, sign_outgoing)
from tests.mav_client import Gcs, start_sitl

N = 4


def test_derived_keys_are_distinct_and_one_way_of_the_master():
    master = new_key()
    keys = {(link, u): derive_key(master, link, u) for link in ("autopilot", "radio") for u in range(64)}
    assert len(set(keys.values())) == len(keys)          # every link of every UAV its own key
    assert master not in keys.values()
    assert derive_key(master, "radio", 3) == derive_key(master, "radio", 3)  # reproducible: a station derives it
    assert derive_key(new_key(), "radio", 3) != keys[("radio", 3)]
    for bad in (lambda: derive_key(master, "camera", 0), lambda: derive_key(master[:16], "radio", 0),
                lambda: derive_key(master, "radio", 255)):
        with pytest.raises(KeyError_):
            bad()


def test_keyring_file_round_trip_and_one_line_errors(tmp_path):
    master = new_key()
    ring = Keyring.per_vehicle(master, [2, 5])
    path = tmp_path / "ring"
    path.write_bytes(ring.to_bytes())
    back = load_keyring(path)
    assert back.keys == ring.keys and back.per_vehicle_keys
    assert back.autopilot(5) == derive_key(master, "autopilot", 5)
    with pytest.raises(KeyError_, match="no radio key for UAV 3"):
        back.radio(3)  # never a fall-back to another UAV's key
    assert "per-vehicle" in repr(back) and master.hex() not in repr(back) + str(back.__dict__.keys())
    # a plain key file is still one key for every link
    run = load_keyring(key_file_for_tests(tmp_path / "run", master))
    assert run.autopilot(0) == run.radio(7) == master and not run.per_vehicle_keys
    for text, match in (("# semanticbc-swarm keyring\nautopilot 1\n", "line 2"),
                        ("# semanticbc-swarm keyring\ncamera 1 " + "ab" * 32 + "\n", "line 2"),
                        ("# semanticbc-swarm keyring\nradio 1 " + "ab" * 32 + "\nradio 1 " + "cd" * 32, "twice"),
                        ("# semanticbc-swarm keyring\n", "no key"),
                        ("# semanticbc-swarm keyring\nradio 1 " + "00" * 32, "all-zero")):
        (tmp_path / "bad").write_text(text)
        with pytest.raises(KeyError_, match=match):
            load_keyring(tmp_path / "bad")


def test_derive_command_writes_an_owner_only_key_a_station_can_use(tmp_path):
    master = new_key()
    mk = key_file_for_tests(tmp_path / "fleet.key", master)
    out = tmp_path / "uav3.key"
    r = subprocess.run([sys.executable, "-m", "comms.radio.signing", "derive", str(mk), "--uav", "3", "-o", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o600
    assert bytes.fromhex(out.read_text().strip()) == derive_key(master, "autopilot", 3)
    again = subprocess.run([sys.executable, "-m", "comms.radio.signing", "derive", str(mk), "--uav", "3", "-o", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "cannot create" in again.stderr  # never overwrites a key file


def _signed_state(key: bytes, sysid: int, t_s: float = 1.0) -> bytes:
    proto = RadioProtocol(sysid, RadioConfig(n_uavs=N), signing_key=key)
    return proto.encode_state(UavState(t_s, (1.0 * sysid, 2.0, -3.0), (0.1, 0.0, 0.0)))


def test_verifier_with_sender_keys_takes_each_sender_only_under_its_own_key():
    master = new_key()
    keys = {u + 1: derive_key(master, "radio", u) for u in range(N)}
    for i in range(N):
        for j in range(N):
            v = Verifier(None, sender_keys=keys)
            frame = _signed_state(keys[j + 1], sysid=i + 1)
            assert (v.check_frame(frame, 32, i + 1, 191) is None) == (i == j), (i, j)
    v = Verifier(None, sender_keys=keys)
    assert v.check_frame(_signed_state(keys[1], sysid=9), 32, 9, 191) == "unknown_sender"


def test_shim_core_refuses_every_cross_signed_sender_and_resigns_per_receiver():
    """ShimCore with the shim's per-vehicle keyring: UAV i's state signed with UAV j's radio or
    autopilot key never goes on air; signed with its own, each receiver k gets it signed with
    k's key (k's radio accepts it, no other key does)."""
    master = new_key()
    shim_keys = process_keys(master, "per-vehicle", N)("shim")
    core = ShimCore(ShimConfig(n_uavs=N), signing_key=shim_keys)
    addr = {u: ("127.0.0.1", 40000 + u) for u in range(N)}
    radio = {u: derive_key(master, "radio", u) for u in range(N)}
    now = 0.0
    for u in range(N):  # everyone registers with its own key
        core.ingest(_signed_state(radio[u], u + 1, now), addr[u], now)
    core.poll_due(now + 1.0)
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            for forged_key in (radio[j], derive_key(master, "autopilot", j)):
                now += 0.5
                before = core.stats()["signing_counters"].get("bad_signature", 0)
                core.ingest(_signed_state(forged_key, i + 1, now), ("127.0.0.1", 50000 + j), now)
                core.ingest(_signed_state(forged_key, i + 1, now), addr[j], now)  # from j's own address too
                assert core.stats()["signing_counters"]["bad_signature"] == before + 2
                assert core.poll_due(now + 1.0) == [], (i, j)  # nothing reaches the air
    now += 1.0
    own = {u: RadioProtocol(u + 1, RadioConfig(n_uavs=N), signing_key=radio[u]) for u in range(N)}
    for u in range(N):  # the receivers speak again (the shim forgets endpoints silent for long)
        if u != 1:
            core.ingest(own[u].encode_heartbeat(), addr[u], now)
    core.poll_due(now + 0.5)
    core.ingest(own[1].encode_state(UavState(now, (2.0, 2.0, -3.0), (0.1, 0.0, 0.0))), addr[1], now)
    out = dict(core.poll_due(now + 1.0))
    assert set(out) == {addr[u] for u in range(N) if u != 1}
    for u in range(N):
        if u == 1:
            continue
        for k in range(N):
            rx = RadioProtocol(k + 1, RadioConfig(n_uavs=N), signing_key=radio[k])
            events = rx.receive(out[addr[u]], now)
            assert (len(events) == 1) == (k == u), (u, k, rx.stats.refused)


def _param_index_replies(g: Gcs, duration_s: float) -> set[int]:
    return {m.param_index for m in g.pump(duration_s) if m.get_type() == "PARAM_VALUE"}


@pytest.mark.timeout(240)
def test_every_pair_in_an_n4_run_refuses_the_other_uavs_keys(tmp_path):
    """The real sitl and shim of an N = 4 run, with the launcher's keyrings: for every ordered
    pair (i, j), i != j, a frame for vehicle i signed with UAV j's autopilot key (or radio key) is
    refused by vehicle i, and a radio frame as UAV i signed with UAV j's radio (or autopilot) key
    is refused by the shim; each UAV's own keys work."""
    master = new_key()
    keys = process_keys(master, "per-vehicle", N)
    (tmp_path / "sitl.ring").write_bytes(keys("sitl").to_bytes())
    (tmp_path / "shim.ring").write_bytes(keys("shim").to_bytes())
    sitl, base = start_sitl(N, "--signing-key", str(tmp_path / "sitl.ring"), "--summary", str(tmp_path / "sitl.json"))
    shim = subprocess.Popen([sys.executable, "-m", "comms.radio.shim", "--port", "0", "--n-uavs", str(N),
                             "--signing-key", str(tmp_path / "shim.ring"), "--stats-jsonl", str(tmp_path / "shim.jsonl")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = shim.stdout.readline()
        while "listening on" not in line:
            assert line, "the shim did not start"
            line = shim.stdout.readline()
        shim_port = int(line.strip().rsplit(":", 1)[-1])
        auto = {u: derive_key(master, "autopilot", u) for u in range(N)}
        radio = {u: derive_key(master, "radio", u) for u in range(N)}
        # vehicles: station frames signed with every UAV's key, PARAM_REQUEST_READ index j for key j
        for i in range(N):
            genuine = Gcs(base + i, target=i + 1, key=auto[i])
            assert genuine.connect() is not None
            for j in range(N):
                for key in ((auto[j], radio[j]) if j != i else (auto[i],)):
                    g = Gcs(base + i, target=i + 1, key=key)
                    g.heartbeats = False
                    g.send(g.mav.param_request_read_encode(i + 1, 1, b"", j))
                    g.close()
            assert _param_index_replies(genuine, 1.0) == {i}, f"vehicle {i} answered a frame signed with another UAV's key"
            genuine.close()
        # the shim: a receiver per UAV with its own radio key; each sender speaks as UAV i
        listeners = {k: RadioLink("127.0.0.1", shim_port, sysid=k + 1, config=RadioConfig(n_uavs=N, state_rate_hz=0),
                                  signing_key=radio[k]) for k in range(N)}
        for k, link in listeners.items():  # register (a heartbeat signed with its own key)
            link.poll(own_state=None)
        time.sleep(0.3)
        for i in range(N):
            for j in range(N):
                if i == j:
                    continue
                for key in (radio[j], auto[j]):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    s.sendto(_signed_state(key, i + 1, time.time()), ("127.0.0.1", shim_port))
                    s.close()
        heard = {k: [] for k in range(N)}
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            for k, link in listeners.items():
                heard[k] += [ev for ev in link.poll(0.01) if hasattr(ev, "state")]
        assert all(not h for h in heard.values()), {k: [e.sysid for e in h] for k, h in heard.items()}
        listeners[2].send_state(UavState(5.0, (1.0, 1.0, -3.0), (0.0, 0.0, 0.0)))  # UAV 2 genuinely
        end = time.monotonic() + 1.5
        while time.monotonic() < end and not all(heard[k] for k in (0, 1, 3)):
            for k, link in listeners.items():
                heard[k] += [ev for ev in link.poll(0.01) if hasattr(ev, "state")]
        assert {k for k in (0, 1, 3) if [e.sysid for e in heard[k]] == [3]} == {0, 1, 3}
        for link in listeners.values():
            link.close()
    finally:
        for p in (sitl, shim):
            p.send_signal(2)
        for p in (sitl, shim):
            p.wait(timeout=30)
    summary = json.loads((tmp_path / "sitl.json").read_text())
    for v in summary["vehicles"]:
        assert v["refused"].get("bad_signature", 0) >= 2 * (N - 1), v["refused"]
    shim_last = json.loads((tmp_path / "shim.jsonl").read_text().splitlines()[-1])
    assert shim_last["per_vehicle_keys"]
    assert shim_last["signing_counters"].get("bad_signature", 0) >= 2 * N * (N - 1)  # every forgery counted
