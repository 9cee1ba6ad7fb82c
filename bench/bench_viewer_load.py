"""How long Rerun's web viewer (headless Chromium, software WebGL) takes to hold a whole run.

    .venv/bin/python bench/bench_viewer_load.py runs/<run>            # run.rrd (compacted by swarm-review)
    .venv/bin/python bench/bench_viewer_load.py runs/<run> --parts    # + the per-process rrd/*.rrd together
    .venv/bin/python bench/bench_viewer_load.py --quick               # a tiny recording of its own (smoke)

Prints, per case, the file size, the chunk count and the wall seconds from opening the page
until the viewer holds every entity and the last sim_time of the file(s). A figure, never a test.
"""

import argparse
import sys
import time
from pathlib import Path

from rerun.chunk import RrdReader

from viz.web_check import WebViewer, find_chromium, recording_contents


def load_time(paths: list[Path], timeout_s: float) -> float:
    contents = [recording_contents(p) for p in paths]
    entities = sorted({e for c, _ in contents for e in c})
    end = max(t for _, t in contents if t is not None)
    t0 = time.monotonic()
    with WebViewer(paths) as wv:
        wv.wait_loaded(timeline="sim_time", until_ns=end, entities=entities, timeout_s=timeout_s)
    return time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?", default="")
    ap.add_argument("--quick", action="store_true", help="a tiny recording written here instead of a run (smoke)")
    ap.add_argument("--parts", action="store_true", help="also the per-process files opened together")
    ap.add_argument("--timeout", type=float, default=900.0)
    a = ap.parse_args()
    if a.quick:
        return _quick(a.timeout)
    if not a.run_dir:
        ap.error("give RUN_DIR (a swarm-review'ed run folder) or --quick")
    run = Path(a.run_dir)
    if not (run / "run.rrd").exists() or find_chromium() is None:
        print("bench_viewer_load: error: needs RUN_DIR/run.rrd (swarm-review) and chromium", file=sys.stderr)
        return 2
    cases = [("run.rrd (optimized)", [run / "run.rrd"])]
    if a.parts:
        cases.append(("rrd/*.rrd together", sorted((run / "rrd").glob("*.rrd"))))
    for name, paths in cases:
        size = sum(p.stat().st_size for p in paths) / 2**20
        chunks = sum(1 for p in paths for _ in RrdReader(p).stream())
        try:
            s = f"{load_time(paths, a.timeout):.0f} s"
        except TimeoutError:
            s = f"> {a.timeout:.0f} s (not loaded)"
        print(f"{name:24s} {size:5.1f} MiB {chunks:6d} chunks  loaded in {s}", flush=True)
    return 0


def _quick(timeout_s: float) -> int:
    """Smoke mode: writes and reads back a tiny recording (the figures' file statistics); the
    browser timing needs a real run (RUN_DIR) and takes minutes, so it is left to the full mode."""
    import tempfile

    import numpy as np
    import rerun as rr

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "tiny.rrd"
        t0 = time.perf_counter()
        rec = rr.RecordingStream("bench_viewer_load")
        rec.save(str(path))
        for k in range(20):
            rec.set_time("sim_time", duration=0.1 * k)
            rec.log("world/uav", rr.Points3D(np.random.default_rng(k).normal(size=(4, 3))))
        rec.flush()
        rec.disconnect()
        t1 = time.perf_counter()
        chunks = sum(1 for _ in RrdReader(path).stream())
        t2 = time.perf_counter()
        print(f"{'tiny recording (quick)':24s} {path.stat().st_size / 2**20:5.3f} MiB written in {1e3 * (t1 - t0):.1f} ms, "
              f"{chunks} chunks read back in {1e3 * (t2 - t1):.1f} ms "
              f"(viewer timing: give RUN_DIR; chromium {'found' if find_chromium() else 'missing'})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
