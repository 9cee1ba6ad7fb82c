"""The command lines generated from the config dataclasses (comms.dataclass_config.cli_from_dataclass,
tyro): each flag declared once, as a field; what the docs and the launcher pass still parses."""

from __future__ import annotations

import dataclasses
import re
import shlex
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from autonomy.flight.cli import AgentCli, parse_args as agent_args
from autonomy.flight.config import AgentConfig
from autonomy.flight.host import parse_args as host_args
from autonomy.flight.launcher import LaunchConfig, parse_args as launch_args
from autonomy.policy.mappo import parse_args as train_args
from autonomy.policy.mappo_args import Args
from sitl.__main__ import parse_args as sitl_args
from sitl.server import ServerConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("parse, expected", [
    (lambda: agent_args([]).agent, AgentConfig()), (lambda: launch_args([]), LaunchConfig()),
    (lambda: sitl_args([]).server, ServerConfig()), (lambda: train_args([]), Args()),
])
def test_no_flags_give_the_dataclass_defaults(parse, expected):
    assert parse() == expected


def test_agent_flags_fill_their_fields_in_the_formats_the_docs_show():
    a = agent_args(["--role", "leader", "--uav", "0", "--n-uavs", "6", "--radio", "10.0.0.1:14601",
                    "--target", "-3.5,4", "--geofence=-10,10,-5,5", "--no-shield", "--log-obs",
                    "--fallback", "2.5", "--no-fallback-policy", "--setpoint", "velocity", "--rrd", "x.rrd"])
    c = a.agent
    assert (c.role, c.uav_index, c.n_uavs, c.radio_host, c.radio_port) == ("leader", 0, 6, "10.0.0.1", 14601)
    assert c.target_ne_m == (-3.5, 4.0) and c.geofence_ne_m == (-10.0, 10.0, -5.0, 5.0)
    assert (c.shield, c.log_observation, c.payload_fallback_s, c.fallback_policy, c.setpoint) == \
        (False, True, 2.5, False, "velocity")
    assert a.rrd == "x.rrd"


def test_every_agent_field_is_a_flag_with_its_docstring_as_help():
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.agent", "--help"], capture_output=True, text=True,
                       timeout=60, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.replace("\u2502", " ").split())
    hints = typing.get_type_hints(AgentConfig, include_extras=True)
    for f in dataclasses.fields(AgentConfig):
        renamed = [m.name for m in getattr(hints[f.name], "__metadata__", ()) if getattr(m, "name", None)]
        flag = "--" + (renamed[0] if renamed else f.name.replace("_", "-"))
        assert re.search(re.escape(flag) + r"[ ,]", text), flag
    for words in ("UAV index (0 = leader)", "HOST:PORT", "Collision shield between the policy and the autopilot",
                  "--no-fallback-policy", "Wall s to reach altitude"):
        assert words in text, words


def test_the_readme_companion_command_lines_parse():
    readme = (ROOT / "README.md").read_text()
    lines = re.findall(r"`swarm-agent (--role [^`]+)`", readme)
    assert len(lines) >= 2
    for line in lines:
        cfg = agent_args(shlex.split(line)).agent
        assert cfg.setpoint == "velocity" and cfg.baud == 921600 and cfg.radio_port == 14600


def test_host_takes_the_agent_flags_with_an_autopilot_template_default():
    h = host_args(["--uavs", "0-3", "--n-uavs", "8", "--scheme", "none"])
    assert h.uavs == "0-3" and h.agent.autopilot == "udpout:127.0.0.1:{port}" and h.agent.scheme == "none"
    assert h.port_base == 15760


def test_launcher_repeatable_flags_and_the_short_swarm_size():
    c = launch_args(["-n", "6", "--kill", "agent2@10", "--kill", "shim@20", "--shim-set", "loss=0.1",
                     "--no-rerun", "--no-shield", "--timeout", "40"])
    assert (c.n_uavs, c.faults, c.extra_shim, c.rerun, c.shield, c.timeout_s) == \
        (6, ("agent2@10", "shim@20"), ("loss=0.1",), False, False, 40.0)


def test_sitl_flags_and_its_optional_estimator_delay():
    s = sitl_args(["-n", "3", "--flavour", "px4", "--estimator-delay", "0", "--clock", "lockstep", "--quiet"])
    assert (s.server.n_vehicles, s.server.flavour, s.server.estimator_delay_s, s.server.clock, s.quiet) == \
        (3, "px4", 0.0, "lockstep", True)
    assert sitl_args([]).server.estimator_delay_s is None


def test_policy_train_bools_are_on_off_pairs():
    a = train_args(["--no-planner", "--eval-at-start", "--stages", "bc", "--iters-b", "3"])
    assert (a.planner, a.eval_at_start, a.stages, a.iters_b) == (False, True, "bc", 3)


def test_unknown_flag_is_refused_with_the_flag_it_meant(capsys):
    with pytest.raises(SystemExit) as e:
        agent_args(["--altitud", "5"])
    assert e.value.code == 2
    assert "--altitude" in capsys.readouterr().err


def test_agent_cli_wraps_the_config_and_nothing_is_declared_twice():
    """AgentCli adds only what is not the UAV's config (where to log): its other field is the config."""
    names = [f.name for f in dataclasses.fields(AgentCli)]
    assert names == ["agent", "rrd", "recording_id"]
    assert not set(names) & {f.name for f in dataclasses.fields(AgentConfig)}
