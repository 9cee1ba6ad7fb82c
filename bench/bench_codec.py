"""Benchmark of the shipped semantic codecs: encode / decode time per image on one thread,
payload bytes, parameters and file sizes. Prints figures; asserts nothing.

    .venv/bin/python bench/bench_codec.py [models/codec_ppo.pt ...] [--repeats 300]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from comms.codec.semantic import load_codec
from comms.codec.weights import manifest_path

__all__ = ["time_per_image_ms", "main"]


def time_per_image_ms(fn, batch: int, repeats: int) -> tuple[float, float]:
    """Median and 90th percentile of ``fn()`` wall time per image, after a warm-up."""
    for _ in range(10):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3 / batch)
    ts.sort()
    return statistics.median(ts), ts[int(0.9 * (len(ts) - 1))]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("codecs", nargs="*", default=sorted(str(x) for x in Path("models").glob("codec_*.pt")))
    p.add_argument("--repeats", type=int, default=300)
    p.add_argument("--quick", action="store_true", help="smoke run: 5 repeats (figures are not meaningful)")
    args = p.parse_args(argv)
    if args.quick:
        args.repeats = 5
    torch.set_num_threads(1)  # the per-image target is on one thread
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'codec':<16} {'batch':>5} {'enc ms/img (p50/p90)':>22} {'dec ms/img (p50/p90)':>22} "
          f"{'payload B':>9} {'params':>8} {'file kB':>8}")
    for path in args.codecs:
        c = load_codec(path)
        size_kb = (Path(path).stat().st_size + manifest_path(path).stat().st_size) / 1e3
        for batch in (1, 16):
            img = rng.integers(0, 256, (batch, c.config.image_height_px, c.config.image_width_px, 3), np.uint8)
            sym = c.encode(img)
            e50, e90 = time_per_image_ms(lambda: c.encode(img), batch, args.repeats)
            d50, d90 = time_per_image_ms(lambda: c.decode(sym), batch, args.repeats)
            print(f"{Path(path).stem:<16} {batch:>5} {e50:>13.3f} / {e90:<6.3f} {d50:>13.3f} / {d90:<6.3f} "
                  f"{c.config.payload_bytes:>9} {c.n_parameters:>8} {size_kb:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
