"""The weights file format: round trip, and every way a file can be wrong gives WeightsError."""

import json

import pytest
import torch

from comms.codec.weights import WeightsError, load_weights, manifest_path, read_manifest, save_weights

EXTRA = {"seed": 3, "command": "codec-train --config x.toml", "data_recipe": "random"}


def _model():
    g = torch.Generator().manual_seed(0)
    return {"w": torch.randn(8, 4, generator=g), "b": torch.randn(8, generator=g),
            "steps": torch.tensor(5)}


@pytest.fixture
def saved(tmp_path):
    p = tmp_path / "m.pt"
    save_weights(p, kind="toy", config={"width": 4, "name": "a"}, state_dicts={"net": _model()},
                 metrics={"psnr_db": 20.5}, extra_manifest=EXTRA)
    return p


def test_round_trip_and_manifest_fields(saved):
    sd, man = load_weights(saved, kind="toy")
    ref = _model()
    for k in ref:
        assert torch.equal(sd["net"][k], ref[k])
    assert manifest_path(saved).name == "m.manifest.json"
    for key in ("config", "seed", "command", "data_recipe", "metrics", "sha256", "torch_version"):
        assert key in man
    assert man["metrics"]["psnr_db"] == 20.5


def test_float16_storage_loads_as_float32(tmp_path):
    p = tmp_path / "h.pt"
    save_weights(p, kind="toy", config={}, state_dicts={"net": _model()}, metrics={},
                 extra_manifest=EXTRA, storage_dtype="float16")
    sd, man = load_weights(p, kind="toy")
    assert sd["net"]["w"].dtype == torch.float32 and sd["net"]["steps"].dtype == torch.int64
    assert torch.allclose(sd["net"]["w"], _model()["w"], atol=2e-3)
    assert man["storage_dtype"] == "float16"


def test_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="truncated"):
        load_weights(saved, kind="toy")


def test_flipped_byte(saved):
    data = bytearray(saved.read_bytes())
    data[len(data) // 2] ^= 0x01
    saved.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="sha256"):
        load_weights(saved, kind="toy")


def test_wrong_kind(saved):
    with pytest.raises(WeightsError, match="'toy'.*'detector'"):
        load_weights(saved, kind="detector")


def test_missing_manifest(saved):
    manifest_path(saved).unlink()
    with pytest.raises(WeightsError, match="manifest .* missing"):
        load_weights(saved, kind="toy")


def test_missing_weights_file(tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "nope.pt", kind="toy")


def test_config_check_refuses_with_reason(saved):
    with pytest.raises(WeightsError, match="width 4 != 8"):
        load_weights(saved, kind="toy", config_check=lambda c: None if c["width"] == 8 else f"width {c['width']} != 8")
    with pytest.raises(WeightsError, match="config refused"):
        load_weights(saved, kind="toy", config_check=lambda c: False)
    load_weights(saved, kind="toy", config_check=lambda c: True)


def test_manifest_edited_config_is_caught(saved):
    mp = manifest_path(saved)
    man = json.loads(mp.read_text())
    man["config"]["width"] = 99
    mp.write_text(json.dumps(man))
    with pytest.raises(WeightsError, match="config inside the file differs"):
        load_weights(saved, kind="toy")


def test_save_requires_reproduction_fields(tmp_path):
    with pytest.raises(ValueError, match="command"):
        save_weights(tmp_path / "x.pt", kind="toy", config={}, state_dicts={}, metrics={},
                     extra_manifest={"seed": 1, "data_recipe": "r"})
    with pytest.raises(ValueError, match="non-finite"):
        save_weights(tmp_path / "x.pt", kind="toy", config={}, state_dicts={},
                     metrics={"loss": float("nan")}, extra_manifest=EXTRA)


def test_garbage_manifest(saved):
    manifest_path(saved).write_text("{not json")
    with pytest.raises(WeightsError, match="not valid JSON"):
        read_manifest(saved)
