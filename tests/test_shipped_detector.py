"""The shipped detector: loads through the one loader, fits the budgets, and still meets the
quality floor its manifest records on the fixed seeded set."""

import json
from pathlib import Path

import numpy as np
import torch

from autonomy.perception.detector import DEFAULT_DETECTOR_PATH, load_detector
from autonomy.perception.train_data import render_views
from autonomy.perception.train_targets import evaluate_detections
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


def test_the_map_noise_the_detector_reports_matches_a_measurement():
    """``pixel_error_std`` (the obstacle map's measurement noise: codec reconstructions at
    10 dB, the worse channel and codec) is what the detector does on a fresh seeded set,
    neither optimistic nor a loose upper bound (measured on the floor set, 200 views, seed 777,
    both codecs and channels)."""
    from autonomy.perception.train_data import CodecChannel

    torch.set_num_threads(1)
    det = load_detector(DEFAULT_DETECTOR_PATH)
    floor = det.manifest["metrics"]["quality_floor"]
    images, circles, _ = render_views(CameraModel(), floor["views"], floor["seed"], None)
    worst_c = worst_r = 0.0
    for entry in floor["codecs"]:
        codec = CodecChannel(ROOT / entry["path"])
        for channel in ("awgn", "rayleigh"):
            rec = codec.reconstruct(images, channel=channel, snr_db=np.full(len(images), 10.0),
                                    generator=torch.Generator().manual_seed(entry["generator_seed"]))
            m = evaluate_detections(det.detect_batch(rec), circles, det.config.image_size_px)
            worst_c, worst_r = max(worst_c, m["centre_error_std_px"]), max(worst_r, m["radius_error_std_px"])
    c, r = det.pixel_error_std
    assert 0.8 * worst_c <= c <= 1.25 * worst_c, (c, worst_c)
    assert 0.8 * worst_r <= r <= 1.25 * worst_r, (r, worst_r)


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
    from autonomy.perception.train_data import CodecChannel

    torch.set_num_threads(1)
    det = load_detector(DEFAULT_DETECTOR_PATH)
    floor = det.manifest["metrics"]["quality_floor"]
    images, circles, _ = render_views(CameraModel(), floor["views"], floor["seed"], None)
    for entry in floor.get("codecs", []):
        codec = CodecChannel(ROOT / entry["path"])
        assert codec.manifest["sha256"] == entry["sha256"], (
            f"{entry['path']} changed since the detector was trained on it; re-run "
            "`detector-train --config autonomy/configs/detector.toml`")
        rec = codec.reconstruct(images, channel=entry["channel"], snr_db=np.full(len(images), entry["snr_db"]),
                                generator=torch.Generator().manual_seed(entry["generator_seed"]))
        m = evaluate_detections(det.detect_batch(rec), circles, det.config.image_size_px)
        assert m["precision"] >= entry["precision"] and m["recall"] >= entry["recall"], (entry["kind"], m)


def test_perception_error_table_refers_to_shipped_detector():
    path = ROOT / "models" / "perception_error.json"
    data = json.loads(path.read_text())
    assert data["detector"]["sha256"] == json.loads(manifest_path(DEFAULT_DETECTOR_PATH).read_text())["sha256"]
    clean = next(r for r in data["raw"] if r["condition"]["name"] == "clean")
    # the table's clean row holds on a re-measurement: the first 200 of its seeded views
    # (perception-eval's default seed 3003). Measured: precision 1.000, recall 0.990,
    # position error mean 0.027 m (table: 1.000, 1.000, 0.021 m on 600 views)
    floor = load_detector(DEFAULT_DETECTOR_PATH).manifest["metrics"]["quality_floor"]
    m = _clean_raw_metrics(200)
    assert m["precision"] >= floor["precision"] and m["recall"] >= floor["recall"], m
    assert m["precision"] >= clean["precision"] - 0.02 and m["recall"] >= clean["recall"] - 0.02, (m, clean)
    assert m["position_error_mean_m"] <= 0.05, m  # a third of a pixel at 5 m


def _clean_raw_metrics(views: int, seed: int = 3003) -> dict:
    from autonomy.perception.evaluate import raw_metrics
    from sitl.camera import sample_training_views

    torch.set_num_threads(1)
    cam = CameraModel()
    images, meta = sample_training_views(cam, views, np.random.default_rng(seed))
    return raw_metrics(load_detector(DEFAULT_DETECTOR_PATH), cam, images, meta)


def test_recorded_clean_errors_match_a_remeasurement():
    """The clean errors the detector's manifest (validation, seed 2002) and perception_error.json
    (seed 3003) record are what today's code measures on fresh seeded views (issue 29: they
    were ~1.45x off before the retrain)."""
    det = load_detector(DEFAULT_DETECTOR_PATH)
    floor = det.manifest["metrics"]["quality_floor"]
    images, circles, _ = render_views(CameraModel(), floor["views"], floor["seed"], None)
    m = evaluate_detections(det.detect_batch(images), circles, det.config.image_size_px)
    c, _ = det.pixel_error_std_for(None)
    assert 0.8 * m["centre_error_std_px"] <= c <= 1.25 * m["centre_error_std_px"], (c, m)
    clean = next(r for r in json.loads((ROOT / "models" / "perception_error.json").read_text())["raw"]
                 if r["condition"]["name"] == "clean")
    got = _clean_raw_metrics(200)["position_error_std_m"]
    assert 0.8 * got <= clean["position_error_std_m"] <= 1.25 * got, (clean["position_error_std_m"], got)


def test_shipped_detector_is_the_shipped_recipe():
    """The weights come from one command from random init, and its recipe is the config file's
    (so `detector-train --config autonomy/configs/detector.toml` rebuilds them)."""
    from autonomy.perception.train import TrainConfig, load_config

    man = load_detector(DEFAULT_DETECTOR_PATH).manifest
    assert man["command"] == "detector-train --config autonomy/configs/detector.toml"
    _, t = load_config(ROOT / "autonomy" / "configs" / "detector.toml")
    assert TrainConfig.from_dict(man["train_config"]) == t and not t.init_from
    assert man["reproducibility"]["torch_threads"] == t.threads == 1
    for c in man["data_recipe"]["codecs"]:  # the codecs it was trained on are the shipped ones
        assert json.loads(manifest_path(ROOT / c["path"]).read_text())["sha256"] == c["sha256"], c["path"]


def test_perception_eval_cli_smoke(tmp_path):
    """The command that writes models/perception_error.json writes the same file twice."""
    from autonomy.perception.evaluate import main

    out = tmp_path / "pe.json"
    assert main(["--views", "12", "--map-flights", "1", "--img-dir", str(tmp_path / "img"), "--out-json", str(out)]) == 0
    again = tmp_path / "pe2.json"
    assert main(["--views", "12", "--map-flights", "1", "--img-dir", "", "--out-json", str(again)]) == 0
    a, b = json.loads(out.read_text()), json.loads(again.read_text())
    assert {k: v for k, v in a.items() if k not in ("command", "figures")} == \
        {k: v for k, v in b.items() if k not in ("command", "figures")}
    data = json.loads(out.read_text())
    assert [r["condition"]["name"] for r in data["raw"]] == ["clean", "degraded"]
    assert data["map"]["clean"]["flights"] == 1 and data["map"]["clean"]["frames"] > 10
    assert sorted(p.name for p in (tmp_path / "img").iterdir()) == [
        "detections_examples.png", "obstacle_map_over_time.png", "perception_vs_snr.png"]
