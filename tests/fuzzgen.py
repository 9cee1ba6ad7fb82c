"""Fuzzing harness shared by ``tests/test_fuzz.py`` (100 k datagrams per server) and
``bench/fuzz.py`` (>= 1 M): mutated datagrams at a real ``sitl`` or ``comms-shim`` process
from many source ports while a genuine, signed client flies through it.

Datagram kinds: random bytes; truncated, bit-flipped and replayed copies of the genuine
client's own frames; valid frames split across two datagrams; CRC-valid MAVLink 2 and
MAVLink 1 frames with extreme fields (NaN, inf, 1e38, force-disarm codes, every mode),
unsigned or signed with a wrong key; and 0xFD followed by noise.
"""

from __future__ import annotations

import json
import math
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v10 import common as M1
from pymavlink.dialects.v20 import common as M

from comms.radio.payload import Footprint, LeaderPose, Payload
from comms.radio.client import NeighbourState, RadioConfig, RadioLink, UavState
from comms.radio.reassembly import ReceivedPayload
from comms.radio.signing import key_file_for_tests, new_key, sign_outgoing
from tests.mav_client import Gcs, start_sitl, stop

EXTREMES = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, -1.0, 21196.0, 4.0, 6.0, 9.0, 17.0, 65535.0)
COMMANDS = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND, M.MAV_CMD_DO_SET_MODE,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE)
PARAMS = (b"WPNAV_SPEED", b"FS_GCS_TIMEOUT", b"GUID_TIMEOUT", b"SYSID_ENFORCE", b"SYSID_MYGCS", b"MPC_XY_VEL_MAX",
          b"COM_OF_LOSS_T", b"TKOFF_ALT")


class Mutator:
    """Mutated datagrams for a target system, from templates (the genuine client's frames)."""

    def __init__(self, seed: int, target_sysid: int, templates: list[bytes]) -> None:
        self.rnd = random.Random(seed)
        self.target = target_sysid
        self.templates = templates
        self.packers = []
        for sysid in (target_sysid, 255, 42, 1, 2, 3):
            for signed in (False, True):
                mav = M.MAVLink(None, srcSystem=sysid, srcComponent=self.rnd.choice((1, 190, 191)))
                if signed:
                    sign_outgoing(mav, new_key(), self.rnd.randrange(256))  # a key nobody else has
                self.packers.append(mav)
        self.v1 = M1.MAVLink(None, srcSystem=255, srcComponent=190)
        self.counts: dict[str, int] = {}

    def _x(self) -> float:
        r = self.rnd
        return r.choice(EXTREMES) if r.random() < 0.7 else r.uniform(-1e6, 1e6)

    def _valid_message(self, dialect=M):
        r, t, x = self.rnd, self.target, self._x
        k = r.randrange(6)
        if k == 0:
            return dialect.MAVLink_command_long_message(t, 1, r.choice(COMMANDS), 0, *(x() for _ in range(7)))
        if k == 1:
            return dialect.MAVLink_set_position_target_local_ned_message(
                0, t, 1, r.choice((1, 7, 8, 9)), r.choice((0x0DC7, 0x0C3F, 0x0DF8, 0, 0xFFFF)), *(x() for _ in range(11)))
        if k == 2:
            return dialect.MAVLink_param_set_message(t, 1, r.choice(PARAMS), x(), 9)
        if k == 3:
            return dialect.MAVLink_set_mode_message(t, r.randrange(256), r.choice((0, 4, 5, 6, 9, 17, 6 << 16)))
        if k == 4:
            return dialect.MAVLink_local_position_ned_message(r.randrange(1 << 32), *(x() for _ in range(6)))
        return dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)

    def _pack(self, msg, mav) -> bytes:
        try:
            return msg.pack(mav)
        except Exception:  # a field that does not fit its wire type (e.g. inf in an int)
            return b"\xfd" + self.rnd.randbytes(20)

    def datagrams(self) -> list[bytes]:
        """One or two datagrams (a split frame is two)."""
        r = self.rnd
        k = r.randrange(8)
        name = ("random", "truncated", "bitflip", "split", "extreme_v2", "replay", "extreme_v1", "fd_noise")[k]
        self.counts[name] = self.counts.get(name, 0) + 1
        if k == 0:
            return [r.randbytes(r.randint(0, 300))]
        if k == 1:
            f = r.choice(self.templates)
            return [f[: r.randint(1, len(f) - 1)]]
        if k == 2:
            f = bytearray(r.choice(self.templates))
            for _ in range(r.randint(1, 6)):
                f[r.randrange(len(f))] ^= 1 << r.randrange(8)
            return [bytes(f)]
        if k == 3:
            f = self._pack(self._valid_message(), r.choice(self.packers))
            cut = r.randint(1, len(f) - 1)
            return [f[:cut], f[cut:]]
        if k == 4:
            return [self._pack(self._valid_message(), r.choice(self.packers))]
        if k == 5:
            return [r.choice(self.templates)]  # an exact copy of a genuine frame, from another port
        if k == 6:
            return [self._pack(self._valid_message(M1), self.v1)]
        return [b"\xfd" + r.randbytes(r.randint(8, 280))]


