"""The swarm launcher (``swarm-launch``): sitl + radio shim + one agent per UAV, one mission.

Starts the simulator (lockstep by default), the shim and N agent processes (UAV 0 the
leader), follows the mission on the simulator's ground-truth log, and ends it on success
(swarm centroid within ``success_radius_m`` of the target and formation error within
``formation_tolerance_m``, the training environment's own criterion), on the first
collision (if ``--end-on-collision``), on timeout (simulated seconds), when a child dies
(the launcher says which and shows the tail of its log), or on Ctrl-C. Then it stops every
child (SIGTERM, then SIGKILL) and writes the run folder:

    runs/<name>/config.json        the resolved configuration
    runs/<name>/summary.json       success, time, collisions, separation, formation and map error, comms
    runs/<name>/logs/*.log         each process's stdout/stderr
    runs/<name>/agents/*.jsonl     each agent's per-step record
    runs/<name>/truth.jsonl        the simulator's ground truth
    runs/<name>/rrd/*.rrd          one Rerun recording per process, one recording id

Trust: every link is MAVLink 2 signed with a key made fresh for the run (``secrets``), or
the one in ``--signing-key FILE`` (to let a ground station holding it take over). Each child
gets the key through its own inherited pipe, named on its command line only as
``/dev/fd/N``: not in argv (``ps`` shows that to every user), not in the environment
(inherited by every grandchild and often dumped into crash reports), never in a log or the
run folder. ArduPilot vehicles also boot with SYSID_ENFORCE = 1 (SYSID_MYGCS 255). With
``--keys per-vehicle`` each UAV's autopilot and radio links get keys of their own, derived from
that key, and each child holds only its own links' keys (comms.radio.signing, process_keys).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from tyro.conf import UseAppendAction, arg

from comms.dataclass_config import cli_from_dataclass
from comms.radio.profiles import choose_profile, get_profile, profile_state_rate, shim_overrides
from comms.radio.signing import KeyError_, Keyring, load_key, new_key
from sitl.camera import CameraModel
from sitl.world import generate_worlds, scenario_by_name

from .children import Children
from .config import ARDUPILOT_ACTUATOR_LAG_S, resolve_model_path
from .run_summary import Mission, agent_figures, covered_obstacles, format_summary, map_error, read_agent_summaries
from ..policy.env_config import EnvConfig
from ..policy.formation_geometry import template_ne_m

ESTIMATOR_DELAY_S = 1.0
"""Simulated s until sitl's vehicles have a position (their realistic 40/5 s would only lengthen runs)."""


__all__ = ["LaunchConfig", "launch", "main", "process_keys"]


