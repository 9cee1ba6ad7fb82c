"""``python -m sitl`` / ``sitl``: run the MAVLink swarm simulator."""

from __future__ import annotations

import argparse
import json
import signal
import sys

from comms.radio.signing import KeyError_, load_key

from .dynamics import AIRFRAMES
from .flavours import FLAVOURS
from .server import CLOCKS, ServerConfig, SimServer
from .world import SCENARIOS, ScenarioError, scenario_by_name


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl", description="Lightweight multirotor swarm simulator speaking MAVLink 2 like ArduPilot or PX4. "
        "Vehicle i (system id i+1, component 1) listens on UDP base-port+i and answers every peer that sends to it "
        "(connect with pymavlink 'udpout:127.0.0.1:PORT').",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = ServerConfig()
    p.add_argument("-n", "--vehicles", type=int, default=d.n_vehicles, help="number of vehicles")
    p.add_argument("--scenario", default=d.scenario, help=f"one of {sorted(SCENARIOS)} or a .toml/.json file")
    p.add_argument("--seed", type=int, default=d.seed, help="world and noise seed")
    p.add_argument("--flavour", choices=sorted(FLAVOURS), default=d.flavour, help="autopilot to imitate")
    p.add_argument("--host", default=d.host, help="address to bind")
    p.add_argument("--base-port", type=int, default=d.base_port, help="UDP port of vehicle 1")
    p.add_argument("--clock", choices=CLOCKS, default=d.clock, help="realtime, or lockstep with the controllers")
    p.add_argument("--speedup", type=float, default=d.speedup, help="realtime clock: simulated s per wall s")
    p.add_argument("--physics-hz", type=float, default=d.physics_hz, help="physics rate (simulated Hz)")
    p.add_argument("--lockstep-period", type=float, default=d.lockstep_period_s, help="lockstep: simulated s per step")
    p.add_argument("--lockstep-timeout", type=float, default=d.lockstep_timeout_s,
                   help="lockstep: wall s to wait for a silent controller")
    p.add_argument("--telemetry-hz", type=float, default=d.telemetry_hz, help="LOCAL_POSITION_NED/ATTITUDE rate")
    p.add_argument("--estimator-delay", type=float, default=None,
                   help="simulated s until the position estimate is ready (LOCAL_POSITION_NED, GPS health, "
                        "arming); default: the flavour's realistic figure (ardupilot 40, px4 5)")
    p.add_argument("--camera-hz", type=float, default=d.camera_hz, help="camera frames to the leader, per sim s")
    p.add_argument("--camera-vehicle", type=int, default=d.camera_vehicle, help="index of the camera vehicle, -1 none")
    p.add_argument("--airframe", choices=sorted(AIRFRAMES), default=d.airframe)
    p.add_argument("--setpoint-timeout", type=float, default=d.setpoint_timeout_s, help="s: brake and hold after")
    p.add_argument("--link-timeout", type=float, default=d.link_timeout_s, help="s of link silence: land after")
    p.add_argument("--wind-gust", type=float, default=d.wind_gust_std_m_s, help="gust std, m/s")
    p.add_argument("--proximity-range", type=float, default=d.proximity_range_m,
                   help="range of the simulated 360-degree proximity sensor (OBSTACLE_DISTANCE), m; 0 = off")
    p.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    p.add_argument("--truth-log", default="", help="write ground truth as JSON lines to this file")
    p.add_argument("--summary", default="", help="write a JSON summary here on exit")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.add_argument("--signing-key", default="", metavar="FILE",
                   help="MAVLink 2 signing key (64 hex digits or 32 bytes; /dev/fd/N for an inherited pipe): vehicles "
                        "sign all they send and act only on correctly signed, fresh frames")
    p.add_argument("--sysid-enforce", action="store_true",
                   help="ArduPilot flavour: SYSID_ENFORCE=1, obey only --gcs-sysid and the vehicle's own system id")
    p.add_argument("--gcs-sysid", type=int, default=d.gcs_sysid, help="ArduPilot flavour: SYSID_MYGCS")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        scenario_by_name(a.scenario)
        key = load_key(a.signing_key) if a.signing_key else None
        cfg = ServerConfig(signing_key=key, sysid_enforce=a.sysid_enforce, gcs_sysid=a.gcs_sysid,
                           n_vehicles=a.vehicles, scenario=a.scenario, seed=a.seed, flavour=a.flavour, host=a.host,
                           base_port=a.base_port, clock=a.clock, speedup=a.speedup, physics_hz=a.physics_hz,
                           lockstep_period_s=a.lockstep_period, lockstep_timeout_s=a.lockstep_timeout,
                           telemetry_hz=a.telemetry_hz, camera_hz=a.camera_hz, camera_vehicle=a.camera_vehicle,
                           airframe=a.airframe, setpoint_timeout_s=a.setpoint_timeout, link_timeout_s=a.link_timeout,
                           wind_gust_std_m_s=a.wind_gust, proximity_range_m=a.proximity_range,
                           truth_log=a.truth_log, estimator_delay_s=a.estimator_delay)
        server = SimServer(cfg)
    except (ScenarioError, KeyError_, ValueError, OSError) as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    stopping = {"flag": False}

    def on_signal(signum, _frame):
        stopping["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"sitl: {cfg.n_vehicles} {cfg.flavour} vehicles, scenario {server.scenario.name!r}, seed {cfg.seed}, "
          f"clock {cfg.clock}, signing {'on' if key else 'off'}"
          + (f", SYSID_ENFORCE on (SYSID_MYGCS {cfg.gcs_sysid})" if cfg.sysid_enforce else ""), flush=True)
    for i, port in enumerate(server.ports):
        print(f"sitl: vehicle {i + 1}: udp {cfg.host}:{port}" + ("  (camera)" if i == cfg.camera_vehicle else ""),
              flush=True)
    print("sitl: ready", flush=True)
    status = None if a.quiet else (lambda s: print(s.status_line(), flush=True))
    try:
        server.run(duration_s=a.duration, stop=lambda: stopping["flag"], status=status)
    finally:
        summary = server.summary()
        server.close()
        if a.summary:
            with open(a.summary, "w") as f:
                json.dump(summary, f, indent=2, allow_nan=False)
        print("sitl: stopped at t_sim %.2f s, %d steps, %d bad datagrams" % (
            summary["t_sim_s"], summary["steps"], summary["bad_datagrams"]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
