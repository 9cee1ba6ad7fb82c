"""Every config loader is one strict loader backed by dacite (issue 16, item 2).

For each loader: an unknown key is refused with the sorted allowed keys, a JSON/TOML list
fills a tuple field, a wrong type is refused naming the field, a default instance round-trips
through its dict (and JSON), and nested tables are held to the same rules.
"""

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Callable, NamedTuple

import pytest

from autonomy.perception.detector import DetectorConfig
from autonomy.perception.obstacle_map import ObstacleMapConfig
from autonomy.perception.train import TrainConfig as DetectorTrainConfig
from autonomy.perception.train import load_config as load_detector_config
from autonomy.policy.env_config import EnvConfig, EnvConfigError, RewardConfig
from autonomy.policy.geodesic import RouteConfig
from autonomy.policy.model import PolicyConfig
from autonomy.policy.observation import ObservationConfig, ObservationError
from comms.codec.semantic import CodecConfig, ReceiverConfig
from comms.codec.train_config import RunConfig, load_run_config
from comms.codec.train_config import TrainConfig as CodecTrainConfig
from comms.dataclass_config import dataclass_from_mapping
from comms.radio.linkmodel import SnrConfig, config_from_mapping, config_to_mapping
from comms.radio.shim_config import ShimConfig
from experiments.spec import SpecError, load_profile
from sitl.world import ScenarioConfig, ScenarioError, load_scenario

REPO = Path(__file__).resolve().parents[1]


def _allowed(cls) -> str:
    return re.escape(str(sorted(f.name for f in dataclasses.fields(cls) if f.init)))


class Loader(NamedTuple):
    name: str
    cls: type
    load: Callable[[dict], Any]
    error: type
    default: Any
    to_dict: Callable[[Any], dict]
    tuple_case: tuple | None  # (key, list value, expected tuple)
    wrong: tuple  # (data, field path named in the message)


LOADERS = [
    Loader("receiver", ReceiverConfig, ReceiverConfig.from_dict, ValueError, ReceiverConfig("awgn"),
           dataclasses.asdict, None, ({"name": "a", "snr_min_db": "low"}, "receiver.snr_min_db")),
    Loader("codec", CodecConfig, CodecConfig.from_dict, ValueError, CodecConfig(), CodecConfig.to_dict,
           ("conv_channels", [8, 8, 8], (8, 8, 8)), ({"bits_per_value": "8"}, "codec config.bits_per_value")),
    Loader("codec run", RunConfig, load_run_config, ValueError, RunConfig(), RunConfig.to_dict, None,
           ({"train": {"rounds": "many"}}, "run config.train.rounds")),
    Loader("detector", DetectorConfig, DetectorConfig.from_dict, ValueError, DetectorConfig(), DetectorConfig.to_dict,
           ("widths", [8, 8, 8], (8, 8, 8)), ({"widths": "abc"}, "detector config.widths")),
    Loader("detector train", DetectorTrainConfig, DetectorTrainConfig.from_dict, ValueError, DetectorTrainConfig(),
           DetectorTrainConfig.to_dict, ("codec_paths", ["models/codec_ppo.pt"], ("models/codec_ppo.pt",)),
           ({"codec_paths": "models/codec_ppo.pt"}, "train config.codec_paths")),
    Loader("obstacle map", ObstacleMapConfig, ObstacleMapConfig.from_dict, ValueError, ObstacleMapConfig(),
           dataclasses.asdict, None, ({"birth_hits": 2.5}, "obstacle map config.birth_hits")),
    Loader("policy", PolicyConfig, PolicyConfig.from_dict, ValueError, PolicyConfig(), PolicyConfig.to_dict,
           ("formation_hidden", [32, 32], (32, 32)),
           ({"observation": {"max_neighbours": "6"}}, "PolicyConfig.observation.max_neighbours")),
    Loader("observation", ObservationConfig, ObservationConfig.from_dict, ObservationError, ObservationConfig(),
           dataclasses.asdict, None, ({"max_obstacles": 6.0}, "ObservationConfig.max_obstacles")),
    Loader("env", EnvConfig, EnvConfig.from_dict, EnvConfigError, EnvConfig(), EnvConfig.to_dict, None,
           ({"reward": {"hit_slope": "steep"}}, "EnvConfig.reward.hit_slope")),
    Loader("route", RouteConfig, lambda d: dataclass_from_mapping(RouteConfig, d, "route"), ValueError,
           RouteConfig(), dataclasses.asdict, None, ({"resolution_m": True}, "route.resolution_m")),
    Loader("shim", ShimConfig, lambda d: config_from_mapping(ShimConfig, d, "shim"), ValueError, ShimConfig(),
           config_to_mapping, None, ({"snr": {"snr_db": "x"}}, "shim.snr.snr_db")),
    Loader("scenario", ScenarioConfig, ScenarioConfig.from_dict, ScenarioError, ScenarioConfig(),
           ScenarioConfig.to_dict, ("arena_north_m", [-4, 24], (-4.0, 24.0)),
           ({"arena_north_m": "far"}, "arena_north_m")),
]
IDS = [lo.name for lo in LOADERS]


