"""Harnesses of the parsers of files and chunks from outside: the PNG pose chunk (and the
agent's frame assembly around it), scenario files, the shim's config file, signing key files."""

from __future__ import annotations

import binascii
import io
import json
import math
import os
import struct
import tempfile
import zlib

import numpy as np

from .common import InvariantError, check

_TMP = tempfile.mkdtemp(prefix="fuzz_cov_", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
POSE_KEYS = ("t_s", "north_m", "east_m", "down_m", "yaw_rad")


def _file(name: str, data: bytes) -> str:
    path = os.path.join(_TMP, name)
    with open(path, "wb") as f:
        f.write(data)
    return path


# ---- PNG pose chunk ---------------------------------------------------------------------------

def _fix_png_crcs(buf: bytes) -> bytes:
    """Every chunk's CRC recomputed (so mutations reach the chunk parsers, past Pillow's CRC)."""
    out, i = bytearray(buf[:8]), 8
    while i + 8 <= len(buf):
        (n,) = struct.unpack_from(">I", buf, i)
        end = i + 8 + n
        if end + 4 > len(buf):
            out += buf[i:]
            return bytes(out)
        out += buf[i:end] + struct.pack(">I", binascii.crc32(buf[i + 4:end]) & 0xFFFFFFFF)
        i = end + 4
    out += buf[i:]
    return bytes(out)


def _png_dims(png: bytes) -> tuple[int, int] | None:
    if len(png) >= 24 and png[12:16] == b"IHDR":
        return struct.unpack_from(">II", png, 16)
    return None


def _structured_png(fdp) -> bytes:
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo
    from sitl.camera import CameraPose, png_with_pose
    h, w = fdp.ConsumeIntInRange(1, 8), fdp.ConsumeIntInRange(1, 8)
    img = np.frombuffer(fdp.ConsumeBytes(h * w * 3).ljust(h * w * 3, b"\0"), np.uint8).reshape(h, w, 3)
    kind = fdp.ConsumeIntInRange(0, 2)
    if kind == 0:  # the real writer, with any pose
        f = lambda: fdp.PickValueInList([0.0, -5.0, 1e308, float("nan"), float("inf"), fdp.ConsumeRegularFloat()])
        return png_with_pose(img, CameraPose(f(), f(), f(), f()), f())
    info = PngInfo()  # any text under the key: other JSON, other types, broken UTF-8, zTXt
    text = fdp.ConsumeUnicodeNoSurrogates(fdp.ConsumeIntInRange(0, 200)) if kind == 1 else json.dumps(
        {k: fdp.PickValueInList([1.5, "x", None, [1], {"a": 1}, 1e400, True]) for k in POSE_KEYS if fdp.ConsumeBool()})
    info.add_text(fdp.PickValueInList(["sitl-pose", "sitl-pose", "other"]), text, zip=fdp.ConsumeBool())
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", pnginfo=info)
    return buf.getvalue()


def _check_pose(p, what: str) -> None:
    check(p is None or (isinstance(p, dict) and all(
        isinstance(p.get(k), float) and math.isfinite(p[k]) for k in POSE_KEYS)),
        f"{what}: a pose the agent cannot use: {p!r}")


def fuzz_png_pose(data: bytes) -> None:
    """sitl.camera.read_png_pose on PNG bytes (byte 0: raw, raw with chunk CRCs fixed, or a PNG
    the real writer makes with fuzzer text): never raises, returns None or a usable pose;
    the agent's MavlinkCamera assembling it from ENCAPSULATED_DATA parts never raises and
    yields only 64x64 RGB frames."""
    import atheris
    from sitl.camera import read_png_pose
    if not data:
        return
    mode = data[0] % 3
    if mode == 0:
        png = data[1:]
    elif mode == 1:
        png = _fix_png_crcs(data[1:])
    else:
        png = _structured_png(atheris.FuzzedDataProvider(data[1:]))
    _check_pose(read_png_pose(png), "read_png_pose")
    dims = _png_dims(png)
    if dims is not None and dims[0] * dims[1] > 1 << 22:
        return  # cv2 would allocate W*H*3 first (see the report of issue 31); not fuzzed here
    from pymavlink.dialects.v20 import common as M
    from autonomy.flight.camera import MavlinkCamera
    cam = MavlinkCamera()
    parts = [png[i:i + 253] for i in range(0, len(png), 253)] or [b""]
    cam.feed(M.MAVLink_data_transmission_handshake_message(0, len(png), 0, 0, len(parts), 253, 0))
    order = list(range(len(parts)))
    if data[0] & 8:
        order.reverse()
    for k in order:  # a handshake announcing 0 bytes included (cv2.imdecode raised on it)
        cam.feed(M.MAVLink_encapsulated_data_message(k, parts[k].ljust(253, b"\0")))
    f = cam.take()
    if f is not None:
        check(f.image_rgb.shape == (64, 64, 3) and f.image_rgb.dtype == np.uint8, "frame of another shape")
        if f.pose is not None:
            check(all(math.isfinite(x) for x in (f.pose.north_m, f.pose.east_m, f.pose.down_m, f.pose.yaw_rad)),
                  "non-finite capture pose")


# ---- scenario and shim config files -------------------------------------------------------------

_EXTREMES = [0, -1, 1, 0.5, -0.0, 1e308, -1e308, 1e-308, 64, 65, 1 << 70, "x", True, None, "random", "corridor",
             "cul_de_sac", "lane", "dense", "inf", "nan"]


def _value(fdp, depth: int = 0):
    k = fdp.ConsumeIntInRange(0, 5)
    if k == 0 or depth > 2:
        return fdp.PickValueInList(_EXTREMES)
    if k == 1:
        return fdp.ConsumeRegularFloat()
    if k == 2:
        return [_value(fdp, depth + 1) for _ in range(fdp.ConsumeIntInRange(0, 3))]
    if k == 3:
        return {fdp.ConsumeUnicodeNoSurrogates(8): _value(fdp, depth + 1) for _ in range(fdp.ConsumeIntInRange(0, 2))}
    if k == 4:
        return [fdp.PickValueInList([-1e308, -1e6, -24.0, -4.0, 0.0, 4.0, 24.0, 1e6, 1e308, float("inf")]) for _ in range(2)]
    return fdp.ConsumeIntInRange(-(1 << 40), 1 << 40)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if v is None:
        return '""'
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def _structured_table(fdp, keys: list[str]) -> tuple[bytes, str]:
    table = {}
    for _ in range(fdp.ConsumeIntInRange(0, 8)):
        key = fdp.PickValueInList(keys) if fdp.ConsumeIntInRange(0, 7) else fdp.ConsumeUnicodeNoSurrogates(6)
        table[key] = _value(fdp)
    if fdp.ConsumeBool():
        return json.dumps(table).encode(), ".json"
    return "\n".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in table.items()).encode(), ".toml"