@dataclass(frozen=True)
class LaunchConfig:
    """One SITL swarm run; every field is a ``swarm-launch`` flag."""

    n_uavs: Annotated[int, arg(name="uavs", aliases=("-n",))] = 4
    """Swarm size (the policy's trained range: 4..16 for the shipped ones)."""
    scenario: str = "sparse"
    """A built-in scenario (sitl.world.SCENARIOS) or a .toml/.json scenario file."""
    seed: int = 0
    """World and noise seed."""
    scheme: Literal["semantic", "digital", "none"] = "semantic"
    """Semantic broadcast, digital (HEVC + 5G LDPC + QAM) baseline, or none = DecAF (local sensing)."""
    digital_scheme: Literal["ldpc13_4qam", "ldpc23_4qam", "ldpc13_16qam", "ldpc23_16qam"] = "ldpc23_16qam"
    """Digital baseline: LDPC rate and QAM order."""
    channel: Literal["awgn", "rayleigh"] = "awgn"
    """The broadcast channel of the radio shim."""
    snr_db: float = 10.0
    """The broadcast channel's SNR, dB."""
    flavour: Literal["ardupilot", "px4"] = "ardupilot"
    """Which autopilot the simulator imitates."""
    clock: Literal["lockstep", "realtime"] = "lockstep"
    """Lockstep with the controllers (as fast as they run), or real time."""
    timeout_s: Annotated[float, arg(name="timeout")] = 90.0
    """Simulated seconds, from the moment every UAV is airborne, before the mission counts as failed."""
    startup_timeout_s: Annotated[float, arg(name="startup-timeout")] = 180.0
    """Wall seconds for every agent to start, arm and take off."""
    wall_timeout_s: Annotated[float, arg(name="wall-timeout")] = 600.0
    """Wall seconds for the whole run."""
    end_on_collision: bool = False
    """End the run at the first contact."""
    policy_path: Annotated[str, arg(name="policy")] = ""
    """Policy weights; empty: the shipped policy for the scheme."""
    codec_path: Annotated[str, arg(name="codec")] = "models/codec_ppo.pt"
    """Semantic codec weights."""
    detector_path: Annotated[str, arg(name="detector")] = "models/detector.pt"
    """Obstacle detector weights."""
    base_port: int = 15760
    """UDP port of vehicle 1 (vehicle i: base + i - 1)."""
    shim_port: int = 0
    """0: the shim picks a free port and the launcher reads it."""
    out_dir: Annotated[str, arg(name="out")] = ""
    """Run folder (default runs/<time>_<scenario>_n<N>_<scheme>)."""
    rerun: bool = True
    """Write Rerun recordings (--no-rerun: none)."""
    shield: bool = True
    """The agents' collision shield (autonomy.flight.safety); off flies the policy alone."""
    log_observations: Annotated[bool, arg(name="log-obs")] = False
    """Agents log each step's policy observation vector too (debugging a policy in flight)."""
    extra_shim: Annotated[tuple[str, ...], arg(name="shim-set", metavar="KEY=VALUE"), UseAppendAction] = ()
    """Extra shim config KEY=VALUE (repeatable; applied after --radio-profile's)."""
    radio_profile: Annotated[str, arg(metavar="NAME")] = ""
    """The radio the shim plays (comms.radio.profiles: sik, espnow, wifi-mesh); empty: the smallest
    that carries the swarm (comms.radio.profiles.choose_profile), said at start and in the summary."""
    signing_key_file: Annotated[str, arg(name="signing-key", metavar="FILE")] = ""
    """Sign every link with the key in this file (64 hex digits or 32 bytes) instead of a fresh
    one per run, so that a ground station holding it can take over."""
    signing: bool = True
    """Sign every link (--no-signing only to measure what signing costs)."""
    keys: Literal["run", "per-vehicle"] = "run"
    """'run': one key signs every link. 'per-vehicle': each UAV's autopilot link and its radio
    link get keys of their own, derived from the run's key (--signing-key, else a fresh one), and
    each process holds only the keys of its own links, so a key taken from one companion computer
    signs for no other UAV. A ground station derives vehicle i's key with
    'python -m comms.radio.signing derive KEYFILE --uav i'."""
    faults: Annotated[tuple[str, ...], arg(name="kill", metavar="NAME@SECONDS"), UseAppendAction] = ()
    """Fault injection (repeatable), e.g. agent2@15: kill that child 15 simulated s after take-off
    (robustness experiments; a killed child is not reported as a crash). With several UAVs per
    process, agentN kills the process that flies UAV N, and with it the others it flies; shim
    and sitl kill those."""
    firmware: Literal["none", "ardupilot", "px4"] = "none"
    """'none': sitl's vehicles (its emulation of ArduPilot or PX4, --flavour). 'ardupilot': N real
    ArduCopter SITL processes (--firmware-path, else $SWARM_ARDUPILOT_SITL and $SWARM_ARDUPILOT_PARM)
    over our world as their physics (sitl.ardupilot_json), the agents in companion mode on each
    one's SERIAL2. 'px4': N real PX4 SITL processes (none_iris, simulator_mavlink; --firmware-path
    a PX4 folder with bin/px4 and etc/, else $SWARM_PX4_SITL) over our world (sitl.px4_backend),
    the agents on each one's onboard link; N <= 10. Either way camera and proximity come from
    the world (sitl.world_sensors); real time (the firmware paces itself); --kill fwN@S kills
    UAV N's firmware."""
    lag_scope: Literal["all", "shield"] = "all"
    """--firmware ardupilot: what the agents' look-ahead over the firmware's lag serves (swarm-agent
    --lag-scope): 'all' (the policy's observation, route and shield) or the 'shield' alone."""
    firmware_path: Annotated[str, arg(metavar="PATH")] = ""
    """--firmware ardupilot: the arducopter SITL binary (copter.parm beside it, or
    $SWARM_ARDUPILOT_PARM); px4: the PX4 folder (bin/px4, etc/) or its px4-sitl.tar.gz."""
    agents_per_process: Annotated[int, arg(metavar="K")] = 0
    """UAVs per agent process (an agent host, autonomy.flight.host, when > 1); 0: in lockstep
    ceil(N / cores) UAVs per process (fastest), in real time 1 up to N = 8, else max(cores, N / 8)
    processes (hosts of at most 8); one per UAV whenever --kill names an agent
    (default_agents_per_process)."""

    def __post_init__(self) -> None:
        if self.scheme not in ("semantic", "digital", "none"):
            raise ValueError(f"scheme must be 'semantic', 'digital' or 'none' (DecAF), got {self.scheme!r}")
        if self.channel not in ("awgn", "rayleigh"):
            raise ValueError(f"channel must be 'awgn' or 'rayleigh', got {self.channel!r}")
        if self.firmware not in ("none", "ardupilot", "px4"):
            raise ValueError(f"firmware must be 'none', 'ardupilot' or 'px4', got {self.firmware!r}")
        if self.firmware == "px4" and self.n_uavs > 10:
            raise ValueError("--firmware px4 flies at most 10 UAVs (PX4 instances above 9 share one offboard port)")
        if self.firmware != "none" and self.flavour != self.firmware:
            object.__setattr__(self, "flavour", self.firmware)  # the firmware decides what the vehicles are
        if self.firmware != "none" and self.agents_per_process not in (0, 1):
            raise ValueError("--firmware runs one agent per UAV (each on its own firmware's SERIAL2)")
        lo, hi = policy_n_range(self.policy)
        if not lo <= self.n_uavs <= hi:
            raise ValueError(f"n_uavs must be in {lo}..{hi} (the range the policy {self.policy} was trained for), "
                             f"got {self.n_uavs}")
        if self.radio_profile:
            get_profile(self.radio_profile)  # ValueError naming the known ones
        if self.agents_per_process < 0:
            raise ValueError(f"agents_per_process must be >= 0 (0: automatic), got {self.agents_per_process}")
        for f in self.faults:
            name, _, at = f.partition("@")
            valid = (name in ("sitl", "shim") and self.firmware == "none") or name == "shim" or any(
                name.startswith(p) and name[len(p):].isdigit() and int(name[len(p):]) < self.n_uavs
                for p in ("agent",) + (("fw",) if self.firmware != "none" else ()))
            try:
                float(at)
            except ValueError:
                valid = False
            if not valid:
                raise ValueError(f"fault {f!r}: expected NAME@SECONDS with NAME agent0..agent{self.n_uavs - 1}, "
                                 + ("fw0..fw{}, shim".format(self.n_uavs - 1) if self.firmware != "none"
                                    else "shim or sitl"))

    @property
    def uav_groups(self) -> list[list[int]]:
        """The UAV indices of each agent process, in order (UAV 0, the leader, in the first)."""
        if self.firmware != "none":
            return [[i] for i in range(self.n_uavs)]
        k = self.agents_per_process or default_agents_per_process(
            self.n_uavs, clock=self.clock, agent_faults=any(n.startswith("agent") for n, _ in self.fault_plan))
        return [list(range(i, min(i + k, self.n_uavs))) for i in range(0, self.n_uavs, k)]

    @property
    def fault_plan(self) -> list[tuple[str, float]]:
        return [(f.partition("@")[0], float(f.partition("@")[2])) for f in self.faults]

    @property
    def policy(self) -> str:
        if self.policy_path:
            return self.policy_path
        return "models/policy_decaf.pt" if self.scheme == "none" else "models/policy_semanticbc.pt"