@pytest.mark.parametrize("lo", LOADERS, ids=IDS)
def test_unknown_key_is_refused_with_the_allowed_keys(lo):
    with pytest.raises(lo.error, match=r"unknown keys \['bogus'\]; allowed keys are " + _allowed(lo.cls)):
        lo.load({"bogus": 1})


@pytest.mark.parametrize("lo", LOADERS, ids=IDS)
def test_a_default_instance_round_trips_through_json(lo):
    assert lo.load(json.loads(json.dumps(lo.to_dict(lo.default)))) == lo.default


@pytest.mark.parametrize("lo", [lo for lo in LOADERS if lo.tuple_case], ids=[lo.name for lo in LOADERS if lo.tuple_case])
def test_a_list_fills_a_tuple_field(lo):
    key, value, want = lo.tuple_case
    got = getattr(lo.load({key: value}), key)
    assert isinstance(got, tuple) and got == want


@pytest.mark.parametrize("lo", LOADERS, ids=IDS)
def test_a_wrong_type_is_refused_naming_the_field(lo):
    data, path = lo.wrong
    with pytest.raises(lo.error, match=re.escape(path) + " must be"):
        lo.load(data)


@pytest.mark.parametrize("load, cls, where, error", [
    (lambda: EnvConfig.from_dict({"reward": {"formation": 1.0}}), RewardConfig, "EnvConfig.reward", EnvConfigError),
    (lambda: EnvConfig(reward={"formation": 1.0}), RewardConfig, "EnvConfig.reward", EnvConfigError),
    (lambda: PolicyConfig.from_dict({"observation": {"max_neighbors": 6}}), ObservationConfig, "PolicyConfig.observation",
     ValueError),
    (lambda: CodecConfig.from_dict({"receivers": [{"name": "a", "snr": 3}]}), ReceiverConfig, "codec config.receivers",
     ValueError),
    (lambda: load_run_config({"train": {"lr": 1.0}}), CodecTrainConfig, "run config.train",
     ValueError),
    (lambda: config_from_mapping(ShimConfig, {"snr": {"db": 3}}, "shim"), SnrConfig, "shim.snr", ValueError),
], ids=["env.reward", "env.reward (constructor)", "policy.observation", "codec.receivers", "run.train", "shim.snr"])
def test_a_nested_unknown_key_names_the_nested_allowed_keys(load, cls, where, error):
    with pytest.raises(error, match=re.escape(where) + r": unknown keys \[.*\]; allowed keys are " + _allowed(cls)):
        load()


def test_nested_tables_become_their_dataclasses_and_other_values_are_refused():
    env = EnvConfig.from_dict({"reward": {"hit_slope": 20}, "route": {"lookahead_m": 3}, "target_jitter_m": None})
    assert env.reward == RewardConfig(hit_slope=20.0) and env.route.lookahead_m == 3.0 and env.target_jitter_m is None
    assert EnvConfig.from_dict({"target_jitter_m": 1}).target_jitter_m == 1.0  # X | None takes X
    with pytest.raises(EnvConfigError, match="EnvConfig.target_jitter_m must be"):
        EnvConfig.from_dict({"target_jitter_m": "1"})
    with pytest.raises(EnvConfigError, match="EnvConfig.reward: must be a table of RewardConfig keys"):
        EnvConfig.from_dict({"reward": 5})
    codec = CodecConfig.from_dict({"receivers": [{"name": "a"}, {"name": "b", "channel": "rayleigh"}]})
    assert isinstance(codec.receivers, tuple) and [r.name for r in codec.receivers] == ["a", "b"]
    with pytest.raises(ValueError, match="codec config.receivers.name is required"):
        CodecConfig.from_dict({"receivers": [{"channel": "awgn"}]})


