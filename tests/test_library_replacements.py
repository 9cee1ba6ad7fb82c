"""Library calls that replaced hand-written code give the numbers (and bytes) the old code gave.

Each test keeps a copy of the replaced implementation as the reference: PSNR/SSIM
(scikit-image), the Wilson interval (scipy), the PNG ``sitl-pose`` chunk (Pillow), the
agent's USS/PSS (psutil)."""

import os
import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch


# ---- PSNR / SSIM: comms/codec/evaluate.py ------------------------------------------------------

def _old_psnr_db(ref, test):
    ref, test = np.asarray(ref), np.asarray(test)
    peak = 255.0 if ref.dtype == np.uint8 else 1.0
    mse = np.mean((ref.astype(np.float64) - test.astype(np.float64)) ** 2, axis=(1, 2, 3))
    return 10.0 * np.log10(peak ** 2 / np.maximum(mse, 1e-12))


def _old_ssim(ref, test):  # separable 11x11 Gaussian (sigma 1.5), valid region, float32 torch
    ref, test = np.asarray(ref), np.asarray(test)
    peak = 255.0 if ref.dtype == np.uint8 else 1.0
    x = torch.from_numpy((ref.astype(np.float32) / peak).transpose(0, 3, 1, 2).copy())
    y = torch.from_numpy((test.astype(np.float32) / peak).transpose(0, 3, 1, 2).copy())
    c = x.shape[1]
    t = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-t * t / (2 * 1.5 * 1.5))
    g = (g / g.sum()).float()
    wx, wy = g.view(1, 1, 1, -1).repeat(c, 1, 1, 1), g.view(1, 1, -1, 1).repeat(c, 1, 1, 1)

    def blur(a):
        return torch.nn.functional.conv2d(torch.nn.functional.conv2d(a, wx, groups=c), wy, groups=c)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean(dim=(1, 2, 3)).double().numpy()


@pytest.fixture(scope="module")
def eval_pairs():
    """The codec evaluation views (shipped codec_ppo's set) and their reconstructions at -5 and 10 dB."""
    from comms.codec.evaluate import render_eval_images, semantic_transmit
    from comms.codec.semantic import load_codec
    from experiments.codec_views import render_views

    torch.set_num_threads(1)
    codec = load_codec(Path(__file__).resolve().parents[1] / "models" / "codec_ppo.pt")
    train = codec.manifest["config"]["train"]
    images = render_eval_images(codec.config, 16, views=render_views, scenario_names=train["scenario_names"])
    outs = [semantic_transmit(codec, images, channel=ch, snr_db=snr, rng=np.random.default_rng(1))
            for ch, snr in (("rayleigh", -5.0), ("awgn", 10.0))]
    return images, outs


def test_psnr_and_ssim_match_the_old_implementation_on_the_evaluation_views(eval_pairs):
    from comms.codec.evaluate import psnr_db, ssim

    images, outs = eval_pairs
    for out in outs:
        np.testing.assert_allclose(psnr_db(images, out), _old_psnr_db(images, out), rtol=0, atol=1e-9)
        # measured: at most 2e-6 apart (the old one ran in float32)
        np.testing.assert_allclose(ssim(images, out), _old_ssim(images, out), rtol=0, atol=1e-5)
        f, g = images.astype(np.float32) / 255, out.astype(np.float32) / 255
        np.testing.assert_allclose(ssim(f, g), _old_ssim(f, g), rtol=0, atol=1e-5)
        np.testing.assert_allclose(psnr_db(f, g), _old_psnr_db(f, g), rtol=0, atol=1e-4)
    # identical images: SSIM 1, PSNR capped (finite) as before
    np.testing.assert_allclose(ssim(images[:2], images[:2]), 1.0)
    np.testing.assert_allclose(psnr_db(images[:2], images[:2]), _old_psnr_db(images[:2], images[:2]))
    assert np.all(np.isfinite(psnr_db(images[:2], images[:2])))


# ---- Wilson interval: autonomy/policy/evaluate.py -----------------------------------------------

def _old_wilson(successes, n, z=1.96):
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return float(max(0.0, c - h)), float(min(1.0, c + h))


