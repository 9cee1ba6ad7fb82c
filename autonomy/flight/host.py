"""The agent host (``swarm-host``): one process that flies K UAVs.

Each UAV keeps what a ``swarm-agent`` process has — its own MAVLink connection to its own
autopilot (its system id, component 191), its own radio identity, obstacle map, neighbours
and failsafe behaviour — and runs the same :class:`~autonomy.flight.agent.Agent` in a thread
of its own. What the host adds is sharing: the models are loaded once (a per-UAV process
spends most of its ~350 MB on torch and the weights), and the calls that batch run once for
the UAVs that make them in the same moment (:mod:`autonomy.flight.models`): the followers'
decodes of one broadcast image, the detector on those reconstructions; and the control steps
of one telemetry tick run as one pass (:func:`autonomy.flight.control.control_batch`: one
planner call, one observation call and one actor pass for all of them).

Killing the host looks to its vehicles like killing those agents: their links go silent and
their failsafes act. SIGINT/SIGTERM stop every agent the way they stop one (each lands the
vehicle it flies). The exit status is the worst of the agents'.

    swarm-host --uavs 0-3 --n-uavs 8 --autopilot udpout:127.0.0.1:{port} --port-base 15760 ...

``--autopilot`` takes ``{port}`` (``--port-base`` + UAV index) or ``{uav}``, or a
comma-separated list with one connection per UAV; every other flag is ``swarm-agent``'s.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import traceback
from dataclasses import dataclass, field

from comms.dataclass_config import cli_from_dataclass

from .agent import Agent, AgentError
from .cli import construct, rerun_hooks
from .config import AgentConfig
from .control import control_batch, share_route_bank
from .models import MicroBatcher, Models

__all__ = ["AgentHost", "HostCli", "main", "parse_args", "parse_uavs"]

BATCH_WINDOW_S = 0.004
"""How long the first caller of a batched call waits for the host's other agents (s): the
agents of one host get their telemetry in the same tick, so their steps arrive within about
a millisecond of each other; a caller never waits longer than this for a slow one."""


def parse_uavs(text: str) -> list[int]:
    """``"0-3"``, ``"4,5,7"`` or ``"0-3,8"`` -> sorted distinct UAV indices."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--uavs wants indices like 0-3 or 4,5,7; got {text!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"--uavs range {part!r} runs backwards")
        out.update(range(a, b + 1))
    if not out:
        raise ValueError("--uavs names no UAV")
    return sorted(out)


class _SharedLoggerHooks:
    """One agent's Rerun hooks on the host's shared recording: closing them leaves it open."""

    def __init__(self, hooks) -> None:
        self._hooks = hooks

    def __getattr__(self, name):
        return getattr(self._hooks, name)

    def close(self) -> None:  # the host closes the recording once every agent is done
        pass


class AgentHost:
    """K agents in one process, sharing ``models`` (a batching :class:`Models` by default)."""

    def __init__(self, cfgs: list, *, hooks: list | None = None, models: Models | None = None,
                 window_s: float = BATCH_WINDOW_S) -> None:
        if not cfgs:
            raise ValueError("an agent host needs at least one UAV")
        ids = [c.sysid for c in cfgs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"two agents of one host with the same system id: {ids}")
        self.models = models or Models(window_s=window_s if len(cfgs) > 1 else 0.0, expected=self._expected)
        self.agents = [Agent(c, hooks=(hooks[i] if hooks else None), models=self.models) for i, c in enumerate(cfgs)]
        self.steps: MicroBatcher | None = None
        if len(self.agents) > 1:
            # the control steps of one telemetry tick run as one pass (control_batch): the
            # planner, the observation and the actor once for all; the map fields in one bank
            share_route_bank(self.agents)
            self.steps = MicroBatcher(control_batch, window_s=window_s, expected=lambda: self._expected("step"))
            for a in self.agents:
                a.stepper = self.steps
        self.codes: dict[int, int] = {}
        self._flying: set[int] = set()
        self._lock = threading.Lock()

    def _expected(self, kind: str) -> int:
        """How many of the host's agents may take part in a batched call of ``kind`` now: the
        ones still running (a finished agent never calls again); for a decode, its followers."""
        with self._lock:
            live = [a for a in self.agents if a.cfg.uav_index not in self.codes]
        if kind == "decode":
            return max(1, sum(a.cfg.role == "follower" and a.use_payload for a in live))
        return max(1, len(live))

    def stop(self) -> None:
        for a in self.agents:
            a.stop_requested = True

    def _run_one(self, agent: Agent) -> None:
        code = 1
        try:
            code = agent.run()
        except AgentError as e:
            print(f"swarm-host: agent {agent.cfg.uav_index}: error: {e}", file=sys.stderr, flush=True)
            code = 2
        except Exception:  # noqa: BLE001 - one agent's bug must not take the host's other UAVs down
            print(f"swarm-host: agent {agent.cfg.uav_index} failed (it landed its vehicle if it flew it):\n"
                  f"{traceback.format_exc()}", file=sys.stderr, flush=True)
        finally:
            with self._lock:
                self.codes[agent.cfg.uav_index] = code

    def run(self) -> int:
        threads = [threading.Thread(target=self._run_one, args=(a,), name=f"agent{a.cfg.uav_index}", daemon=True)
                   for a in self.agents]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(0.2)  # short joins: the main thread stays free for SIGINT/SIGTERM
        return max(self.codes.values(), default=1)