def _file_input(data: bytes, keys: list[str]) -> tuple[bytes, str]:
    import atheris
    if data[0] % 3 == 2:
        return _structured_table(atheris.FuzzedDataProvider(data[1:]), keys)
    return data[1:], (".json", ".toml")[data[0] % 3]


def fuzz_scenario(data: bytes) -> None:
    """sitl.world.load_scenario on a TOML/JSON file (raw bytes, or a table of the real keys with
    extreme values): only ScenarioError; what loads is finite, and a world drawn from it
    (generate_worlds, as sitl does at start) is drawn quickly with at most n_obstacles finite discs."""
    from dataclasses import fields
    from sitl.world import ScenarioConfig, ScenarioError, generate_worlds, load_scenario
    if not data:
        return
    text, suffix = _file_input(data, [f.name for f in fields(ScenarioConfig)] + ["base"])
    try:
        cfg = load_scenario(_file("scenario" + suffix, text))
    except ScenarioError:
        return
    check(isinstance(cfg, ScenarioConfig), f"load_scenario returned {type(cfg)}")
    w = generate_worlds(cfg, 1, np.random.default_rng(0), n_uavs=4)
    check(w.obstacle_ne_m.shape == (1, cfg.n_obstacles, 2), "world of another shape")
    check(bool(np.isfinite(w.obstacle_ne_m).all() and np.isfinite(w.obstacle_radius_m).all()), "non-finite world")


def fuzz_shim_config(data: bytes) -> None:
    """comms.radio.shim_config.load_config on a TOML/JSON file plus dotted overrides (the
    comms-shim --set form): only ValueError (what comms-shim reports as a config error)."""
    from comms.radio.shim_config import ShimConfig, load_config
    if not data:
        return
    over = {}
    if data[0] & 4:
        body = data[1:]
        cut = body.find(b"\n\n")
        if cut >= 0:  # a tail of dotted overrides: one "key=json" per line
            for line in body[cut + 2:].split(b"\n")[:4]:
                k, _, v = line.partition(b"=")
                try:
                    over[k.decode()] = json.loads(v)
                except ValueError:
                    over[k.decode(errors="replace")] = v.decode(errors="replace")
            data = data[:1] + body[:cut]
    text, suffix = _file_input(data, ["seed", "image_hold_s", "n_uavs", "leader_sysid", "max_endpoints", "channel",
                                      "snr", "loss", "latency", "bandwidth", "max_datagram_bytes"])
    try:
        cfg = load_config(_file("shim" + suffix, text), over)
    except ValueError:
        return
    check(isinstance(cfg, ShimConfig), f"load_config returned {type(cfg)}")


def fuzz_key_file(data: bytes) -> None:
    """load_key on a key file and parse_key on its bytes: only KeyError_; a key is 32 bytes, and
    load_key never returns the all-zero key (which disables signing)."""
    from comms.radio.signing import KEY_BYTES, KeyError_, load_key, parse_key
    try:
        k = parse_key(data)
        check(isinstance(k, bytes) and len(k) == KEY_BYTES, f"parse_key gave {k!r}")
    except KeyError_:
        pass
    try:
        k = load_key(_file("key", data))
    except KeyError_:
        return
    check(isinstance(k, bytes) and len(k) == KEY_BYTES and k != bytes(KEY_BYTES), f"load_key gave {k!r}")
