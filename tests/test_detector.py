"""Detector pieces: targets <-> decoding round trip, augmentation geometry, NMS, matching,
loader errors, and a smoke run of the trainer CLI with a tiny budget."""

import json

import numpy as np
import pytest
import torch

from autonomy.perception.detector import (Detector, DetectorConfig, decode_grid, load_detector, match_detections,
                               nms_circles, split_ground_truth)
from autonomy.perception.train import TrainConfig, main
from autonomy.perception.train_data import degrade, dihedral
from autonomy.perception.train_targets import build_targets, detection_loss, evaluate_detections
from comms.codec.weights import WeightsError, manifest_path, save_weights

CFG = DetectorConfig()


def _raw_from_targets(obj, box):
    """Invert decode_grid: logits that decode exactly to the target circles."""
    off = ((box[:, :2] + 0.1) / 1.2).clamp(1e-6, 1 - 1e-6)
    return torch.cat((torch.where(obj[:, None] > 0, 12.0, -12.0), torch.logit(off), box[:, 2:3]), dim=1)


def test_targets_decode_back_to_circles():
    circles = [np.array([[10.3, 20.9, 4.2], [40.0, 41.5, 5.5], [-2.0, 30.0, 5.0]]), np.zeros((0, 3))]
    obj, w, box = build_targets(circles, CFG)
    assert obj.shape == (2, 16, 16) and obj.sum() == 2
    # the disc cut by the border is ignored at its nearest in-image cell, not a negative
    assert w[0, 30 // 4, 0] == 0.0
    cand = decode_grid(_raw_from_targets(obj, box), CFG).numpy()
    got = nms_circles(cand[0], CFG)
    got = got[np.argsort(got[:, 0])]
    np.testing.assert_allclose(got[:, :3], circles[0][:2], atol=1e-4)
    assert len(nms_circles(cand[1], CFG)) == 0
    loss, parts = detection_loss(_raw_from_targets(obj, box), obj, w, box, CFG, 5.0)
    assert parts["box"] < 1e-6 and parts["obj"] < 1e-2


def test_dihedral_moves_circles_with_pixels():
    img = np.zeros((64, 64, 3), np.uint8)
    yy, xx = np.mgrid[0:64, 0:64] + 0.5
    img[(xx - 12.5) ** 2 + (yy - 40.5) ** 2 < 16] = 255  # disc centred (12.5, 40.5)
    circ = np.array([[12.5, 40.5, 4.0]])
    for k in range(8):
        im2, c2 = dihedral(img, circ, k)
        mask = im2[..., 0] > 0
        np.testing.assert_allclose([xx[mask].mean(), yy[mask].mean()], c2[0, :2], atol=1e-9)
        assert c2[0, 2] == 4.0


def test_nms_drops_duplicate_and_keeps_neighbours():
    c = np.array([[20, 20, 5, 0.9], [21, 20, 5, 0.8], [40, 20, 5, 0.7], [50, 50, 5, 0.1]], np.float32)
    out = nms_circles(c, CFG)
    np.testing.assert_allclose(out[:, :2], [[20, 20], [40, 20]])


def test_match_detections_one_to_one_and_ignore():
    gt = np.array([[10, 10, 4], [20, 10, 4]], float)
    det = np.array([[11, 10, 4, 0.9], [12, 10, 4, 0.8], [19, 11, 4, 0.9], [60, 60, 4, 0.9], [1, 1, 3, 0.9]])
    res = match_detections(det, gt, ignore_uvr=np.array([[-1.0, 0.0, 4.0]]))
    assert sorted(map(tuple, res.pairs)) == [(0, 0), (2, 1)]
    assert res.false_positive.tolist() == [1, 3]  # det 4 lies on the ignored (border) disc
    assert res.missed.size == 0
    m = evaluate_detections([det], [np.concatenate((gt, [[-1.0, 0.0, 4.0]]))], 64)
    assert m["precision"] == pytest.approx(2 / 4) and m["recall"] == 1.0


def test_evaluate_perfect_detections():
    circles = [np.array([[10.0, 10.0, 4.0], [30.0, 50.0, 5.0]]), np.zeros((0, 3))]
    dets = [np.concatenate((circles[0], np.ones((2, 1))), axis=1), np.zeros((0, 4))]
    m = evaluate_detections(dets, circles, 64)
    assert m["precision"] == 1.0 and m["recall"] == 1.0 and m["centre_error_p95_px"] == 0.0


def test_split_ground_truth():
    inside, cut = split_ground_truth(np.array([[5, 5, 3], [-1, 5, 3], [63.9, 0, 2], [64, 3, 2]]), 64)
    assert len(inside) == 2 and len(cut) == 2


def test_degrade_is_seeded_and_changes_image():
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    a = [degrade(img, np.random.default_rng(5)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])
    outs = [degrade(img, np.random.default_rng(s)) for s in range(5)]
    assert all(o.shape == img.shape and o.dtype == np.uint8 for o in outs)
    assert any(np.abs(o.astype(int) - img).mean() > 3 for o in outs)


def test_configs_refuse_unknown_and_bad_values():
    with pytest.raises(ValueError, match="unknown keys"):
        DetectorConfig.from_dict({"widht": [8, 8, 8]})
    with pytest.raises(ValueError, match="score_threshold"):
        DetectorConfig(score_threshold=1.5)
    with pytest.raises(ValueError, match="unknown keys"):
        TrainConfig.from_dict({"epoch": 3})
    with pytest.raises(ValueError, match="channels"):
        TrainConfig(channels=("wifi",))


def test_detect_input_checks():
    det = Detector(CFG)
    with pytest.raises(ValueError, match="64, 64, 3"):
        det.detect(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        det.detect(np.full((64, 64, 3), 2.0, np.float32))
    out = det.detect(np.zeros((64, 64, 3), np.float32))
    assert out.ndim == 2 and out.shape[1] == 4


def test_loader_refuses_corrupt_and_mismatched_files(tmp_path):
    det = Detector(CFG)
    p = tmp_path / "d.pt"
    extra = {"seed": 0, "command": "detector-train", "data_recipe": "test"}
    save_weights(p, kind="detector", config={"detector": CFG.to_dict()}, state_dicts=det.state_dicts(),
                 metrics={}, extra_manifest=extra)
    loaded = load_detector(p)
    x = torch.rand(2, 3, 64, 64)
    torch.testing.assert_close(loaded.net(x), det.net.eval()(x))
    with pytest.raises(WeightsError, match="image_size_px"):
        load_detector(p, expect={"image_size_px": 32})
    q = tmp_path / "w.pt"  # wrong kind
    save_weights(q, kind="codec_ppo", config={"detector": CFG.to_dict()}, state_dicts=det.state_dicts(),
                 metrics={}, extra_manifest=extra)
    with pytest.raises(WeightsError, match="detector"):
        load_detector(q)
    r = tmp_path / "s.pt"  # tensors that do not fit the config
    small = Detector(DetectorConfig(widths=(8, 8, 8)))
    save_weights(r, kind="detector", config={"detector": CFG.to_dict()}, state_dicts=small.state_dicts(),
                 metrics={}, extra_manifest=extra)
    with pytest.raises(WeightsError, match="do not fit"):
        load_detector(r)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="sha256"):
        load_detector(p)


_TINY = ["--set", "epochs=1", "--set", "train_views=48", "--set", "val_views=16", "--set", "floor_views=8",
         "--set", "batch_size=16", "--set", "edge_views=0", "--set", "codec_paths=[]"]


def test_trainer_cli_smoke(tmp_path):
    out = tmp_path / "det.pt"
    rc = main([*_TINY, "--set", f"cache_dir={json.dumps(str(tmp_path))}", "--out", str(out)])
    assert rc == 0
    man = json.loads(manifest_path(out).read_text())
    assert man["kind"] == "detector" and man["command"].startswith("detector-train")
    assert set(man["metrics"]["quality_floor"]) >= {"precision", "recall", "seed", "views"}
    assert load_detector(out).n_parameters == man["metrics"]["n_parameters"]
    assert man["reproducibility"]["torch_threads"] == 1 and man["reproducibility"]["torch_deterministic_algorithms"]
    assert set(man["data_recipe"]["views_sha256"]) == {"train", "validation"}
    assert not torch.are_deterministic_algorithms_enabled()  # the trainer restores the global flag
    with pytest.raises(SystemExit):
        main(["--set", "epochz=1", "--out", str(out)])


def test_trainer_is_bit_reproducible(tmp_path):
    """Two runs of one recipe (the second from the views cache the first wrote) give the same
    file byte for byte; another seed does not (so the comparison can fail)."""
    import hashlib

    def run(name, *extra):
        out = tmp_path / name / "detector.pt"  # same file name: torch.save names the archive after it
        assert main([*_TINY, *extra,
                     "--set", f"cache_dir={json.dumps(str(tmp_path / 'cache'))}", "--out", str(out)]) == 0
        return hashlib.sha256(out.read_bytes()).hexdigest(), json.loads(manifest_path(out).read_text())

    (a, ma), (b, mb) = run("a"), run("b")
    assert a == b and ma["sha256"] == a
    assert ma["data_recipe"]["views_sha256"] == mb["data_recipe"]["views_sha256"]
    c, _ = run("c", "--set", "seed=1")
    assert c != a


def test_views_cache_from_an_older_renderer_is_rendered_again(tmp_path):
    from autonomy.perception.train_data import _write_views, render_views
    from sitl.camera import CameraModel

    cam = CameraModel()
    fresh, circ, _ = render_views(cam, 4, 5, None)
    _write_views(tmp_path / "views_seed5_n4.npz", 255 - fresh, circ)  # what another renderer drew
    got, got_circ, _ = render_views(cam, 4, 5, tmp_path)
    np.testing.assert_array_equal(got, fresh)
    again, _, _ = render_views(cam, 4, 5, tmp_path)  # the cache was rewritten with today's renders
    np.testing.assert_array_equal(again, fresh)


def test_config_file_is_the_shipped_defaults():
    from pathlib import Path

    from autonomy.perception.train import load_config

    d, t = load_config(Path(__file__).resolve().parents[1] / "autonomy" / "configs" / "detector.toml")
    assert d == DetectorConfig() and t == TrainConfig()


def _untrained_codec(tmp_path):
    """A real (untrained) codec file in the shipped format, to exercise the --codec path."""
    from comms.codec.semantic import CodecConfig, SemanticCodec

    torch.manual_seed(0)
    cfg = CodecConfig()
    codec = SemanticCodec(cfg)
    p = tmp_path / "codec_mse.pt"
    save_weights(p, kind="codec_mse", config={"codec": cfg.to_dict()}, state_dicts=codec.state_dicts(),
                 metrics={}, extra_manifest={"seed": 0, "command": "test", "data_recipe": "none"})
    return p


def test_codec_channel_reconstructs_seeded(tmp_path):
    from autonomy.perception.train_data import CodecChannel

    ch = CodecChannel(_untrained_codec(tmp_path))
    imgs = np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    outs = [ch.reconstruct(imgs, channel="rayleigh", snr_db=np.array([0.0, 5.0, 20.0]),
                           generator=torch.Generator().manual_seed(4)) for _ in range(2)]
    assert outs[0].shape == imgs.shape and outs[0].dtype == np.uint8
    np.testing.assert_array_equal(outs[0], outs[1])
    with pytest.raises(ValueError, match="channel"):
        ch.reconstruct(imgs, channel="wifi", snr_db=np.zeros(3), generator=torch.Generator())


def test_trainer_cli_smoke_through_codec(tmp_path):
    codec = _untrained_codec(tmp_path)
    out = tmp_path / "det.pt"
    rc = main(["--set", "epochs=1", "--set", "train_views=32", "--set", "val_views=8", "--set", "floor_views=4",
               "--set", "batch_size=16", "--set", "codec_fraction=1.0", "--set", "clean_fraction=0.0",
               "--set", f"cache_dir={json.dumps(str(tmp_path))}", "--codec", str(codec), "--out", str(out)])
    assert rc == 0
    man = json.loads(manifest_path(out).read_text())
    assert man["data_recipe"]["codecs"][0]["kind"] == "codec_mse"
    assert "validation_codec_mse_rayleigh_0dB" in man["metrics"]


def test_shipped_recipe_trains_on_the_shipped_codecs_from_random_init():
    from pathlib import Path

    from autonomy.perception.train import load_config

    root = Path(__file__).resolve().parents[1]
    _, t = load_config(root / "autonomy" / "configs" / "detector.toml")
    assert not t.init_from and t.threads == 1 and t.edge_views > 0
    assert t.codec_paths and all((root / p).is_file() for p in t.codec_paths)
    _, base = load_config(root / "autonomy" / "configs" / "detector_synthetic.toml")
    assert not base.codec_paths and not base.edge_views and base.out == "models/detector_synthetic.pt"


def test_codec_paths_must_be_a_list():
    with pytest.raises(ValueError, match="list of paths"):
        TrainConfig(codec_paths="models/codec_ppo.pt")


def test_pixel_error_std_interpolates_codec_metrics():
    def row(c, r):
        return {"centre_error_std_px": c, "radius_error_std_px": r}

    man = {"metrics": {"validation": row(0.1, 0.1),
                       "validation_codec_mse_awgn_0dB": row(0.8, 0.4), "validation_codec_mse_awgn_10dB": row(0.4, 0.2),
                       "validation_codec_ppo_awgn_10dB": row(0.5, 0.1),
                       "validation_codec_mse_rayleigh_10dB": row(0.6, 0.3)}}
    det = Detector(CFG, manifest=man)
    assert det.pixel_error_std_for(None) == (0.1, 0.1)
    assert det.pixel_error_std_for("awgn", 5.0, codec_kind="codec_mse") == pytest.approx((0.6, 0.3))
    assert det.pixel_error_std_for("awgn", 30.0, codec_kind="codec_mse") == pytest.approx((0.4, 0.2))  # clamped
    assert det.pixel_error_std_for("awgn", 10.0) == pytest.approx((0.5, 0.1))  # worse codec at that SNR
    assert det.pixel_error_std == pytest.approx((0.6, 0.3))  # 10 dB, worse channel
    assert Detector(CFG, manifest={"metrics": {"validation": row(0.1, 0.2)}}).pixel_error_std == (0.1, 0.2)


def test_edge_views_are_seeded_and_labelled():
    from autonomy.perception.train_data import render_edge_views
    from sitl.camera import CameraModel

    a, ca, ma = render_edge_views(CameraModel(), 6, 11, None)
    b, cb, _ = render_edge_views(CameraModel(), 6, 11, None)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (6, 64, 64, 3) and len(ca) == 6 and all(c.shape[1] == 3 for c in ca)
    assert all(np.array_equal(x, y) for x, y in zip(ca, cb)) and "pose" in ma[0]
