"""Real autopilots as software in the loop, for the companion-mode tests: a stock ArduCopter
SITL and a stock PX4 SIH SITL, never copied into the project (GPL / a separate build).

Found through ``SWARM_ARDUPILOT_SITL`` (the ``arducopter`` binary; ``copter.parm`` beside it,
or ``SWARM_ARDUPILOT_PARM``) and ``SWARM_PX4_SITL`` (``px4-sitl.tar.gz``, or a folder holding
``bin/px4`` and ``etc/``), else in a ``shared/autopilots`` folder beside the repository (or
above it). Tests skip with a message saying so where neither exists."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

from pymavlink import mavutil

from tests.mav_client import free_port_block

ROOT = Path(__file__).resolve().parents[1]
ARDU_LAND, PX4_LAND = 9, (4 << 16) | (6 << 24)


def _shared() -> Path | None:
    for d in ROOT.parents:
        if (d / "shared" / "autopilots").is_dir():
            return d / "shared" / "autopilots"
    return None


def ardupilot_sitl() -> tuple[Path, Path] | str:
    """(arducopter, copter.parm), or why not (the launcher's own lookup: sitl.firmware_launch)."""
    from sitl.firmware_launch import find_ardupilot
    return find_ardupilot()


def px4_sitl(cache: Path) -> Path | str:
    """A folder with bin/px4 and etc/ (the tarball extracted into ``cache``), or why not."""
    env = os.environ.get("SWARM_PX4_SITL")
    src = Path(env) if env else ((_shared() or Path("/nonexistent")) / "px4-sitl.tar.gz")
    if src.is_dir() and (src / "bin" / "px4").is_file():
        return src
    if not src.is_file():
        return ("no PX4 SITL: set SWARM_PX4_SITL to px4-sitl.tar.gz (or its extracted folder) or put "
                "shared/autopilots/ beside the repository")
    out = cache / "px4"
    if not (out / "bin" / "px4").is_file():
        out.mkdir(parents=True, exist_ok=True)
        with tarfile.open(src) as t:
            t.extractall(out, filter="tar")
    return out


class Autopilot:
    """One running autopilot: its process, the companion connection string, a GCS observer."""

    def __init__(self, flavour: str, proc: subprocess.Popen, companion: str, gcs: str, sysid: int, uav: int):
        self.flavour, self.proc, self.companion, self.sysid, self.uav = flavour, proc, companion, sysid, uav
        self.client_port: int | None = None  # a third link for a ground-station client (ArduPilot: SERIAL1)
        self.gcs = mavutil.mavlink_connection(gcs, source_system=250, source_component=190)
        self.announce = gcs.startswith("udpout:")  # the autopilot answers a GCS once it has heard one
        self.seen: list[tuple[float, int, bool]] = []  # (wall time, custom_mode, armed) of every heartbeat
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.announce and now >= next_hb:
                next_hb = now + 0.5
                self.gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            try:
                m = self.gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            except OSError:  # e.g. refused once the autopilot is gone: never spin (it starved later tests)
                self._stop.wait(0.1)
                continue
            if m is not None and m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1:
                self.seen.append((time.monotonic(), m.custom_mode, bool(m.base_mode & 128)))

    def mark(self) -> float:
        return time.monotonic()

    def wait_mode(self, custom_mode: int, timeout_s: float, since: float = 0.0) -> bool:
        """Whether a heartbeat with this custom_mode came (after ``since``), waiting up to timeout_s."""
        end = time.monotonic() + timeout_s
        while True:
            if any(t >= since and mode == custom_mode for t, mode, _armed in list(self.seen)):
                return True
            if time.monotonic() > end:
                return False
            time.sleep(0.2)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.gcs.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start_ardupilot(run_dir: Path, speedup: float | None = None) -> Autopilot:
    found = ardupilot_sitl()
    assert not isinstance(found, str), found
    exe, parm = found
    speedup = float(os.environ.get("SWARM_ARDUPILOT_SPEEDUP", 5.0)) if speedup is None else speedup
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_port_block(3)
    cmd = [str(exe), "--model", "+", "--speedup", f"{speedup:g}", "--defaults", str(parm), "-w",
           "-I", str(random.randint(20, 60)), "--sysid", "1", "--home", "-35.363261,149.165230,584,353",
           "--serial0", f"udpclient:127.0.0.1:{port}", "--serial1", f"udpclient:127.0.0.1:{port + 1}",
           "--serial2", f"udpclient:127.0.0.1:{port + 2}"]
    proc = subprocess.Popen(cmd, cwd=run_dir, stdout=open(run_dir / "autopilot.log", "w"), stderr=subprocess.STDOUT)
    # the companion computer on SERIAL2 (TELEM2), stock stream rates, as the README says
    ap = Autopilot("ardupilot", proc, f"udpin:127.0.0.1:{port + 2}", f"udpin:127.0.0.1:{port}", sysid=1, uav=0)
    ap.client_port = port + 1
    return ap


_px4_instance = random.randint(0, 2)


def start_px4(run_dir: Path, px4_dir: Path, speedup: float | None = None, instance: int | None = None) -> Autopilot:
    run_dir.mkdir(parents=True, exist_ok=True)
    speedup = float(os.environ.get("SWARM_PX4_SPEEDUP", 2.0)) if speedup is None else speedup
    global _px4_instance
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_SIM_SPEED_FACTOR=f"{speedup:g}")
    log = run_dir / "autopilot.log"
    for _ in range(3 if instance is None else 1):
        _px4_instance = _px4_instance % 3 + 1  # instance k (1..3, never the last one's): ports shift by k, MAV_SYS_ID k + 1
        k = _px4_instance if instance is None else instance
        proc = subprocess.Popen([str(px4_dir / "bin" / "px4"), "-d", "-i", str(k), "-w", str(run_dir), str(px4_dir / "etc")],
                                cwd=run_dir, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)
        # a PX4 left running by an interrupted run holds its instance: the new one would only
        # say so and exit, and the test would talk to the stale vehicle. Take another instance.
        end = time.monotonic() + 3.0
        while time.monotonic() < end and "already running" not in log.read_text() and proc.poll() is None:
            time.sleep(0.1)
        if "already running" not in log.read_text():
            break
        proc.wait(timeout=10)
    else:
        raise RuntimeError(f"every PX4 SITL instance (1..3) is held by a PX4 left running (see {log}): "
                           "kill the stale bin/px4 processes")
    # onboard link: PX4 sends to 14540 + k, where a companion listens
    # GCS link: PX4 listens on 18570 + k (and sends to 14550 for every instance): talk to it
    return Autopilot("px4", proc, f"udpin:127.0.0.1:{14540 + k}", f"udpout:127.0.0.1:{18570 + k}", sysid=k + 1, uav=k)


def start_agent(ap: Autopilot, log_dir: Path, *, target: tuple[float, float], tag: str,
                extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, Path]:
    log_dir.mkdir(parents=True, exist_ok=True)
    out = log_dir / f"{tag}.out"
    role = "leader" if ap.uav == 0 else "follower"
    cmd = [sys.executable, "-m", "autonomy.flight.agent", "--role", role, "--uav", str(ap.uav), "--n-uavs", str(max(4, ap.uav + 1)),
           "--assemble-timeout", "0", "--scheme", "none", "--autopilot", ap.companion,
           "--target", "%g,%g" % target, "--log-dir", str(log_dir / tag), *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(out, "w"), stderr=subprocess.STDOUT)
    return proc, out


def wait_text(path: Path, text: str, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and text in path.read_text():
            return True
        if proc is not None and proc.poll() is not None:
            return path.exists() and text in path.read_text()
        time.sleep(0.3)
    return False


def interrupt(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return -9