def test_wilson_interval_matches_the_old_formula():
    from autonomy.policy.evaluate import wilson_interval

    for z in (1.0, 1.96, 2.576):
        for n in (1, 2, 7, 40, 200):
            for k in range(n + 1):
                np.testing.assert_allclose(wilson_interval(k, n, z), _old_wilson(k, n, z), rtol=0, atol=1e-12)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


# ---- the PNG sitl-pose chunk: sitl/camera.py ----------------------------------------------------

def _old_png_with_pose(image_rgb, pose, t_sim_s):
    ok, buf = cv2.imencode(".png", image_rgb[:, :, ::-1])
    assert ok
    data = bytes(buf)
    text = b"sitl-pose\x00" + json.dumps({"t_s": round(t_sim_s, 4), "north_m": pose.north_m, "east_m": pose.east_m,
                                          "down_m": pose.down_m, "yaw_rad": pose.yaw_rad}).encode()
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", zlib.crc32(b"tEXt" + text))
    return data[:33] + chunk + data[33:]


def _old_read_png_pose(png):
    i = 8
    while i + 8 <= len(png):
        (n,) = struct.unpack(">I", png[i:i + 4])
        kind = png[i + 4:i + 8]
        if kind == b"tEXt" and png[i + 8:i + 8 + n].startswith(b"sitl-pose\x00"):
            try:
                return json.loads(png[i + 18:i + 8 + n])
            except ValueError:
                return None
        if kind == b"IDAT":
            return None
        i += 12 + n
    return None


def test_png_pose_chunk_reads_both_ways_with_the_old_writer_and_reader():
    from sitl.camera import CameraModel, CameraPose, png_with_pose, read_png_pose, sample_training_views

    img = sample_training_views(CameraModel(), 1, np.random.default_rng(0))[0][0]
    pose = CameraPose(1.25, -3.5, -5.02, 0.123456789)
    want = {"t_s": 12.3457, "north_m": 1.25, "east_m": -3.5, "down_m": -5.02, "yaw_rad": 0.123456789}
    new, old = png_with_pose(img, pose, 12.34567), _old_png_with_pose(img, pose, 12.34567)
    # the new writer's file: the old reader (older agents) finds the chunk, pixels are lossless
    assert read_png_pose(new) == want and _old_read_png_pose(new) == want
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(new, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1], img)
    # the same chunk bytes as the hand-built writer: length, type, keyword\0JSON, CRC
    text = b"sitl-pose\x00" + json.dumps(want).encode()
    assert struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", zlib.crc32(b"tEXt" + text)) in new
    # an older recording (the hand-built writer's file) reads with the new reader
    assert read_png_pose(old) == want
    # no chunk, not a PNG, a corrupted chunk: None, never an exception
    ok, plain = cv2.imencode(".png", img)
    assert read_png_pose(bytes(plain)) is None and read_png_pose(b"not a png at all") is None
    broken = bytearray(old)
    broken[33 + 8 + 12] ^= 0xFF  # a byte of the JSON: the chunk's CRC no longer matches
    assert read_png_pose(bytes(broken)) is None


# ---- the agent's memory: autonomy/flight/agent.py -----------------------------------------------

@pytest.mark.skipif(not Path("/proc/self/smaps_rollup").exists(), reason="Linux smaps_rollup only")
def test_agent_memory_matches_smaps_rollup():
    from autonomy.flight.agent import _memory_mb

    def old():
        fields = {}
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines()[1:]:
            key, val = line.split(":", 1)
            fields[key.strip()] = int(val.split()[0])
        return (fields["Private_Clean"] + fields["Private_Dirty"]) / 1024.0, fields["Pss"] / 1024.0

    uss0, pss0 = old()
    m = _memory_mb()
    uss1, pss1 = old()
    assert set(m) == {"pid", "cpu_s", "max_rss_mb", "uss_mb", "pss_mb"} and m["max_rss_mb"] >= m["uss_mb"] > 0
    assert m["pid"] == os.getpid() and m["cpu_s"] > 0
    # the process may grow by a page or so between the reads (the lists of the old reader)
    assert min(uss0, uss1) - 1.0 <= m["uss_mb"] <= max(uss0, uss1) + 1.0, (uss0, m, uss1)
    assert min(pss0, pss1) - 1.0 <= m["pss_mb"] <= max(pss0, pss1) + 1.0, (pss0, m, pss1)
