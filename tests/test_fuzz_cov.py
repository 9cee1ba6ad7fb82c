"""CI side of the coverage-guided fuzzing (issue 31; bench/fuzz_cov.py runs the long version):
every harness of tests/fuzz_cov over its seed corpus plus a fixed number of deterministic
mutations of it, failing on any crash or invariant failure; one libFuzzer (atheris) run for a
fixed number of executions; and one regression test per crash found, its input in
tests/fuzz_cov/crashes/<target>/ (all fixed: a failing input fails the suite)."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("atheris")

from tests.fuzz_cov import CORPUS_DIR, CRASH_DIR, TARGETS, target  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MUTATIONS = 150  # per target: about 40 s for all twelve on this machine


def _mutate(rnd: random.Random, data: bytes, seeds: list[bytes]) -> bytes:
    b = bytearray(data)
    for _ in range(rnd.randint(1, 4)):
        op = rnd.randrange(5)
        if op == 0 and b:
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        elif op == 1 and b:
            del b[rnd.randrange(len(b)):]
        elif op == 2:
            b[rnd.randrange(len(b) + 1):0] = bytes(rnd.randrange(256) for _ in range(rnd.randint(1, 8)))
        elif op == 3 and seeds:
            other = rnd.choice(seeds)
            cut = rnd.randrange(len(b) + 1)
            b = b[:cut] + other[rnd.randrange(len(other) + 1):]
        elif b:
            i = rnd.randrange(len(b))
            b[i] = rnd.choice((0, 1, 0x7F, 0x80, 0xFF, 0xFD))
    return bytes(b)


@pytest.mark.parametrize("name", list(TARGETS))
def test_harness_holds_over_corpus_and_mutations(name):
    fn = target(name)
    seeds = [p.read_bytes() for p in sorted((CORPUS_DIR / name).glob("*"))]
    assert seeds, f"no seed corpus for {name} (scripts/record_fuzz_corpus.py)"
    rnd = random.Random(31)
    inputs = seeds + [_mutate(rnd, rnd.choice(seeds), seeds) for _ in range(MUTATIONS)]
    inputs += [bytes([k]) + bytes(rnd.randrange(256) for _ in range(rnd.randrange(300))) for k in range(8)]
    for data in inputs:
        fn(data)


def test_libfuzzer_run_for_fixed_executions(tmp_path):
    """bench/fuzz_cov.py under atheris for 300 executions of one target: no crash, coverage seen."""
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "fuzz_cov.py"), "--target", "payload", "--runs", "300",
                        "--seconds", "120", "--corpus", str(tmp_path / "c"), "--artifacts", str(tmp_path / "a")],
                       capture_output=True, text=True, timeout=240, cwd=ROOT)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0 and out["crashes"] == 0, r.stdout[-3000:]
    assert out["executions"] >= 300 and out["cov"] and out["cov"] > 50, out


def _crashes():
    return [pytest.param(p, id=f"{p.parent.name}/{p.name}") for p in sorted(CRASH_DIR.rglob("*")) if p.is_file()]


@pytest.mark.parametrize("path", _crashes())
def test_crash_found_and_fixed(path):
    target(path.parent.name)(path.read_bytes())


def test_payload_header_refuses_more_fragments_than_u16():
    from comms.radio.payload import Footprint, LeaderPose, PayloadError, PayloadHeader
    with pytest.raises(PayloadError, match="65535"):  # was: accepted, then pack_header raised struct.error
        PayloadHeader(image_id=1, capture_time_us=0, pose=LeaderPose(0, 0, 0, 0),
                      footprint=Footprint(((0, 0), (0, 1), (1, 1), (1, 0))), scheme=0,
                      symbol_count=1 << 24, bits_per_symbol=16, scale=1.0)


def test_camera_refuses_a_png_chunk_longer_than_the_frame():
    """A 970-byte frame whose tEXt chunk declares 4 278 190 165 bytes: OpenCV's PNG reader
    allocated the declared length (4.1 GB peak RSS, the bench run's OOM); the camera now drops
    it before cv2 sees it, and still decodes a genuine frame."""
    import numpy as np
    from pymavlink.dialects.v20 import common as M

    from autonomy.flight.camera import MavlinkCamera, _png_too_large
    from sitl.camera import CameraPose, png_with_pose
    from tests.fuzz_cov.t_files import _fix_png_crcs
    data = (CRASH_DIR / "png_pose" / "chunk_length_4gb").read_bytes()
    bad = _fix_png_crcs(data[1:])
    good = png_with_pose(np.zeros((64, 64, 3), np.uint8), CameraPose(1.0, 2.0, -5.0, 0.0), 3.0)
    assert _png_too_large(bad) and not _png_too_large(good)
    for png, frames, dropped in ((bad, 0, 1), (good, 1, 0)):
        cam = MavlinkCamera()
        parts = [png[i:i + 253] for i in range(0, len(png), 253)]
        cam.feed(M.MAVLink_data_transmission_handshake_message(0, len(png), 0, 0, len(parts), 253, 0))
        for k, part in enumerate(parts):
            cam.feed(M.MAVLink_encapsulated_data_message(k, part.ljust(253, b"\0")))
        assert (cam.frames, cam.dropped) == (frames, dropped)


def test_reassembly_refuses_a_header_announcing_an_oversize_image():
    """One header announcing 2^23-2^24 symbols made delivery allocate ~100-200 MB (the bench run's OOM,
    2.1 GB over a libFuzzer run): refused and counted, an ordinary image still delivered."""
    import numpy as np

    from comms.radio.framing import build_header_fragment, fragment_payload
    from comms.radio.payload import Footprint, LeaderPose, Payload, PayloadHeader, Scheme
    from comms.radio.reassembly import Reassembler
    pose, fp = LeaderPose(1.0, 2.0, -5.0, 0.0), Footprint(((0.0, 0.0),) * 4)

    def header(n, image_id):
        return PayloadHeader(image_id=image_id, scheme=Scheme.SEMANTIC, capture_time_us=0, pose=pose, footprint=fp,
                             symbol_count=n, bits_per_symbol=8, scale=1.0)
    ra = Reassembler()
    assert ra.push(1, build_header_fragment(header(1 << 23, 7)), 0.0) == []
    assert ra.stats.dropped["oversize_header"] == 1
    p = Payload(header(1024, 8), np.arange(1024, dtype=np.uint16) % 256)
    out = [ev for f in fragment_payload(p) for ev in ra.push(1, f, 0.1)]
    assert len(out) == 1 and out[0].received_mask.all()