def usable_cores() -> int:
    """The CPUs this process may run on (a container's or taskset's share, not the machine's)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def default_agents_per_process(n_uavs: int, cores: int | None = None, *, clock: str = "realtime",
                               agent_faults: bool = False) -> int:
    """UAVs per agent process.

    - ``agent_faults`` (a --kill that names an agent): one each, so that killing agentN
      kills UAV N alone.
    - Lockstep: ceil(N / cores) UAVs per process (one process per core where the cores
      divide N; fewer where they do not, the busiest process carrying the same count).
      Simulated time waits for the slowest agent of every step, and a host's agents share
      one interpreter lock, so a step takes the work of the busiest process; with no more
      processes than cores none waits for a core. On this 2-core
      machine (bench/bench_stack.py --only lockstep, session 10, 2-5 runs each): N = 4
      3.2-4.2x real time with one UAV per process, 3.7-4.6x so; N = 8 2.0-2.5x, 2.8-3.4x;
      N = 16 1.6x (2 per process), 1.7-2.1x.
    - Real time: one each up to 8 UAVs (the layout of a real swarm, one companion computer
      per UAV), else max(cores, N / 8) processes: every core used, a host's UAVs at most 8 (8
      steps of ~5.5 ms CPU fit a 100 ms period with room), and the ~250 MB of torch and
      weights each process loads paid as few times as that allows. At N = 16 on 2 cores
      (`swarm-launch -n 16 --seed 2 --clock realtime --agents-per-process K`, three runs each
      over sessions 8 and 10) hosts of 8 missed 1.51 / 0.87 / 2.00 % of control steps with
      30-32 MB per UAV; the earlier default, 8 processes of 2, missed 1.08 / 2.40 / 2.44 % with
      112 MB per UAV.
    """
    cores = cores or usable_cores()
    if agent_faults:
        return 1
    if clock == "lockstep":
        return -(-n_uavs // cores)
    if n_uavs <= 8:
        return 1
    return -(-n_uavs // max(cores, -(-n_uavs // 8)))


def policy_n_range(policy_path: str) -> tuple[int, int]:
    """The swarm sizes a policy was trained for, from its manifest (no torch needed); the
    shipped policies' 4..16 when the manifest cannot be read (the agent checks again)."""
    from .config import resolve_model_path
    from ..policy.model import PolicyConfig

    pt = Path(resolve_model_path(policy_path))
    try:
        manifest = json.loads(pt.with_suffix(".manifest.json").read_text())
        pc = manifest["config"]["policy"]
        return int(pc.get("n_uavs_min", PolicyConfig.n_uavs_min)), int(pc.get("n_uavs_max", PolicyConfig.n_uavs_max))
    except (OSError, ValueError, KeyError, TypeError):
        return PolicyConfig.n_uavs_min, PolicyConfig.n_uavs_max


