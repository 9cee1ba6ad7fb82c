"""Start N real PX4 SITL firmwares over sitl's physics (the simulator_mavlink backend), wait for
their estimators, stop them all (issue 28, part 2).

The API for a launcher (``swarm-launch --firmware px4``)::

    swarm = start_px4_swarm(run_dir, n, scenario="sparse", seed=0)  # backend + N PX4s
    swarm.wait_ready(timeout_s=120)   # every estimator: a global position and a home
    v = swarm.vehicles[i]             # sysid i + 1 (PX4 instance i: MAV_SYS_ID = instance + 1)
    v.companion_link()                # "udpin:127.0.0.1:14540+k": PX4's onboard link (local 14580+k)
                                      #  sends there; the companion (agent) listens on it
    v.gcs_link()                      # "udpout:127.0.0.1:18570+k": PX4's GCS link (talk first)
    swarm.truth_log                   # the world's ground truth (JSON lines, world NED)
    swarm.close()                     # SIGINT, then kill; no process left

Each PX4 runs in its own folder ``run_dir/px4_<i>`` (parameters, dataman, its ulog, its console
``firmware.log``) as ``PX4_SIM_MODEL=none_iris px4 -d -i K -w run_dir/px4_<i> PX4DIR/etc`` (airframe
10016, ``simulator_mavlink start -c 4560+K``); the backend (``python -m sitl.px4_backend``) runs
as its own process, its status lines in ``run_dir/backend.log``.

PX4 is found as the tests find it: ``SWARM_PX4_SITL`` (px4-sitl.tar.gz or its extracted folder
with bin/px4 and etc/), else ``shared/autopilots/px4-sitl.tar.gz`` beside the repository,
extracted once into ``SWARM_PX4_CACHE`` (default ``~/.cache/semanticbc-swarm``)/px4.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from .ardupilot_json import CMAC, vehicle_homes
from .firmware_launch import FirmwareSwarm, start_backend
from .px4_backend import px4_sim_port
from .world import scenario_by_name

__all__ = ["Px4Vehicle", "Px4Swarm", "find_px4", "start_px4_swarm", "px4_ports", "MAV_SYS_STATUS_PREARM_CHECK"]

ROOT = Path(__file__).resolve().parents[1]
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
_PX4_ENV_DROP = ("PX4_SIMULATOR", "PX4_SIM_HOSTNAME", "PX4_SIM_HOST_ADDR", "PX4_SYS_AUTOSTART", "PX4_SIM_SPEED_FACTOR")


def find_px4(cache: str | Path | None = None, source: str | Path | None = None) -> Path | str:
    """A folder with bin/px4 and etc/ (the tarball extracted into ``cache``), or why not.
    ``source``: the folder or tarball (else $SWARM_PX4_SITL, else shared/autopilots)."""
    env = str(source) if source else os.environ.get("SWARM_PX4_SITL")
    if env:
        src = Path(env)
    else:
        shared = next((d / "shared" / "autopilots" for d in ROOT.parents
                       if (d / "shared" / "autopilots").is_dir()), None)
        src = (shared or Path("/nonexistent")) / "px4-sitl.tar.gz"
    if src.is_dir() and (src / "bin" / "px4").is_file():
        return src
    if not src.is_file():
        return ("no PX4 SITL: set SWARM_PX4_SITL to px4-sitl.tar.gz (or its extracted folder) or put "
                "shared/autopilots/ beside the repository")
    cache = Path(cache or os.environ.get("SWARM_PX4_CACHE", Path.home() / ".cache" / "semanticbc-swarm"))
    out = cache / "px4"
    if not (out / "bin" / "px4").is_file():
        out.mkdir(parents=True, exist_ok=True)
        with tarfile.open(src) as t:
            t.extractall(out, filter="tar")
    if not (out / "etc" / "init.d-posix" / "airframes" / "10016_none_iris").is_file():
        return f"PX4 SITL {out} has no airframe 10016_none_iris (etc/init.d-posix/airframes)"
    return out


def px4_ports(instance: int) -> dict[str, int]:
    """The ports of ``px4 -i instance``: simulator (TCP, PX4 connects), GCS (PX4 listens), onboard
    (PX4 listens on local, sends to remote: the companion's)."""
    k = int(instance)
    return {"sim_tcp": px4_sim_port(k), "gcs_local": 18570 + k, "onboard_local": 14580 + k,
            "onboard_remote": 14540 + k if k <= 9 else 14549}


def _free(port: int, kind: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _instances_free(k0: int, n: int) -> list[str]:
    busy = []
    for k in range(k0, k0 + n):
        p = px4_ports(k)
        if not _free(p["sim_tcp"], socket.SOCK_STREAM):
            busy.append(f"TCP {p['sim_tcp']}")
        for name in ("gcs_local", "onboard_local", "onboard_remote"):
            if not _free(p[name], socket.SOCK_DGRAM):
                busy.append(f"UDP {p[name]}")
    return busy


@dataclass
class Px4Vehicle:
    """One PX4: vehicle ``index`` of the world, instance ``instance``, MAVLink system id ``sysid``."""

    index: int
    instance: int
    sysid: int
    home: tuple[float, float, float, float]
    run_dir: Path
    ports: dict[str, int]
    proc: subprocess.Popen | None = None

    def companion_link(self) -> str:
        """pymavlink connection string of PX4's onboard link, as the companion (agent) opens it."""
        return f"udpin:127.0.0.1:{self.ports['onboard_remote']}"

    def gcs_link(self) -> str:
        """pymavlink connection string of PX4's GCS link (PX4 answers once it hears a heartbeat)."""
        return f"udpout:127.0.0.1:{self.ports['gcs_local']}"

    def link(self, which: str = "onboard") -> str:
        """``"onboard"`` (companion) or ``"gcs"``."""
        return self.companion_link() if which == "onboard" else self.gcs_link()


@dataclass
class Px4Swarm(FirmwareSwarm):
    """The PX4 backend and its PX4 processes (lifecycle, status and close as FirmwareSwarm's)."""

    STATUS_PREFIX = '{"t_s"'

    def wait_ready(self, timeout_s: float = 120.0) -> list[float]:
        """Wait until every PX4 has a home and a global position and passes its pre-arm checks
        (SYS_STATUS), talking on its GCS link (the onboard port stays free for the companion);
        returns the wall s each took from the call. Raises TimeoutError naming the vehicles not
        ready and what they lack, or RuntimeError if a process died."""
        from pymavlink import mavutil

        t0 = time.monotonic()
        links = [mavutil.mavlink_connection(v.gcs_link(), source_system=250, source_component=190)
                 for v in self.vehicles]
        n = len(links)
        have = [{"home": False, "gpos": False, "prearm": False} for _ in range(n)]
        ready: dict[int, float] = {}
        asked = [0.0] * n
        try:
            while len(ready) < n:
                now = time.monotonic()
                if now - t0 > timeout_s:
                    lack = {i: [k for k, ok in have[i].items() if not ok] for i in range(n) if i not in ready}
                    raise TimeoutError(f"PX4 not ready after {timeout_s:.0f} s: {lack} "
                                       f"(see {self.run_dir}/px4_*/firmware.log)")
                if self.backend.poll() is not None or not all(self.alive()):
                    raise RuntimeError(f"a process died while waiting for PX4: backend rc {self.backend.poll()}, "
                                       f"PX4 alive {self.alive()} (see {self.run_dir})")
                for i, m in enumerate(links):
                    if i in ready:
                        continue
                    if now - asked[i] > 1.0:
                        asked[i] = now
                        m.mav.heartbeat_send(6, 8, 0, 0, 0)
                        m.mav.command_long_send(self.vehicles[i].sysid, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
                    while True:
                        try:
                            msg = m.recv_match(type=["HOME_POSITION", "GLOBAL_POSITION_INT", "SYS_STATUS"],
                                               blocking=False)
                        except OSError:
                            msg = None
                        if msg is None:
                            break
                        if msg.get_srcSystem() != self.vehicles[i].sysid:
                            continue
                        t = msg.get_type()
                        if t == "HOME_POSITION":
                            have[i]["home"] = True
                        elif t == "GLOBAL_POSITION_INT":
                            have[i]["gpos"] = msg.lat != 0 or msg.lon != 0
                        elif t == "SYS_STATUS":
                            have[i]["prearm"] = bool(msg.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK)
                    if all(have[i].values()):
                        ready[i] = time.monotonic() - t0
                time.sleep(0.05)
        finally:
            for m in links:
                m.close()
        self.ready_wall_s = [ready[i] for i in range(n)]
        return self.ready_wall_s


def start_px4_swarm(run_dir: str | Path, n: int, *, scenario: str = "empty", seed: int = 0,
                    px4_dir: str | Path | None = None, instance0: int = 0, speed: float = 1.0,
                    origin: tuple[float, float, float] = CMAC, yaw_deg: float = 0.0,
                    backend_args: tuple[str, ...] = (), python: str = sys.executable,
                    backend_key=None) -> Px4Swarm:
    """The backend and N PX4s, started (not yet ready: call :meth:`Px4Swarm.wait_ready`).

    Vehicle i is PX4 instance ``instance0 + i`` (sysid instance + 1, so i + 1 with the default 0);
    its ports are checked free first. ``speed``: simulated s per wall s (PX4_SIM_SPEED_FACTOR too,
    which scales PX4's link-loss timeouts). ``backend_args``: more ``sitl.px4_backend`` flags;
    ``backend_key``: a key or keyring for its sensor links (an inherited pipe)."""
    if px4_dir is None:
        found = find_px4()
        if isinstance(found, str):
            raise FileNotFoundError(found)
        px4_dir = found
    px4_dir = Path(px4_dir)
    if not 1 <= n <= 10 or instance0 + n > 10:
        raise ValueError("PX4 instances 0..9 only (above 9 every instance shares offboard port 14549)")
    busy = _instances_free(instance0, n)
    end = time.monotonic() + 20.0  # a backend or PX4 of the previous run may still be closing its sockets
    while busy and time.monotonic() < end:
        time.sleep(0.5)
        busy = _instances_free(instance0, n)
    if busy:
        raise RuntimeError(f"PX4 instances {instance0}..{instance0 + n - 1}: ports held ({', '.join(busy)}): "
                           "a PX4 or simulator left running? choose another instance0")
    run_dir = Path(run_dir).resolve()  # the processes run in their own folders (and the backend in ROOT)
    run_dir.mkdir(parents=True, exist_ok=True)
    homes = vehicle_homes(scenario_by_name(scenario), n, origin, yaw_deg)
    truth = run_dir / "truth.jsonl"
    blog = run_dir / "backend.log"
    cmd = [python, "-m", "sitl.px4_backend", "--n", str(n), "--instance0", str(instance0), "--scenario", scenario,
           "--seed", str(seed), "--truth-log", str(truth), "--yaw-deg", f"{yaw_deg:g}", "--speed", f"{speed:g}",
           "--origin", *(f"{x:.8f}" for x in origin), *backend_args]
    backend = start_backend(cmd, blog, '"ports"', key=backend_key, what="PX4 backend")  # listening first
    env = {k: v for k, v in os.environ.items() if k not in _PX4_ENV_DROP}
    env["PX4_SIM_MODEL"] = "none_iris"
    if speed != 1.0:
        env["PX4_SIM_SPEED_FACTOR"] = f"{speed:g}"
    vehicles: list[Px4Vehicle] = []
    swarm = Px4Swarm(run_dir, instance0, vehicles, backend, truth, blog)
    try:
        for i in range(n):
            k = instance0 + i
            d = run_dir / f"px4_{i}"
            d.mkdir(exist_ok=True)
            v = Px4Vehicle(i, k, k + 1, homes[i], d, px4_ports(k))
            cmd = [str(px4_dir / "bin" / "px4"), "-d", "-i", str(k), "-w", str(d), str(px4_dir / "etc")]
            v.proc = subprocess.Popen(cmd, cwd=d, env=env, stdout=open(d / "firmware.log", "w"),
                                      stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL)
            vehicles.append(v)
        end = time.monotonic() + 3.0  # a PX4 left running holds its instance: the new one says so and exits
        while time.monotonic() < end:
            stale = [v.index for v in vehicles if "already running" in (v.run_dir / "firmware.log").read_text()]
            if stale:
                raise RuntimeError(f"PX4 instance(s) of vehicles {stale} already running (a stale bin/px4): "
                                   f"kill it or choose another instance0 (see {run_dir})")
            if all("simulator_mavlink" in (v.run_dir / "firmware.log").read_text() for v in vehicles):
                break
            time.sleep(0.1)
    except BaseException:
        swarm.close()
        raise
    return swarm


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.px4_launch RUN_DIR --n 4 --scenario sparse``: start, wait, serve until Ctrl-C."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m sitl.px4_launch", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--scenario", default="empty")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--instance0", type=int, default=0)
    ap.add_argument("--ready-timeout", type=float, default=120.0)
    a = ap.parse_args(argv)
    swarm = start_px4_swarm(a.run_dir, a.n, scenario=a.scenario, seed=a.seed, instance0=a.instance0)
    return swarm.serve(a.ready_timeout, lambda v: {"onboard": v.companion_link(), "gcs": v.gcs_link()})


if __name__ == "__main__":
    sys.exit(main())
