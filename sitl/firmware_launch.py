"""Start N real ArduCopter SITL firmwares over sitl's physics (the JSON backend), wait for their
EKFs, stop them all (issue 28).

The API for a launcher (``swarm-launch --firmware ardupilot``)::

    swarm = start_firmware_swarm(run_dir, n, scenario="sparse")   # backend + N firmwares
    swarm.wait_ready(timeout_s=120)         # every EKF has a GPS position (EKF_STATUS_REPORT)
    v = swarm.vehicles[i]                   # sysid i + 1, instance swarm.instance0 + i
    v.link(2)                               # "udpin:127.0.0.1:P": where SERIAL2 (TELEM2, the
                                            #  companion computer's port) sends; v.link(0) the GCS
    swarm.truth_log                         # the world's ground truth (JSON lines, world NED)
    swarm.close()                           # SIGINT, then kill; no process left

Each firmware runs in its own folder ``run_dir/fw<i>`` (eeprom, logs, its console log
``firmware.log``) as ``arducopter --model JSON:127.0.0.1 --speedup S --defaults
copter.parm,sitl/params/quadx_json.parm[,extra] -I K --sysid i+1 --home LAT,LON,ALT,YAW -w
--serialN udpclient:127.0.0.1:PORT``; the backend (``python -m sitl.ardupilot_json``) runs
as its own process, its status lines in ``run_dir/backend.log``.

The firmware is found as the tests find it: ``SWARM_ARDUPILOT_SITL`` (the binary; ``copter.parm``
beside it or ``SWARM_ARDUPILOT_PARM``), else ``shared/autopilots/`` beside the repository.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .ardupilot_json import CMAC, home_arg, json_port, vehicle_homes
from .rigid_body import QUADX_PARM

COMPANION_PARM = QUADX_PARM.parent / "companion_accel.parm"
"""GUIDED as the agents' acceleration setpoints need it (GUID_OPTIONS bit 5, ATC_INPUT_TC): what
``swarm-launch --firmware ardupilot`` loads after copter.parm and quadx_json.parm."""
from .world import scenario_by_name

__all__ = ["FirmwareVehicle", "FirmwareSwarm", "find_ardupilot", "start_firmware_swarm", "free_instances",
           "EKF_READY_FLAGS", "COMPANION_PARM"]

ROOT = Path(__file__).resolve().parents[1]
EKF_READY_FLAGS = 2 | 16  # EKF_STATUS_REPORT: horizontal velocity and absolute horizontal position
_EKF_CONST_POS = 128


def find_ardupilot() -> tuple[Path, Path] | str:
    """(arducopter, copter.parm), or why not."""
    env = os.environ.get("SWARM_ARDUPILOT_SITL")
    if env:
        exe = Path(env)
    else:
        shared = next((d / "shared" / "autopilots" for d in ROOT.parents if (d / "shared" / "autopilots").is_dir()), None)
        exe = (shared or Path("/nonexistent")) / "arducopter"
    parm = Path(os.environ.get("SWARM_ARDUPILOT_PARM", exe.parent / "copter.parm"))
    if not exe.is_file():
        return ("no ArduCopter SITL: set SWARM_ARDUPILOT_SITL to an arducopter binary (copter.parm beside it) "
                "or put shared/autopilots/ beside the repository")
    if not parm.is_file():
        return f"ArduCopter SITL {exe} has no copter.parm beside it (or set SWARM_ARDUPILOT_PARM)"
    return exe, parm


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_instances(n: int, lo: int = 20, hi: int = 200) -> int:
    """A first instance K with K .. K+n-1 free: their JSON (9002+10k) and RC-in (5501+10k) ports unbound."""
    for _ in range(200):
        k = random.randint(lo, hi - n)
        if all(_udp_free(json_port(k + i)) and _udp_free(5501 + 10 * (k + i)) for i in range(n)):
            return k
    raise RuntimeError(f"no {n} consecutive free ArduPilot instances in {lo}..{hi}")


def _free_udp_ports(count: int) -> list[int]:
    socks, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


@dataclass
class FirmwareVehicle:
    """One firmware: vehicle ``index`` of the world, MAVLink system id ``sysid``."""

    index: int
    instance: int
    sysid: int
    home: tuple[float, float, float, float]
    run_dir: Path
    serial_ports: dict[int, int]
    """SERIALn -> the local UDP port it sends to (udpclient); listen there (``link(n)``)."""
    proc: subprocess.Popen | None = None

    def link(self, serial: int) -> str:
        """pymavlink connection string for SERIALn of this firmware."""
        return f"udpin:127.0.0.1:{self.serial_ports[serial]}"


@dataclass
class FirmwareSwarm:
    """A backend and its firmware processes (sitl.px4_launch.Px4Swarm is the PX4 one)."""

    STATUS_PREFIX = "{"
    """Lines of the backend's log that are status records."""

    run_dir: Path
    instance0: int
    vehicles: list[FirmwareVehicle]
    backend: subprocess.Popen
    truth_log: Path
    backend_log: Path
    ready_wall_s: list[float] = field(default_factory=list)

    def __enter__(self) -> "FirmwareSwarm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def procs(self) -> list[subprocess.Popen]:
        return [v.proc for v in self.vehicles if v.proc is not None]

    def alive(self) -> list[bool]:
        return [v.proc is not None and v.proc.poll() is None for v in self.vehicles]

    def serve(self, ready_timeout_s: float, links) -> int:
        """Wait for the estimators, print the links (``links(vehicle)`` -> dict), serve until
        Ctrl-C or SIGTERM, close everything and print the exit statuses (the modules' CLIs)."""
        stop = []
        signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
        try:
            print(json.dumps({"ready_wall_s": self.wait_ready(ready_timeout_s),
                              "links": [links(v) for v in self.vehicles]}), flush=True)
            while not stop:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            print(json.dumps({"closed": self.close()}), flush=True)
        return 0

    def last_truth(self) -> dict | None:
        """The truth log's newest row (read from its tail), or None before the first."""
        if not self.truth_log.exists():
            return None
        with open(self.truth_log, "rb") as f:
            f.seek(0, 2)
            f.seek(max(0, f.tell() - 8000))
            lines = [t for t in f.read().decode(errors="replace").splitlines() if t.endswith("}")]
        return json.loads(lines[-1]) if lines else None

    @property
    def cpu_s(self) -> list[float]:
        """CPU seconds (user + system) of each firmware process, then the backend's."""
        import psutil
        return [sum(psutil.Process(p.pid).cpu_times()[:2]) for p in self.procs + [self.backend]]

    def backend_status(self) -> list[dict]:
        """The backend's status lines so far."""
        out = []
        if self.backend_log.exists():
            for line in self.backend_log.read_text().splitlines():
                if line.startswith(self.STATUS_PREFIX):
                    try:
                        out.append(json.loads(line))
                    except json.JSONDecodeError:
                        pass
        return out

    def wait_ready(self, timeout_s: float = 150.0, serial: int = 1) -> list[float]:
        """Wait until every firmware's EKF has an absolute horizontal position (GPS), asking each for
        EKF_STATUS_REPORT on SERIAL ``serial``; returns the wall s each took. Raises TimeoutError
        (naming the vehicles not ready) or RuntimeError (a process died)."""
        from pymavlink import mavutil

        t0 = time.monotonic()
        links = [mavutil.mavlink_connection(v.link(serial), source_system=254, source_component=191)
                 for v in self.vehicles]
        ready: dict[int, float] = {}
        asked = [0.0] * len(links)
        try:
            while len(ready) < len(links):
                now = time.monotonic()
                if now - t0 > timeout_s:
                    raise TimeoutError(f"EKF not ready after {timeout_s:.0f} s on vehicles "
                                       f"{sorted(set(range(len(links))) - set(ready))} (see {self.run_dir}/fw*/firmware.log)")
                if self.backend.poll() is not None or not all(self.alive()):
                    raise RuntimeError(f"a process died while waiting for the EKFs: backend rc {self.backend.poll()}, "
                                       f"firmwares alive {self.alive()} (see {self.run_dir})")
                for i, m in enumerate(links):
                    if i in ready:
                        continue
                    if now - asked[i] > 2.0:  # ask (again): the first may go before the link is up
                        asked[i] = now
                        m.mav.heartbeat_send(6, 8, 0, 0, 0)
                        m.mav.command_long_send(self.vehicles[i].sysid, 1, 511, 0, 193, 200_000, 0, 0, 0, 0, 0)
                    while True:
                        msg = m.recv_match(type="EKF_STATUS_REPORT", blocking=False)
                        if msg is None:
                            break
                        if (msg.flags & EKF_READY_FLAGS) == EKF_READY_FLAGS and not msg.flags & _EKF_CONST_POS:
                            ready[i] = time.monotonic() - t0
                            break
                time.sleep(0.05)
        finally:
            for m in links:
                m.close()
        self.ready_wall_s = [ready[i] for i in range(len(links))]
        return self.ready_wall_s

    def close(self, timeout_s: float = 10.0) -> dict[str, int | list[int | None]]:
        """SIGINT to every firmware and the backend, kill what is left after ``timeout_s``; returns
        their exit statuses."""
        procs = self.procs
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        fw = [_reap(p, timeout_s) for p in procs]
        if self.backend.poll() is None:
            self.backend.send_signal(signal.SIGINT)
        return {"firmware": fw, "backend": _reap(self.backend, timeout_s)}