def process_keys(key: bytes | None, mode: str, n_uavs: int):
    """What each child of a run holds: ``keys('shim')``, ``keys('sitl')``, ``keys([uav, ...])``
    (an agent or agent host). Under one run key every child holds it; under per-vehicle keys
    (comms.radio.signing) the shim holds every UAV's radio key, the simulator every autopilot
    key (it plays all the autopilots), an agent process the two keys of each UAV it flies."""
    def keys(who):
        if key is None:
            return None
        if mode == "run":
            return key
        if who == "shim":
            return Keyring.per_vehicle(key, range(n_uavs), links=("radio",))
        if who == "sitl":
            return Keyring.per_vehicle(key, range(n_uavs), links=("autopilot",))
        return Keyring.per_vehicle(key, who)
    if mode not in ("run", "per-vehicle"):
        raise ValueError(f"keys must be 'run' or 'per-vehicle', got {mode!r}")
    return keys




def _companion_parm() -> Path | None:
    """The GUIDED settings the agents' acceleration setpoints need on ArduCopter
    (sitl/params/companion_accel.parm); $SWARM_ARDUPILOT_EXTRA_PARM names another file, empty: none."""
    env = os.environ.get("SWARM_ARDUPILOT_EXTRA_PARM")
    if env is not None:
        return Path(env) if env else None
    from sitl.firmware_launch import COMPANION_PARM
    return COMPANION_PARM


def _px4_dir(path: str, run: Path) -> Path:
    """A PX4 SITL folder (bin/px4, etc/), or its tarball unpacked (into the usual cache)."""
    from sitl.px4_launch import find_px4
    found = find_px4(source=path)
    if isinstance(found, str):
        raise RuntimeError(f"--firmware-path {path}: {found}")
    return found


def _start_firmware(cfg: LaunchConfig, run: Path, keys, progress: bool):
    """N real ArduCopter SITL firmwares over our world (sitl.firmware_launch), their EKFs ready;
    the world's sensors for the agents on a block of UDP ports. Stops them all if it fails."""
    import os

    from sitl.firmware_launch import start_firmware_swarm
    from sitl.ports import free_port_block
    from sitl.world import start_positions

    s0 = free_port_block(cfg.n_uavs)
    sensors = ("--sensors-port0", str(s0))
    try:
        if cfg.firmware == "px4":
            from sitl.px4_launch import start_px4_swarm
            fw = start_px4_swarm(run / "firmware", cfg.n_uavs, scenario=cfg.scenario, seed=cfg.seed,
                                 px4_dir=_px4_dir(cfg.firmware_path, run) if cfg.firmware_path else None,
                                 backend_args=sensors, backend_key=keys)
        else:
            exe = parm = None
            if cfg.firmware_path:
                exe = Path(cfg.firmware_path)
                parm = Path(os.environ.get("SWARM_ARDUPILOT_PARM", exe.parent / "copter.parm"))
                if not exe.is_file() or not parm.is_file():
                    raise RuntimeError(f"--firmware-path {exe}: need the arducopter binary and copter.parm beside "
                                       "it (or $SWARM_ARDUPILOT_PARM)")
            fw = start_firmware_swarm(run / "firmware", cfg.n_uavs, scenario=cfg.scenario, seed=cfg.seed, exe=exe,
                                      copter_parm=parm, backend_args=sensors, extra_parm=_companion_parm(),
                                      backend_key=keys)
    except (FileNotFoundError, ValueError) as e:
        raise RuntimeError(f"--firmware {cfg.firmware}: {e}") from None
    fw.sensors_port0 = s0
    fw.starts_ne_m = start_positions(scenario_by_name(cfg.scenario), cfg.n_uavs)
    if progress:
        what = ("PX4", "~6 s") if cfg.firmware == "px4" else ("ArduCopter", "~40 s")
        print(f"swarm-launch: {cfg.n_uavs} real {what[0]} firmwares booting over our world "
              f"(their estimators are ready after {what[1]}; run folder {run / 'firmware'})", flush=True)
    try:
        fw.ready_wall_s = fw.wait_ready(timeout_s=cfg.startup_timeout_s)
    except TimeoutError as e:
        fw.close()
        raise RuntimeError(str(e)) from None
    except BaseException:
        fw.close()
        raise
    return fw


