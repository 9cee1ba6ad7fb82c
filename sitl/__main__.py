"""``python -m sitl`` / ``sitl``: run the MAVLink swarm simulator."""

from __future__ import annotations

import json
import signal
import sys
from dataclasses import dataclass, field

from comms.dataclass_config import cli_from_dataclass

from .server import ServerConfig, SimServer
from .world import ScenarioError, scenario_by_name


@dataclass(frozen=True)
class SitlCli:
    server: ServerConfig = field(default_factory=ServerConfig)
    duration: float | None = None
    """Stop after this many simulated seconds (None: run until SIGINT/SIGTERM)."""
    summary: str = ""
    """Write a JSON summary here on exit."""
    quiet: bool = False
    """No status line."""


def parse_args(argv: list[str] | None = None) -> SitlCli:
    return cli_from_dataclass(SitlCli, argv, prog="sitl", description=(
        "Lightweight multirotor swarm simulator speaking MAVLink 2 like ArduPilot or PX4. Vehicle i (system id "
        "i+1, component 1) listens on UDP base-port+i and answers every peer that sends to it (connect with "
        "pymavlink 'udpout:127.0.0.1:PORT')."))


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    cfg = a.server
    key = cfg.signing_key
    try:
        scenario_by_name(cfg.scenario)
        server = SimServer(cfg)
    except (ScenarioError, ValueError, OSError) as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    stopping = {"flag": False}

    def on_signal(signum, _frame):
        stopping["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"sitl: {cfg.n_vehicles} {cfg.flavour} vehicles, scenario {server.scenario.name!r}, seed {cfg.seed}, "
          f"clock {cfg.clock}, signing {('per-vehicle keys' if key.per_vehicle_keys else 'on') if key else 'off'}"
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