def test_ints_fill_float_fields_as_floats_and_bools_are_not_numbers():
    cfg = ObservationConfig.from_dict({"observation_distance_m": 3, "n_uavs_scale": 16})
    assert type(cfg.observation_distance_m) is float and cfg.observation_distance_m == 3.0
    with pytest.raises(ObservationError, match="ObservationConfig.max_neighbours must be int, got True"):
        ObservationConfig.from_dict({"max_neighbours": True})
    with pytest.raises(ValueError, match="codec config.quant_scale must be float, got True"):
        CodecConfig.from_dict({"quant_scale": True})


def test_derived_fields_are_not_read_from_data():
    """CodecConfig's init=False fields are recomputed; a file that sets one is refused."""
    with pytest.raises(ValueError, match=r"unknown keys \['n_real'\]; allowed keys are " + _allowed(CodecConfig)):
        CodecConfig.from_dict({"n_real": 2048})
    assert "n_real" not in CodecConfig().to_dict()


def test_toml_string_keys_fill_int_keyed_tables():
    cfg = config_from_mapping(ShimConfig, {"snr": {"kind": "per_receiver", "per_receiver_db": {"2": 3}}})
    assert cfg.snr.per_receiver_db == {2: 3.0}
    with pytest.raises(ValueError, match="snr.per_receiver_db must be"):
        config_from_mapping(ShimConfig, {"snr": {"per_receiver_db": {"two": 3}}})


def test_the_top_level_of_a_config_file_is_checked_too(tmp_path):
    f = tmp_path / "det.toml"
    f.write_text("[detector]\nwidths = [8, 8, 8]\n[training]\nepochs = 1\n")
    with pytest.raises(ValueError, match=r"unknown keys \['training'\]; allowed keys are \['detector', 'train'\]"):
        load_detector_config(f)
    f.write_text("[detector]\nwidths = [8, 8, 8]\n[train]\nepochs = 1\n")
    d, t = load_detector_config(f)
    assert d.widths == (8, 8, 8) and t.epochs == 1
    with pytest.raises(ValueError, match=r"run config: unknown keys \['codecs'\]; allowed keys are \['codec', 'train'\]"):
        load_run_config({"codecs": {}})
    s = tmp_path / "s.toml"
    s.write_text('base = "dense"\narena_east_m = [-9, 9]\nn_obstacles = 3\n')
    assert load_scenario(s).arena_east_m == (-9.0, 9.0)


def test_experiments_tables_are_checked_by_the_same_loader(tmp_path):
    def table(body: str):
        (tmp_path / "e.toml").write_text("[profile.p.tables.t]\n" + body)
        return load_profile("p", tmp_path / "e.toml")[0]

    allowed = "['grid', 'kind', 'params', 'plot', 'title']"
    with pytest.raises(SpecError, match=r"table 't': unknown keys \['colour'\]; allowed keys are " + re.escape(allowed)):
        table('kind = "codec"\ncolour = 1\n')
    with pytest.raises(SpecError, match="table 't'.title must be str"):
        table('kind = "codec"\ntitle = 3\nparams = { codec = "x.pt" }\n')
    assert table('kind = "codec"\nparams = { codec = "x.pt" }\n').title == "t"


SHIPPED = sorted((REPO / "models").glob("*.manifest.json"))


@pytest.mark.parametrize("manifest", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_manifest_config_loads(manifest):
    m = json.loads(manifest.read_text())
    config = m["config"]
    if m["kind"] == "formation_policy":
        PolicyConfig.from_dict(config["policy"])
        env = EnvConfig.from_dict(config.get("env", {}))
        assert dataclass_from_mapping(RouteConfig, config.get("env", {}).get("route", {}), "route") == env.route
    elif m["kind"] == "detector":
        DetectorConfig.from_dict(config["detector"])
    else:
        assert load_run_config(config).codec == CodecConfig.from_dict(config["codec"])


@pytest.mark.parametrize("path", sorted((REPO / "comms" / "configs").glob("*.json"))
                         + sorted((REPO / "autonomy" / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_file_loads(path):
    if path.suffix == ".json":
        load_run_config(path)
    elif path.stem.startswith("detector"):
        load_detector_config(path)
    else:
        load_scenario(path)