class Flood:
    """Sends datagrams from many source ports at one UDP server."""

    def __init__(self, port: int, n_ports: int = 64) -> None:
        self.dst = ("127.0.0.1", port)
        self.socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n_ports)]
        for s in self.socks:
            s.setblocking(False)
        self.sent = 0
        self.k = 0

    def send(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            s = self.socks[self.k % len(self.socks)]
            self.k += 1
            try:
                s.sendto(d, self.dst)
                self.sent += 1
            except OSError:
                pass  # our own buffer full: that one is not counted
            self.drain(s)

    @staticmethod
    def drain(s) -> None:
        try:
            while True:
                s.recv(65535)
        except OSError:
            pass

    def close(self) -> None:
        for s in self.socks:
            s.close()


# ---- sitl -------------------------------------------------------------------------------------

def fuzz_sitl(n_datagrams: int, workdir: Path, *, flavour: str = "ardupilot", signing: bool = True,
              per_step: int = 200, seed: int = 0, speedup: float = 1.0) -> dict:
    """A genuine station takes off and streams velocity setpoints to one vehicle while
    ``n_datagrams`` mutated datagrams arrive from 64 ports; returns what it saw."""
    key = new_key() if signing else None
    args = ["--flavour", flavour, "--speedup", str(speedup), "--summary", str(workdir / "fuzz_sitl.json")]
    if key:
        args += ["--signing-key", str(key_file_for_tests(workdir / "fuzz.key", key))]
    proc, base = start_sitl(1, *args)
    g = Gcs(base, key=key)
    sent_frames: list[bytes] = []
    send = g.send

    def counted_send(msg):
        buf = msg.pack(g.mav)
        g.mav.seq = (g.mav.seq + 1) % 256
        sent_frames.append(buf)
        g.sock.sendto(buf, g.addr)

    g.send = counted_send
    g.send_raw = lambda data: (sent_frames.append(data), g.sock.sendto(data, g.addr))
    flood = None
    out: dict = {"signing": signing, "flavour": flavour}
    try:
        assert g.connect() is not None, "no heartbeat"
        assert g.take_off(flavour, 3.0) is not None, "no take-off"
        if flavour == "px4":
            for _ in range(12):
                g.setpoint(0x0DC7, vel=(0.0, 0.0, 0.0))
                g.pump(0.05)
            assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
        mut = Mutator(seed, 1, sent_frames[-50:])
        flood = Flood(base)
        times_ms, modes, armed, t0 = [], set(), [], time.monotonic()
        pos0 = None
        wall_start = time.monotonic()
        last_rx = time.monotonic()
        max_silence_s = 0.0
        while flood.sent < n_datagrams:
            for m in g.pump(0.0, heartbeat=True) + g._recv(0.02):
                t = m.get_type()
                now = time.monotonic()
                if t == "LOCAL_POSITION_NED":
                    max_silence_s = max(max_silence_s, now - last_rx)
                    last_rx = now
                    times_ms.append(m.time_boot_ms)
                    pos0 = pos0 or (m.x, m.y, m.time_boot_ms)
                    last = (m.x, m.y, m.z, m.time_boot_ms)
                    g.setpoint(0x0DC7, vel=(0.2, 0.0, 0.0))
                elif t == "HEARTBEAT":
                    modes.add(m.custom_mode)
                    armed.append(bool(m.base_mode & 128))
            batch = []
            while len(batch) < per_step:
                batch += mut.datagrams()
            flood.send(batch)
            mut.templates = sent_frames[-50:]
        out["wall_s"] = time.monotonic() - wall_start
        g.pump(0.5)
    finally:
        if flood:
            out["fuzz_datagrams"] = flood.sent
            out["fuzz_kinds"] = mut.counts if flood else {}
            flood.close()
        g.close()
        out["exit_code"] = stop(proc)
    s = json.loads((workdir / "fuzz_sitl.json").read_text())
    v = s["vehicles"][0]
    gaps = np.diff(times_ms) if len(times_ms) > 1 else np.zeros(0)
    out.update({
        "genuine_frames_sent": len(sent_frames), "vehicle_messages_in": v["messages_in"],
        "refused": s["refused"], "handler_errors": s["extra"].get("handler_errors", 0),
        "telemetry_received": len(times_ms), "telemetry_max_gap_ms": int(gaps.max()) if len(gaps) else None,
        "telemetry_expected": int((times_ms[-1] - times_ms[0]) / 100) + 1 if times_ms else 0,
        "max_wall_silence_s": round(max_silence_s, 3),
        "modes": sorted(modes), "always_armed": all(armed), "failsafe_brake": v["failsafe_brake"],
        "failsafe_land": v["failsafe_land"], "final_mode": v["mode"], "armed_at_end": v["armed"],
        "moved_north_m": round(last[0] - pos0[0], 3), "flown_s": (last[3] - pos0[2]) / 1000.0,
        "bad_datagrams": s["bad_datagrams"],
    })
    return out


# ---- shim -------------------------------------------------------------------------------------

def fuzz_shim(n_datagrams: int, workdir: Path, *, signing: bool = True, per_step: int = 100, seed: int = 0,
              n_uavs: int = 4) -> dict:
    """A leader broadcasts states (10 Hz) and payloads (2/s) to a follower through a real shim
    while ``n_datagrams`` mutated datagrams arrive from 64 ports; returns what arrived."""
    key = new_key() if signing else None
    cmd = [sys.executable, "-m", "comms.radio.shim", "--port", "0", "--n-uavs", str(n_uavs), "--set", "stats_interval_s=0",
           "--set", "snr.snr_db=30"]
    if key:
        cmd += ["--signing-key", str(key_file_for_tests(workdir / "fuzz_shim.key", key))]
    shim = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    port = int(shim.stdout.readline().strip().rsplit(":", 1)[-1])
    cfg = RadioConfig(n_uavs=n_uavs)
    leader = RadioLink("127.0.0.1", port, sysid=1, config=cfg, signing_key=key)
    follower = RadioLink("127.0.0.1", port, sysid=2, config=cfg, signing_key=key)
    captured: list[bytes] = []
    real_send = leader._sock.send

    def capture(datagram):
        captured.append(bytes(datagram))
        del captured[:-64]
        return real_send(datagram)

    leader._sock = _SendHook(leader._sock, capture)
    flood = Flood(port)
    mut = None
    states_sent, payloads_sent, got_states, got_payloads, complete = 0, 0, set(), 0, 0
    out: dict = {"signing": signing}
    try:
        t0 = time.monotonic()
        rng = np.random.default_rng(seed)
        next_state = next_payload = t0 + 0.3
        while flood.sent < n_datagrams or time.monotonic() < next_state:
            now = time.monotonic()
            if now >= next_state:
                leader.send_state(UavState(round(now - t0, 3), (1.0, 2.0, -5.0), (0.1, 0.0, 0.0)))
                states_sent += 1
                next_state += 0.1
            if now >= next_payload:
                pl = Payload.from_values(rng.standard_normal(1024) * 0.7, image_id=payloads_sent & 0xFFFF,
                                         capture_time_us=int(now * 1e6), pose=LeaderPose(0, 0, -5, 0),
                                         footprint=Footprint(((5, -5), (5, 5), (-5, 5), (-5, -5))),
                                         bits_per_symbol=8, scale=3.0)
                leader.send_payload(pl)
                payloads_sent += 1
                next_payload += 0.5
            leader.poll(0.0)
            for ev in follower.poll(0.005):
                if isinstance(ev, NeighbourState) and ev.sysid == 1:
                    got_states.add(ev.state.time_s)
                elif isinstance(ev, ReceivedPayload):
                    got_payloads += 1
                    complete += ev.complete
            if captured and flood.sent < n_datagrams:
                if mut is None:
                    mut = Mutator(seed, 2, list(captured))
                mut.templates = list(captured)
                batch = []
                while len(batch) < per_step:
                    batch += mut.datagrams()
                flood.send(batch)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            for ev in follower.poll(0.05):
                if isinstance(ev, NeighbourState) and ev.sysid == 1:
                    got_states.add(ev.state.time_s)
                elif isinstance(ev, ReceivedPayload):
                    got_payloads += 1
                    complete += ev.complete
        out["wall_s"] = time.monotonic() - t0
        alive = shim.poll() is None
    finally:
        out["fuzz_datagrams"] = flood.sent
        out["fuzz_kinds"] = mut.counts if mut else {}
        flood.close()
        leader.close()
        follower.close()
        shim.terminate()
        try:
            shim.wait(10)
        except subprocess.TimeoutExpired:
            shim.kill()
            shim.wait()
    out.update({"shim_alive_at_end": alive, "shim_exit_code": shim.returncode,
                "states_sent": states_sent, "states_received": len(got_states),
                "payloads_sent": payloads_sent, "payloads_received": got_payloads, "payloads_complete": complete,
                "follower_refused": dict(follower.stats.refused), "follower_bad_frames": follower.stats.bad_frames,
                "follower_frames_in": follower.stats.frames_in})
    return out


class _SendHook:
    """A socket whose ``send`` goes through a hook (to capture the leader's genuine datagrams)."""

    def __init__(self, sock, hook) -> None:
        self._sock, self._hook = sock, hook

    def send(self, data):
        return self._hook(data)

    def __getattr__(self, name):
        return getattr(self._sock, name)
