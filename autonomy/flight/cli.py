"""The ``swarm-agent`` command line: :class:`AgentCli` (an AgentConfig and where to log), parsed
by tyro (``comms.dataclass_config.cli_from_dataclass``), and the entry point.

Each flag is declared once, as the AgentConfig field it fills (its docstring the help);
``swarm-host`` (autonomy.flight.host) takes the same flags and makes one config per UAV.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from comms.dataclass_config import cli_from_dataclass

from .config import AgentConfig, AgentError

__all__ = ["AgentCli", "construct", "main", "parse_args", "rerun_hooks"]

DESCRIPTION = ("The autonomy process of one UAV (leader or follower). Talks MAVLink to its autopilot (the "
               "simulator, or a real ArduPilot/PX4 in companion-computer mode) and to the swarm radio.")


@dataclass(frozen=True)
class AgentCli:
    agent: AgentConfig = field(default_factory=AgentConfig)
    rrd: str = ""
    """Write this process's Rerun recording here."""
    recording_id: str = ""
    """Rerun recording id shared by the run's processes (empty: a new one)."""


def parse_args(argv: list[str] | None = None) -> AgentCli:
    return cli_from_dataclass(AgentCli, argv, prog="swarm-agent", description=DESCRIPTION)


def rerun_hooks(logger, uav: int, altitude_m: float):
    from viz.agent_hooks import RerunAgentHooks  # entry points: the only places that wire Rerun in
    return RerunAgentHooks(logger, uav=uav, altitude_m=altitude_m)


def construct(prog: str, make):
    """``make()`` (an agent or a host, which load the models), or None once the reason it
    cannot fly is printed: a bad configuration, or a model file that is missing or fails its check."""
    import sys

    from comms.codec.weights import WeightsError
    try:
        return make()
    except AgentError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
    except (WeightsError, FileNotFoundError, ValueError) as e:
        print(f"{prog}: error: cannot load a model: {e}", file=sys.stderr)
    return None


def main(argv: list[str] | None = None) -> int:
    import sys
    a = parse_args(argv)
    cfg = a.agent
    hooks = None
    if a.rrd:
        import uuid

        from viz.rerun_log import RunLogger
        logger = RunLogger(recording_id=a.recording_id or str(uuid.uuid4()), process=f"agent{cfg.uav_index}", path=a.rrd)
        hooks = rerun_hooks(logger, cfg.uav_index, cfg.altitude_m)
    from .agent import Agent
    agent = construct("swarm-agent", lambda: Agent(cfg, hooks=hooks))
    if agent is None:
        return 2
    try:
        return agent.run()
    except AgentError as e:
        print(f"swarm-agent: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