@dataclass(frozen=True)
class HostCli:
    """``swarm-host``'s flags: the UAVs it flies, where their autopilots are, and the agent's
    flags (one AgentConfig per UAV, the index, role and autopilot set per UAV)."""

    uavs: str
    """The UAV indices this host flies, e.g. 0-3 or 4,5,7 (0 = leader)."""
    agent: AgentConfig = field(default_factory=lambda: AgentConfig(autopilot="udpout:127.0.0.1:{port}"))
    port_base: int = 15760
    """With {port} in --autopilot: UAV i's port is PORT_BASE + i."""
    rrd_dir: str = ""
    """Write this host's Rerun recording here (host<first uav>.rrd)."""
    rrd: str = ""
    """Write this host's Rerun recording to this file instead."""
    recording_id: str = ""
    """Rerun recording id shared by the run's processes (empty: a new one)."""


def parse_args(argv: list[str] | None = None) -> HostCli:
    return cli_from_dataclass(HostCli, argv, prog="swarm-host", description=(
        "The agent host: flies K UAVs in one process, each with its own autopilot link, radio identity, map "
        "and failsafes, sharing the models and batching their calls. --autopilot takes {port} or {uav} (one "
        "connection per UAV), or a comma-separated list of connections."))


def _autopilots(template: str, uavs: list[int], port_base: int) -> list[str]:
    if "," in template:
        conns = [c.strip() for c in template.split(",")]
        if len(conns) != len(uavs):
            raise ValueError(f"--autopilot lists {len(conns)} connections for {len(uavs)} UAVs")
        return conns
    if len(uavs) > 1 and "{port}" not in template and "{uav}" not in template:
        raise ValueError("several UAVs need several autopilots: put {port} or {uav} in --autopilot, or list one "
                         "connection per UAV separated by commas")
    return [template.replace("{port}", str(port_base + u)).replace("{uav}", str(u)) for u in uavs]


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    d = a.agent
    try:
        uavs = parse_uavs(a.uavs)
        conns = _autopilots(d.autopilot, uavs, a.port_base)
        cfgs = [dataclasses.replace(d, uav_index=u, role="leader" if u == 0 else "follower", autopilot=c)
                for u, c in zip(uavs, conns)]
    except ValueError as e:
        print(f"swarm-host: error: {e}", file=sys.stderr)
        return 2
    logger, hooks = None, None
    if a.rrd_dir or a.rrd:
        import uuid
        from pathlib import Path

        from viz.rerun_log import RunLogger
        path = a.rrd or str(Path(a.rrd_dir) / f"host{uavs[0]}.rrd")
        logger = RunLogger(recording_id=a.recording_id or str(uuid.uuid4()), process=f"host{uavs[0]}", path=path)
        hooks = [_SharedLoggerHooks(rerun_hooks(logger, u, d.altitude_m)) for u in uavs]
    host = construct("swarm-host", lambda: AgentHost(cfgs, hooks=hooks))
    if host is None:
        return 2
    signal.signal(signal.SIGTERM, lambda *_: host.stop())
    signal.signal(signal.SIGINT, lambda *_: host.stop())
    print(f"swarm-host: flying UAVs {','.join(map(str, uavs))} ({host.models.loaded} models loaded once)", flush=True)
    try:
        return host.run()
    finally:
        stats = host.models.batch_stats()
        if host.steps is not None:
            stats["control step"] = {"calls": host.steps.calls, "batches": host.steps.rounds}
        if stats:
            print("swarm-host: batched calls " + ", ".join(f"{k} {v['calls']} in {v['batches']} batches"
                                                          for k, v in stats.items()), flush=True)
        if logger is not None:
            logger.close()


if __name__ == "__main__":
    raise SystemExit(main())
