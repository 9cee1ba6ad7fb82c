"""Issue 29's summary: each codec against the best digital scheme at the same channel uses, per
channel and SNR, from one ``codec-eval`` table (nothing is measured here).

    .venv/bin/python -m experiments.codec_vs_digital docs/eval/issue29/results.json

The table's codec rows and digital rows must share their views and SNR grid (``codec-eval``
runs both on its fixed evaluation views). Prints one Markdown table: the best digital scheme
(of every LDPC/QAM scheme in the table) and its PSNR and SSIM, the codec's, the margin, and the
issue's verdicts: codec >= best digital + 1 dB and SSIM >= digital's at 512 uses; codec >= best
digital at 1152 uses.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["summary_rows", "main"]


def summary_rows(rows: list[dict]) -> list[dict]:
    best: dict[tuple, dict] = {}
    for r in rows:
        if r["family"] != "digital":
            continue
        key = (int(r["channel_uses"]), r["channel"], float(r["snr_db"]))
        if key not in best or r["psnr_db"] > best[key]["psnr_db"]:
            best[key] = r
    out = []
    for r in rows:
        if r["family"] == "digital":
            continue
        uses = int(r["channel_uses"])
        d = best.get((uses, r["channel"], float(r["snr_db"])))
        if d is None:
            continue
        need = 1.0 if uses == 512 else 0.0
        out.append({"codec": r["scheme"], "channel": r["channel"], "channel_uses": uses, "snr_db": float(r["snr_db"]),
                    "digital": d["scheme"], "digital_psnr_db": d["psnr_db"], "digital_ssim": d["ssim"],
                    "codec_psnr_db": r["psnr_db"], "codec_ssim": r["ssim"], "margin_db": r["psnr_db"] - d["psnr_db"],
                    "psnr_target": r["psnr_db"] >= d["psnr_db"] + need, "ssim_target": r["ssim"] >= d["ssim"]})
    return sorted(out, key=lambda r: (r["codec"], r["channel"], r["snr_db"]))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rows = json.loads(Path(argv[0] if argv else "docs/eval/issue29/results.json").read_text())
    print("| codec | channel | uses | snr_db | best digital | digital psnr / ssim | codec psnr / ssim | margin_db | "
          "psnr target | ssim target |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in summary_rows(rows):
        print(f"| {r['codec']} | {r['channel']} | {r['channel_uses']} | {r['snr_db']:g} | {r['digital']} | "
              f"{r['digital_psnr_db']:.2f} / {r['digital_ssim']:.3f} | {r['codec_psnr_db']:.2f} / {r['codec_ssim']:.3f} | "
              f"{r['margin_db']:+.2f} | {'met' if r['psnr_target'] else 'missed'} | "
              f"{'met' if r['ssim_target'] else 'missed'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