def start_backend(cmd: list[str], log: Path, ready_marker: str, *, key=None, what: str = "backend",
                  timeout_s: float = 30.0) -> subprocess.Popen:
    """Start a firmware backend (``cmd``, its output to ``log``), with ``key`` (a key or keyring
    for its sensor links) on an inherited pipe, never on the command line; return once ``log``
    shows ``ready_marker`` (its ports are bound), else kill it and raise RuntimeError."""
    fds: tuple[int, ...] = ()
    if key is not None:
        from comms.radio.signing import key_pipe
        fds = (key_pipe(key),)
        cmd = [*cmd, "--signing-key", f"/dev/fd/{fds[0]}"]
    try:
        backend = subprocess.Popen(cmd, cwd=ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT, pass_fds=fds)
    finally:
        for fd in fds:
            os.close(fd)
    end = time.monotonic() + timeout_s
    while not (log.exists() and ready_marker in log.read_text()):
        if backend.poll() is not None or time.monotonic() > end:
            backend.kill() if backend.poll() is None else None
            raise RuntimeError(f"the {what} did not start (rc {backend.poll()}): {log.read_text()[-2000:]}")
        time.sleep(0.05)
    return backend


def _reap(p: subprocess.Popen, timeout_s: float) -> int:
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.wait()


def start_firmware_swarm(run_dir: str | Path, n: int, *, scenario: str = "empty", seed: int = 0,
                         exe: str | Path | None = None, copter_parm: str | Path | None = None,
                         extra_parm: str | Path | None = None, speedup: float = 1.0, instance0: int | None = None,
                         serials: tuple[int, ...] = (0, 1, 2), origin: tuple[float, float, float] = CMAC,
                         yaw_deg: float = 0.0, backend_args: tuple[str, ...] = (),
                         python: str = sys.executable, backend_key=None, firmware_args: tuple[str, ...] = ()
                         ) -> FirmwareSwarm:
    """The backend and N firmwares, started (not yet ready: call :meth:`FirmwareSwarm.wait_ready`).

    ``serials``: the SERIAL ports each firmware opens, each to a fresh local UDP port
    (``FirmwareVehicle.serial_ports``). ``extra_parm``: a .parm loaded after ours (e.g. stream
    rates or SYSID_MYGCS for the launcher). ``backend_args``: more ``sitl.ardupilot_json`` flags;
    ``backend_key``: a key or keyring for its sensor links, handed over an inherited pipe (never on
    the command line); ``firmware_args``: more arducopter flags."""
    if exe is None or copter_parm is None:
        found = find_ardupilot()
        if isinstance(found, str):
            raise FileNotFoundError(found)
        exe, copter_parm = exe or found[0], copter_parm or found[1]
    run_dir = Path(run_dir).resolve()  # the processes run in their own folders (and the backend in ROOT)
    run_dir.mkdir(parents=True, exist_ok=True)
    k0 = free_instances(n) if instance0 is None else instance0
    homes = vehicle_homes(scenario_by_name(scenario), n, origin, yaw_deg)
    truth = run_dir / "truth.jsonl"
    blog = run_dir / "backend.log"
    cmd = [python, "-m", "sitl.ardupilot_json", "--n", str(n), "--instance0", str(k0), "--scenario", scenario,
           "--seed", str(seed), "--truth-log", str(truth), "--yaw-deg", f"{yaw_deg:g}",
           "--origin", *(f"{x:.8f}" for x in origin), *backend_args]
    # the backend binds its ports before it prints the homes: start the firmwares after that
    backend = start_backend(cmd, blog, '"homes"', key=backend_key, what="JSON backend")
    # absolute: each firmware runs in its own folder (a relative path there is a PANIC at boot)
    defaults = ",".join(str(Path(p).resolve()) for p in (copter_parm, QUADX_PARM, extra_parm) if p)
    vehicles = []
    ports = _free_udp_ports(n * len(serials))
    swarm = FirmwareSwarm(run_dir, k0, vehicles, backend, truth, blog)
    try:
        for i in range(n):
            d = run_dir / f"fw{i}"
            d.mkdir(exist_ok=True)
            sp = {s: ports[i * len(serials) + j] for j, s in enumerate(serials)}
            v = FirmwareVehicle(i, k0 + i, i + 1, homes[i], d, sp)
            fw = [str(exe), "--model", "JSON:127.0.0.1", "--speedup", f"{speedup:g}", "--defaults", defaults,
                  "-I", str(k0 + i), "--sysid", str(i + 1), "--home", home_arg(homes[i]), "-w", *firmware_args]
            for s, port in sp.items():
                fw += [f"--serial{s}", f"udpclient:127.0.0.1:{port}"]
            v.proc = subprocess.Popen(fw, cwd=d, stdout=open(d / "firmware.log", "w"), stderr=subprocess.STDOUT)
            vehicles.append(v)
    except BaseException:
        swarm.close()
        raise
    return swarm


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.firmware_launch --n 4 --scenario sparse RUN_DIR``: start, wait, serve until Ctrl-C."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m sitl.firmware_launch", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--scenario", default="empty")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--ready-timeout", type=float, default=150.0)
    a = ap.parse_args(argv)
    swarm = start_firmware_swarm(a.run_dir, a.n, scenario=a.scenario, speedup=a.speedup)
    return swarm.serve(a.ready_timeout, lambda v: {s: v.link(s) for s in v.serial_ports})


if __name__ == "__main__":
    sys.exit(main())
