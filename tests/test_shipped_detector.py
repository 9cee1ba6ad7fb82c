"""The shipped detector: loads through the one loader, fits the budgets, and still meets the
quality floor its manifest records on the fixed seeded set."""

import json
from pathlib import Path

import numpy as np
import torch

from autonomy.perception.detector import DEFAULT_DETECTOR_PATH, load_detector
from autonomy.perception.train import evaluate_detections, render_views
from comms.codec.weights import manifest_path
from sitl.camera import CameraModel

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_detector_budgets_and_manifest():
    det = load_detector(DEFAULT_DETECTOR_PATH, expect={"image_size_px": 64})
    man = det.manifest
    assert det.n_parameters <= 1_000_000 and man["metrics"]["n_parameters"] == det.n_parameters
    assert DEFAULT_DETECTOR_PATH.stat().st_size < 1_000_000
    for key in ("seed", "command", "data_recipe", "sha256", "train_config"):
        assert key in man
    assert man["command"].startswith("detector-train")
    c, r = det.pixel_error_std
    assert 0 < c < 2 and 0 < r < 2


def test_shipped_detector_meets_its_floor():
    torch.set_num_threads(1)
    det = load_detector(DEFAULT_DETECTOR_PATH)
    floor = det.manifest["metrics"]["quality_floor"]
    images, circles, _ = render_views(CameraModel(), floor["views"], floor["seed"], None)
    m = evaluate_detections(det.detect_batch(images), circles, det.config.image_size_px)
    assert m["precision"] >= floor["precision"], m
    assert m["recall"] >= floor["recall"], m
    assert m["centre_error_mean_px"] <= floor["centre_error_mean_px"], m


def test_shipped_detector_meets_its_floor_through_the_codecs_it_was_tuned_on():
    from autonomy.perception.train import CodecChannel

    torch.set_num_threads(1)
    det = load_detector(DEFAULT_DETECTOR_PATH)
    floor = det.manifest["metrics"]["quality_floor"]
    images, circles, _ = render_views(CameraModel(), floor["views"], floor["seed"], None)
    for entry in floor.get("codecs", []):
        codec = CodecChannel(ROOT / entry["path"])
        assert codec.manifest["sha256"] == entry["sha256"], (
            f"{entry['path']} changed since the detector was tuned on it; re-run "
            "`detector-train --config autonomy/configs/detector_codec.toml`")
        rec = codec.reconstruct(images, channel=entry["channel"], snr_db=np.full(len(images), entry["snr_db"]),
                                generator=torch.Generator().manual_seed(entry["generator_seed"]))
        m = evaluate_detections(det.detect_batch(rec), circles, det.config.image_size_px)
        assert m["precision"] >= entry["precision"] and m["recall"] >= entry["recall"], (entry["kind"], m)


def test_perception_error_table_refers_to_shipped_detector():
    path = ROOT / "models" / "perception_error.json"
    data = json.loads(path.read_text())
    assert data["detector"]["sha256"] == json.loads(manifest_path(DEFAULT_DETECTOR_PATH).read_text())["sha256"]
    clean = next(r for r in data["raw"] if r["condition"]["name"] == "clean")
    for key in ("position_error_std_m", "miss_rate", "false_positive_rate"):
        assert 0.0 <= clean[key] < 1.0
    assert np.isclose(clean["miss_rate"], 1 - clean["recall"])


def test_perception_eval_cli_smoke(tmp_path):
    from autonomy.perception.evaluate import main

    out = tmp_path / "pe.json"
    assert main(["--views", "12", "--map-flights", "1", "--img-dir", str(tmp_path / "img"), "--out-json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [r["condition"]["name"] for r in data["raw"]] == ["clean", "degraded"]
    assert data["map"]["clean"]["flights"] == 1 and data["map"]["clean"]["frames"] > 10
    assert sorted(p.name for p in (tmp_path / "img").iterdir()) == [
        "detections_examples.png", "obstacle_map_over_time.png", "perception_vs_snr.png"]