def launch(cfg: LaunchConfig, *, progress: bool = True) -> dict:
    py = sys.executable
    run = Path(cfg.out_dir or f"runs/{time.strftime('%Y%m%d-%H%M%S')}_{cfg.scenario}_n{cfg.n_uavs}_{cfg.scheme}")
    for sub in ("logs", "agents", "rrd"):
        (run / sub).mkdir(parents=True, exist_ok=True)
    for stale in [run / "shim_stats.jsonl", run / "truth.jsonl", run / "run.rrd", *(run / "rrd").glob("*.rrd"),
                  *(run / "agents").glob("*.jsonl")]:
        stale.unlink(missing_ok=True)  # a reused --out folder must not mix two runs
    rec_id = str(uuid.uuid4())
    # a fresh key per run (or the given one): only in memory and in the children's pipes
    key = (load_key(cfg.signing_key_file) if cfg.signing_key_file else new_key()) if cfg.signing else None
    keys = process_keys(key, cfg.keys, cfg.n_uavs)
    (run / "config.json").write_text(json.dumps({**asdict(cfg), "policy": cfg.policy, "recording_id": rec_id,
                                                 "signing": key is not None}, indent=2))
    scen = scenario_by_name(cfg.scenario)
    world = generate_worlds(scen, 1, np.random.default_rng(cfg.seed), n_uavs=cfg.n_uavs)  # the sim's draw
    env = EnvConfig()
    mission = Mission(world.target_ne_m[0], env.formation_spacing_m, env.success_radius_m, env.formation_tolerance_m,
                      cfg.n_uavs, scen.altitude_m)
    logger = None
    if cfg.rerun:
        from viz.rerun_log import RunLogger
        logger = RunLogger(recording_id=rec_id, process="launcher", path=run / "rrd" / "launcher.rrd",
                           n_uavs=cfg.n_uavs, arena_north_m=scen.arena_north_m, arena_east_m=scen.arena_east_m)
        obs, rad = world.obstacles(0)
        logger.world(obstacle_ne_m=obs, obstacle_radius_m=rad, target_ne_m=world.target_ne_m[0],
                     altitude_m=scen.altitude_m, arena_north_m=scen.arena_north_m, arena_east_m=scen.arena_east_m,
                     target_template_ne_m=template_ne_m(cfg.n_uavs, env.formation_spacing_m))
        logger.time(0.0)
        logger.text("run/events", f"run started: N={cfg.n_uavs} {cfg.scenario} seed {cfg.seed}, scheme {cfg.scheme}; "
                                  "the swarm takes off, the mission clock starts once every UAV is at altitude")
    kids = Children(run / "logs")
    firmware, firmware_exit = None, None  # --firmware: the FirmwareSwarm (sitl.firmware_launch)
    truth = run / "truth.jsonl"
    reason, crashed = "timeout", None
    killed: list[dict] = []
    groups = cfg.uav_groups
    proc_of: dict[int, str] = {}
    """UAV index -> the name of the process that flies it."""
    uavs_of: dict[str, list[int]] = {}
    t_wall0 = time.monotonic()
    profile, profile_why = None, None
    try:
        shim_cmd = [py, "-m", "comms.radio.shim", "--port", str(cfg.shim_port), "--seed", str(cfg.seed),
                    "--set", f"channel.kind={cfg.channel}", "--set", f"snr.snr_db={cfg.snr_db}",
                    "--stats-jsonl", str(run / "shim_stats.jsonl"), "--clock", "sim", "--n-uavs", str(cfg.n_uavs)]
        profile, profile_why = ((get_profile(cfg.radio_profile), f"radio profile {cfg.radio_profile} (--radio-profile)")
                                if cfg.radio_profile else choose_profile(cfg.n_uavs))
        if progress:
            print(f"swarm-launch: {profile_why}", flush=True)
        for k, v in shim_overrides(profile).items():
            shim_cmd += ["--set", f"{k}={json.dumps(v)}"]
        for kv in cfg.extra_shim:
            shim_cmd += ["--set", kv]
        first = kids.start("shim", shim_cmd, capture_first_line=True, key=keys("shim"))
        if not first or "listening on" not in first:
            raise RuntimeError(f"the radio shim did not start: {first!r} {kids.tail('shim')}")
        shim_addr = first.strip().rsplit(" ", 1)[-1]
        if cfg.firmware != "none":
            firmware = _start_firmware(cfg, run, keys("sitl"), progress)
            truth = firmware.truth_log
        else:
            sim_first = kids.start("sitl", [py, "-m", "sitl", "-n", str(cfg.n_uavs), "--scenario", cfg.scenario, "--seed",
                                            str(cfg.seed), "--flavour", cfg.flavour, "--clock", cfg.clock, "--base-port",
                                            str(cfg.base_port), "--truth-log", str(truth), "--summary",
                                            str(run / "sitl_summary.json"), "--quiet",
                                            # a short estimator start-up: the agents wait for it, the mission need not
                                            "--estimator-delay", str(ESTIMATOR_DELAY_S)]
                                   + (["--sysid-enforce"] if cfg.flavour == "ardupilot" else []),
                                   capture_first_line=True, key=keys("sitl"))
            if not sim_first or not sim_first.startswith("sitl:"):
                raise RuntimeError(f"the simulator did not start: {sim_first!r} {kids.tail('sitl')}")
        time.sleep(0.3)
        for uavs in groups:
            if len(uavs) == 1:
                i = uavs[0]
                name = f"agent{i}"
                cmd = [py, "-m", "autonomy.flight.cli", "--role", "leader" if i == 0 else "follower", "--uav", str(i)]
                if firmware is not None:  # companion mode on SERIAL2, the world's sensors on their own link
                    v = firmware.vehicles[i]
                    link = v.companion_link() if cfg.firmware == "px4" else v.link(2)
                    cmd += ["--autopilot", link, "--sensors", f"udpout:127.0.0.1:{firmware.sensors_port0 + i}",
                            "--local-origin=%g,%g" % tuple(firmware.starts_ne_m[i]), "--no-autopilot-signing"]
                    if cfg.firmware == "ardupilot":  # the agents look ahead by the firmware's lag
                        cmd += ["--actuator-lag", str(ARDUPILOT_ACTUATOR_LAG_S), "--lag-scope", cfg.lag_scope]
                else:
                    cmd += ["--autopilot", f"udpout:127.0.0.1:{cfg.base_port + i}"]
                if cfg.rerun:
                    cmd += ["--rrd", str(run / "rrd" / f"agent{i}.rrd")]
            else:
                name = f"host{uavs[0]}"
                cmd = [py, "-m", "autonomy.flight.host", "--uavs", ",".join(map(str, uavs)),
                       "--autopilot", "udpout:127.0.0.1:{port}", "--port-base", str(cfg.base_port)]
                if cfg.rerun:
                    cmd += ["--rrd", str(run / "rrd" / f"{name}.rrd")]
            cmd += ["--n-uavs", str(cfg.n_uavs),
                    "--radio", shim_addr, "--scheme", cfg.scheme, "--digital-scheme", cfg.digital_scheme,
                    "--target", "%g,%g" % tuple(world.target_ne_m[0]), "--altitude", str(scen.altitude_m),
                    "--policy", resolve_model_path(cfg.policy), "--codec", resolve_model_path(cfg.codec_path),
                    "--detector", resolve_model_path(cfg.detector_path),
                    "--receiver", cfg.channel, "--log-dir", str(run / "agents")]
            if cfg.rerun:
                cmd += ["--recording-id", rec_id]
            if profile.name != "sik":  # the agents' own automatic rate is the 57.6 kbit/s SiK budget's
                cmd += ["--state-rate", "%g" % profile_state_rate(profile, cfg.n_uavs)[0]]
            if not cfg.shield:
                cmd += ["--no-shield"]
            if cfg.log_observations:
                cmd += ["--log-obs"]
            # the arena is the geofence: leaving it counts as a collision (one token with '=': the
            # value starts with '-', which a parser could take for an option)
            cmd += ["--geofence=%g,%g,%g,%g" % (*scen.arena_north_m, *scen.arena_east_m)]
            kids.start(name, cmd, key=keys(uavs))
            proc_of.update({u: name for u in uavs})
        uavs_of = {name: sorted(u for u, p in proc_of.items() if p == name) for name in set(proc_of.values())}
        # follow the mission
        pos_in_file = 0
        last_print = 0.0
        pending_faults = cfg.fault_plan
        while True:
            dead = [(n, c) for n, c in kids.dead() if n not in {k["process"] for k in killed}]
            if dead:
                name, code = dead[0]
                reason, crashed = "child died", {"process": name, "exit_code": code, "log_tail": kids.tail(name),
                                                 "uavs": uavs_of.get(name, [])}
                break
            if time.monotonic() - t_wall0 > cfg.wall_timeout_s:
                reason = "wall timeout"
                break
            rows = []
            if truth.exists():
                with open(truth) as f:
                    f.seek(pos_in_file)
                    chunk = f.read()
                    cut = chunk.rfind("\n") + 1
                    pos_in_file += cut
                    rows = [json.loads(x) for x in chunk[:cut].splitlines() if x.strip()]
            for k, row in enumerate(rows):
                mission.feed(row)
                if logger is not None and (k % 5 == 0 or k == len(rows) - 1):
                    logger.time(row["t_s"])
                    pos = np.asarray(row["pos_ned_m"])
                    logger.vehicles(pos, np.asarray(row["vel_ned_m_s"]))
                    logger.formation(template_ne_m(cfg.n_uavs, env.formation_spacing_m), pos[:, :2].mean(0),
                                     scen.altitude_m)
                    logger.mission(mission)
            t_sim = mission.last_row["t_s"] if mission.last_row else 0.0
            for name, at in list(pending_faults):
                if mission.started_s is not None and t_sim - mission.started_s >= at:
                    pending_faults.remove((name, at))
                    if name.startswith("fw"):  # a firmware dies: its UAV is lost, and its agent with it
                        u = int(name[2:])
                        firmware.vehicles[u].proc.kill()
                        firmware.vehicles[u].proc.wait()
                        mission.leave(u, t_sim, "lost")
                        name = f"agent{u}"
                        print(f"swarm-launch: fault injected: killed UAV {u}'s firmware at t_sim {t_sim:.1f} s",
                              flush=True)
                    # agentN: the process that flies UAV N (with several per process, all of them)
                    proc = proc_of[int(name[5:])] if name.startswith("agent") else name
                    if proc in {k["process"] for k in killed}:
                        continue
                    kids.procs[proc].kill()
                    kids.procs[proc].wait()
                    killed.append({"process": proc, "t_s": round(t_sim, 2), "uavs": uavs_of.get(proc, [])})
                    lost = f" (UAVs {', '.join(map(str, uavs_of[proc]))})" if proc in uavs_of else ""
                    print(f"swarm-launch: fault injected: killed {proc}{lost} at t_sim {t_sim:.1f} s", flush=True)
            if mission.success_s is not None:
                # a mission with any contact is not a success: it reached the target with contacts
                reason = "reached with contacts" if mission.collisions else "success"
                break
            if cfg.end_on_collision and mission.collisions:
                reason = "collision"
                break
            if mission.started_s is not None and t_sim - mission.started_s >= cfg.timeout_s:
                reason = "timeout"
                break
            if mission.started_s is None and time.monotonic() - t_wall0 > cfg.startup_timeout_s:
                reason = "startup timeout"  # the swarm never got airborne
                break
            if progress and time.monotonic() - last_print > 2.0:
                last_print = time.monotonic()
                fe = mission.formation_error_m[-1] if mission.formation_error_m else float("nan")
                cd = mission.centroid_distance_m[-1] if mission.centroid_distance_m else float("nan")
                print(f"swarm-launch: t_sim {t_sim:6.1f} s  to target {cd:5.2f} m  formation error {fe:4.2f} m  "
                      f"collisions {len(mission.collisions)}", flush=True)
            time.sleep(0.1)
    except KeyboardInterrupt:
        reason = "interrupted"
    finally:
        agents = [n for n in kids.procs if n.startswith(("agent", "host"))]
        kids.stop(agents)
        kids.stop([n for n in kids.procs if n not in agents])
        if firmware is not None:
            firmware_exit = firmware.close()
        if logger is not None:
            logger.text("run/events", f"run ended: {reason}", level="INFO" if reason == "success" else "WARN")
            logger.close()
    wall = time.monotonic() - t_wall0
    sim_summary = json.loads((run / "sitl_summary.json").read_text()) if (run / "sitl_summary.json").exists() else {}
    agent_files = sorted((run / "agents").glob("agent_*.jsonl"))
    agent_summaries = read_agent_summaries(agent_files)
    shim_last = {}
    if (run / "shim_stats.jsonl").exists():
        lines = (run / "shim_stats.jsonl").read_text().splitlines()
        shim_last = json.loads(lines[-1]) if lines else {}
    obs, _ = world.obstacles(0)
    t_end = mission.last_row["t_s"] if mission.last_row else 0.0
    summary = {
        "result": reason, "success": reason == "success",
        "time_to_target_s": round(mission.success_s - (mission.started_s or 0.0), 2) if mission.success_s else None,
        "t_sim_s": round(t_end, 2), "wall_s": round(wall, 2), "sim_s_per_wall_s": round(t_end / max(wall, 1e-9), 2),
        "collisions": len(mission.collisions), "collision_events": mission.collisions[:20],
        "collisions_by_kind": {k: sim_summary.get(f"collisions_{k}") for k in ("obstacle", "uav", "bounds")},
        "min_separation_m": round(mission.min_separation_m, 3) if np.isfinite(mission.min_separation_m) else None,
        "closest_to_target_m": round(min(mission.centroid_distance_m), 3) if mission.centroid_distance_m else None,
        "formation_error_final_m": round(mission.formation_error_m[-1], 3) if mission.formation_error_m else None,
        "formation_error_mean_m": round(float(np.mean(mission.formation_error_m)), 3) if mission.formation_error_m else None,
        **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in map_error(
            agent_files, obs, covered_obstacles(np.array(mission.leader_ne_m), obs,
                                                world.config.altitude_m * float(np.tan(0.5 * CameraModel().hfov_rad)))
            if cfg.scheme != "none" else None).items()},
        "reached_target": mission.success_s is not None,
        **agent_figures(agent_summaries, cfg.n_uavs),
        "agents_per_process": max(len(g) for g in groups), "agent_processes": len(groups),
        "lost_uavs": sorted(({u for k in killed for u in k.get("uavs", [])}
                             | set(crashed.get("uavs", []) if crashed else [])) - set(mission.taken_over)),
        "taken_over": [mission.taken_over[u] for u in sorted(mission.taken_over)],
        "shim": shim_last.get("totals", shim_last) if shim_last else None,
        "sitl": {k: sim_summary.get(k) for k in ("steps", "lockstep_stalls", "bad_datagrams", "camera_frames",
                                                 "ticks", "late_ticks", "telemetry_ticks", "late_telemetry_ticks",
                                                 "tick_lateness", "telemetry_lateness", "control_steps",
                                                 "cpu_s", "wall_s")},
        "mission_started_s": mission.started_s,
        "crashed": crashed,
        "faults_injected": killed,
        "sitl_vehicles": [{k: v.get(k) for k in ("sysid", "mode", "armed", "failsafe_brake", "failsafe_land", "collided")}
                          for v in sim_summary.get("vehicles", [])],
        "firmware": None if firmware is None else {"kind": cfg.firmware, "exit": firmware_exit,
                                                   "ready_wall_s": firmware.ready_wall_s},
        "run_dir": str(run), "recording_id": rec_id,
        "scheme": cfg.scheme, "n_uavs": cfg.n_uavs, "scenario": cfg.scenario, "seed": cfg.seed,
        "channel": cfg.channel, "snr_db": cfg.snr_db,
        "radio_profile": profile.name if profile else None, "radio_profile_reason": profile_why,
    }
    (run / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def parse_args(argv: list[str] | None = None) -> LaunchConfig:
    return cli_from_dataclass(LaunchConfig, argv, prog="swarm-launch", description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    try:
        if cfg.signing_key_file:
            load_key(cfg.signing_key_file)
        scenario_by_name(cfg.scenario)
        for path in (cfg.policy, cfg.detector_path) + ((cfg.codec_path,) if cfg.scheme == "semantic" else ()):
            if not Path(resolve_model_path(path)).exists():
                raise ValueError(f"model file {path} is missing (restore it from git, or train it: see README)")
    except (KeyError_, ValueError) as e:
        print(f"swarm-launch: error: {e}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        summary = launch(cfg)
    except RuntimeError as e:
        print(f"swarm-launch: error: {e}", file=sys.stderr)
        return 1
    print(format_summary(summary))
    if summary["crashed"]:
        c = summary["crashed"]
        print(f"swarm-launch: {c['process']} died with exit code {c['exit_code']}; last lines of its log:\n"
              f"{c['log_tail']}", file=sys.stderr)
        return 1
    return 0 if summary["success"] else 3


if __name__ == "__main__":
    sys.exit(main())
