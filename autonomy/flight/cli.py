"""The ``swarm-agent`` command line: its flags, the AgentConfig they make, and the entry point.

One flag per AgentConfig field; ``swarm-host`` (autonomy.flight.host) takes the same flags
and makes one config per UAV with :func:`config_from_args`.
"""

from __future__ import annotations

import math

from comms.radio.signing import KeyError_, load_key

from .config import ROLES, SCHEMES, SETPOINTS, AgentConfig, AgentError

__all__ = ["build_parser", "config_from_args", "construct", "main", "rerun_hooks"]


def build_parser():
    import argparse
    d = AgentConfig()
    p = argparse.ArgumentParser(
        prog="swarm-agent", description="The autonomy process of one UAV (leader or follower). Talks MAVLink to its "
        "autopilot (the simulator, or a real ArduPilot/PX4 in companion-computer mode) and to the swarm radio.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--role", choices=ROLES, default=d.role)
    p.add_argument("--uav", type=int, default=d.uav_index, help="UAV index (0 = leader); system id = index + 1")
    p.add_argument("--n-uavs", type=int, default=d.n_uavs, help="swarm size")
    p.add_argument("--autopilot", default=d.autopilot,
                   help="pymavlink connection: udpout:HOST:PORT (SITL), udpin:0.0.0.0:14550, tcp:HOST:PORT, /dev/ttyACM0")
    p.add_argument("--baud", type=int, default=d.baud, help="serial baud rate")
    p.add_argument("--radio", default=f"{d.radio_host}:{d.radio_port}", help="swarm radio shim HOST:PORT")
    p.add_argument("--scheme", choices=SCHEMES, default=d.scheme,
                   help="semantic broadcast, digital (HEVC + LDPC + QAM baseline), or none (DecAF)")
    p.add_argument("--digital-scheme", default=d.digital_scheme, help="digital baseline: LDPC rate and QAM order")
    p.add_argument("--channel-uses", type=int, default=d.channel_uses, help="digital baseline: channel uses per image")
    p.add_argument("--target", default="%g,%g" % d.target_ne_m, help="target north,east in metres (local NED)")
    p.add_argument("--altitude", type=float, default=d.altitude_m, help="flight altitude, m")
    p.add_argument("--policy", default=d.policy_path)
    p.add_argument("--codec", default=d.codec_path)
    p.add_argument("--detector", default=d.detector_path)
    p.add_argument("--receiver", default=d.receiver, help="codec decoder to use (its channel kind)")
    p.add_argument("--image-rate", type=float, default=d.image_rate_hz, help="leader: payloads per second")
    p.add_argument("--state-rate", type=float, default=d.state_rate_hz,
                   help="state broadcasts per second (0: the highest of 10/5/2 Hz the radio budget allows for the swarm)")
    p.add_argument("--fallback", type=float, default=d.payload_fallback_s, help="s without payload before local sensing")
    p.add_argument("--no-fallback-policy", action="store_true",
                   help="follower: after --fallback s without a payload keep the policy on local sensing instead of "
                        "flying its manifest's fallback policy (DecAF)")
    p.add_argument("--setpoint", choices=SETPOINTS, default=d.setpoint)
    p.add_argument("--no-shield", action="store_true", help="fly the policy without the collision shield")
    p.add_argument("--geofence", default="", help="n_min,n_max,e_min,e_max (m): walls the shield keeps the vehicle inside")
    p.add_argument("--camera", default=d.camera, help="leader: mavlink, a folder of images, or a cv2 device/file")
    p.add_argument("--heartbeat-timeout", type=float, default=d.heartbeat_timeout_s,
                   help="wall s to wait for the autopilot's first heartbeat")
    p.add_argument("--ready-timeout", type=float, default=d.ready_timeout_s,
                   help="wall s to wait for the position estimate and the pre-arm checks after it")
    p.add_argument("--assemble-timeout", type=float, default=d.assemble_timeout_s,
                   help="s at altitude to wait for the rest of the swarm before flying with whoever is up")
    p.add_argument("--takeoff-timeout", type=float, default=d.takeoff_timeout_s, help="wall s to reach altitude")
    p.add_argument("--log-dir", default="", help="write agent_<uav>.jsonl here")
    p.add_argument("--log-obs", action="store_true", help="also log each step's policy observation vector")
    p.add_argument("--rrd", default="", help="write this process's Rerun recording here")
    p.add_argument("--recording-id", default="", help="Rerun recording id shared by the run's processes")
    p.add_argument("--signing-key", default="", metavar="FILE",
                   help="MAVLink 2 signing key for the autopilot and radio links (64 hex digits or 32 bytes; "
                        "/dev/fd/N for an inherited pipe)")
    return p


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"--radio wants HOST:PORT with a port in 1..65535, got {text!r}")
    return host, int(port)


def config_from_args(a, *, uav: int | None = None, role: str | None = None, autopilot: str | None = None,
                     key: bytes | None = None) -> AgentConfig:
    """An :class:`AgentConfig` from ``build_parser()``'s arguments (``uav``/``role``/``autopilot``
    override theirs: an agent host makes one per UAV; ``key``, the signing key it read once:
    ``/dev/fd/N`` is a pipe that reads only once). Raises ValueError / KeyError_ on bad input."""
    host, port = _host_port(a.radio)
    try:
        tn, te = (float(x) for x in a.target.split(","))
    except ValueError:
        raise ValueError(f"--target wants NORTH,EAST in metres, got {a.target!r}") from None
    if not (math.isfinite(tn) and math.isfinite(te)):
        raise ValueError(f"--target must be finite, got {a.target!r}")
    if key is None:
        key = load_key(a.signing_key) if a.signing_key else None
    return AgentConfig(role=role or a.role, uav_index=a.uav if uav is None else uav, n_uavs=a.n_uavs,
                       autopilot=autopilot or a.autopilot, baud=a.baud,
                       radio_host=host, radio_port=int(port), scheme=a.scheme, digital_scheme=a.digital_scheme,
                       channel_uses=a.channel_uses, target_ne_m=(tn, te),
                       altitude_m=a.altitude, policy_path=a.policy, codec_path=a.codec, detector_path=a.detector,
                       receiver=a.receiver, image_rate_hz=a.image_rate, state_rate_hz=a.state_rate,
                       payload_fallback_s=a.fallback, fallback_policy=not a.no_fallback_policy,
                       setpoint=a.setpoint, shield=not a.no_shield, camera=a.camera, log_observation=a.log_obs,
                       geofence_ne_m=tuple(float(x) for x in a.geofence.split(",")) if a.geofence else None,
                       heartbeat_timeout_s=a.heartbeat_timeout, ready_timeout_s=a.ready_timeout,
                       assemble_timeout_s=a.assemble_timeout, takeoff_timeout_s=a.takeoff_timeout,
                       log_dir=a.log_dir, signing_key=key)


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
    a = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(a)
    except (KeyError_, ValueError) as e:
        print(f"swarm-agent: error: {e}", file=sys.stderr)
        return 2
    hooks = None
    if a.rrd:
        import uuid

        from viz.rerun_log import RunLogger
        logger = RunLogger(recording_id=a.recording_id or str(uuid.uuid4()), process=f"agent{a.uav}", path=a.rrd)
        hooks = rerun_hooks(logger, a.uav, a.altitude)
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
