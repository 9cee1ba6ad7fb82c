"""The report: per table a CSV, a Markdown table and a plot; ``index.md`` and a self-contained
``index.html`` (plots inlined) with the provenance of every figure."""

from __future__ import annotations

import base64
import csv
import html
import json
import shlex
import subprocess
import textwrap
from pathlib import Path

import numpy as np

from .spec import Table

__all__ = ["write_report", "METRICS"]

METRICS = {
    "codec": ["psnr_db", "psnr_ci95", "ssim", "ssim_ci95", "images", "channel_uses"],
    "codec_pair": ["psnr_a_db", "psnr_a_ci95", "psnr_b_db", "psnr_b_ci95", "diff_db", "diff_ci95", "seed_means_a_db",
                   "seed_means_b_db", "images", "channel_uses"],
    "curve": ["runs", "points", "first", "last", "best"],
    "digital": ["psnr_db", "psnr_ci95", "ssim", "payload_bytes", "channel_uses", "n_fallback", "n_link_failures",
                "images"],
    "perception": ["precision", "recall", "position_error_mean_m", "position_error_p95_m", "false_positives_per_image",
                   "n_images", "map_final_precision", "map_final_recall", "map_position_error_mean_m",
                   "map_position_error_p95_m", "map_flights"],
    "formation": ["success_rate", "success_ci95", "collision_rate", "time_to_target_s", "formation_error_m",
                  "obstacle_source", "episodes"],
    "flight": ["result", "success", "time_to_target_s", "collisions", "min_separation_m", "missed_step_fraction"],
}


def _git_revision(root: Path) -> str:
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        # what the report writes (docs/, the Markdown it rewrites) does not make the code modified
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)docs", ":(exclude)*.md"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev or "unknown") + ("+modified" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
    if isinstance(v, (list, tuple)) and v and all(isinstance(x, (int, float)) for x in v):
        return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"  # an interval, or one figure per seed
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, str) and v.endswith(".pt"):
        return Path(v).stem
    return str(v)


def _rows(table: Table, results: list[dict]) -> tuple[list[str], list[list]]:
    cols = list(table.grid_axes) + [m for m in METRICS[table.kind] if m not in table.grid_axes]
    rows = []
    for r in results:
        vals = {**r["cell"]["params"], **r["row"]}
        rows.append([vals.get(c) for c in cols])
    return cols, rows


def _markdown(cols: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _plot_curves(table: Table, results: list[dict], path: Path) -> bool:
    """A curve table: one panel per cell (a model's metric), one line per training run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    together = bool(table.plot.get("together"))  # every cell's runs in one panel
    panels = [results] if together else [[r] for r in results]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels) + (2 if together else 0), 3.4), squeeze=False)
    for ax, cells in zip(axes[0], panels):
        for r in cells:
            for ser in r["row"]["series"]:
                ax.plot(ser["x"], ser["y"], "o-" if len(ser["x"]) < 12 else "-", ms=3,
                        lw=1.2 if "kept" in ser["label"] else 0.8, label=ser["label"])
        metrics = sorted({r["cell"]["params"]["metric"] for r in cells})
        ax.set_title(textwrap.fill(table.title, 60) if together else
                     f"{Path(cells[0]['cell']['params']['model']).stem}: {metrics[0]}", fontsize=8)
        ax.set_ylabel(", ".join(metrics), fontsize=8)
        ax.set_xlabel(table.plot.get("x", "training round / iteration"))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _plot(table: Table, results: list[dict], path: Path) -> bool:
    spec = table.plot
    if table.kind == "curve" and results:
        return _plot_curves(table, results, path)
    if not spec or not results:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x, y, series, ci, facet = spec["x"], spec["y"], spec.get("series"), spec.get("ci"), spec.get("facet")
    recs = [{**r["cell"]["params"], **r["row"]} for r in results]
    facets = sorted({str(r.get(facet)) for r in recs}) if facet else [None]
    fig, axes = plt.subplots(1, len(facets), figsize=(4.2 * len(facets), 3.4), squeeze=False, sharey=True)
    for ax, fv in zip(axes[0], facets):
        sub = [r for r in recs if facet is None or str(r.get(facet)) == fv]
        groups = sorted({_fmt(r.get(series)) for r in sub}) if series else [None]
        for gi, g in enumerate(groups):
            pts = [r for r in sub if series is None or _fmt(r.get(series)) == g]
            xs = sorted({r[x] for r in pts}, key=lambda v: (isinstance(v, str), v))
            ym = [float(np.mean([float(r[y]) for r in pts if r[x] == xv and r.get(y) is not None] or [np.nan]))
                  for xv in xs]
            lab = [_fmt(v) for v in xs]
            if spec.get("bar"):
                w = 0.8 / len(groups)
                pos = np.arange(len(xs)) + gi * w
                ax.bar(pos, ym, width=w, label=g)
                ax.set_xticks(np.arange(len(xs)) + 0.4 - w / 2, lab, rotation=15)
            else:
                ax.plot(lab if any(isinstance(v, str) for v in xs) else xs, ym, "o-", label=g)
            if ci:
                lo = [next((r[ci][0] for r in pts if r[x] == xv and r.get(ci)), np.nan) for xv in xs]
                hi = [next((r[ci][1] for r in pts if r[x] == xv and r.get(ci)), np.nan) for xv in xs]
                xpos = (np.arange(len(xs)) + gi * (0.8 / len(groups))) if spec.get("bar") else \
                    (lab if any(isinstance(v, str) for v in xs) else xs)
                err = np.clip(np.array([np.subtract(ym, lo), np.subtract(hi, ym)]), 0, None)
                ax.errorbar(xpos, ym, yerr=err, fmt="none", ecolor="k", capsize=3, lw=0.8)
        ax.set_xlabel(x)
        ax.set_title(f"{facet} = {fv}" if facet else textwrap.fill(table.title, 48), fontsize=8)
        ax.grid(alpha=0.3)
        if series:
            ax.legend(fontsize=7)
    axes[0][0].set_ylabel(y)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _section(t: Table, res: list[dict], rep: Path, profile: str, rev: str, experiments_file: str) -> dict:
    """One table's files (CSV, Markdown, PNG) and its record: the report's section in Markdown
    and HTML, its rows and its cells."""
    cols, rows = _rows(t, res)
    with open(rep / "tables" / f"{t.name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows([[json.dumps(v) if isinstance(v, (list, dict)) else v for v in row] for row in rows])
    table_md = _markdown(cols, rows)
    (rep / "tables" / f"{t.name}.md").write_text(table_md + "\n")
    img = rep / "img" / f"{t.name}.png"
    has_plot = _plot(t, res, img)
    models = sorted({(m, s) for r in res for m, s in r["models"].items()})
    fixed = {k: v for k, v in (t.cells[0].params.items() if t.cells else []) if k not in t.grid_axes}
    cmd = shlex.join(["swarm-experiments", "--profile", profile, "--only", t.name]
                     + (["--file", experiments_file] if experiments_file != "default" else []))
    seconds = sum(r.get("seconds", 0) for r in res)
    prov = [f"- cells: {len(res)} over {', '.join(t.grid_axes) or 'no grid'}; fixed: "
            + ", ".join(f"{k}={_fmt(v)}" for k, v in fixed.items()),
            "- models: " + "; ".join(f"`{m}` sha256 `{s[:16]}`" for m, s in models),
            f"- revision `{rev}`; compute {seconds:.0f} s; cache keys "
            + ", ".join(f"`{r['key'][:8]}`" for r in res[:6]) + (" ..." if len(res) > 6 else ""),
            f"- rebuild: `{cmd}`"]
    md = [f"## {t.title}", "", table_md, ""] + ([f"![{t.title}](img/{t.name}.png)", ""] if has_plot else []) \
        + prov + [""]
    img_html = ""
    if has_plot:
        img_html = f'<img alt="{html.escape(t.title)}" src="data:image/png;base64,' \
                   f'{base64.b64encode(img.read_bytes()).decode()}">'
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>" for row in rows)
    part_html = (f"<h2>{html.escape(t.title)}</h2><table><tr>{head}</tr>{body}</table>{img_html}"
                 "<ul>" + "".join(f"<li>{html.escape(p[2:])}</li>" for p in prov) + "</ul>")
    return {"title": t.title, "kind": t.kind, "revision": rev, "columns": cols, "rows": rows,
            "plot": f"img/{t.name}.png" if has_plot else None, "rebuild": cmd, "md": "\n".join(md),
            "html": part_html,
            "cells": [{"params": r["cell"]["params"], "key": r["key"], "models": r["models"], "row": r["row"],
                       "seconds": r.get("seconds")} for r in res]}


def write_report(out: Path, profile: str, tables: list[Table], results: list[dict], stats: dict, *,
                 experiments_file: str, root: Path, profile_tables: list[str] | None = None) -> Path:
    """Write the tables run (``tables``, their ``results`` in order) and the report around them.

    A run of some tables (``--only``) keeps the profile's other tables from the report already
    there (each with the revision it was made at), so the report stays whole; ``profile_tables``
    gives the profile's table order."""
    rep = out / "report"
    (rep / "tables").mkdir(parents=True, exist_ok=True)
    rev = _git_revision(root)
    sections: dict[str, dict] = {}
    old = rep / "report.json"
    if stats.get("only") and old.exists():
        prev = json.loads(old.read_text())
        if prev.get("profile") == profile:
            sections = {k: v for k, v in prev.get("tables", {}).items() if "md" in v}
    i = 0
    for t in tables:
        sections[t.name] = _section(t, results[i:i + len(t.cells)], rep, profile, rev, experiments_file)
        i += len(t.cells)
    order = [n for n in (profile_tables or []) if n in sections] + [n for n in sections if n not in
                                                                     (profile_tables or [])]
    kept = [n for n in order if n not in {t.name for t in tables}]
    head = (f"Code revision `{rev}`; experiments file `{experiments_file}`; {stats['cells']} cells "
            f"({stats['computed']} computed, {stats['cached']} from the cache"
            + (f", {stats['shared']} the same as another table's" if stats.get("shared") else "")
            + f"; {stats['ray_tasks']} Ray tasks); "
            f"wall time {stats.get('wall_s', 0):.0f} s; the report's cells took "
            f"{sum(r.get('seconds') or 0 for sec in sections.values() for r in sec['cells']):.0f} task-seconds "
            "when they were computed."
            + (f" This run made the tables {', '.join(stats['only'])} (`--only`)" if stats.get("only") else "")
            + (f"; {', '.join(kept)} come from earlier runs, at the revision each names." if kept else
               ("." if stats.get("only") else "")))
    md = [f"# Experiments report: profile `{profile}`", "", head, ""] + [sections[n]["md"] for n in order]
    (rep / "index.md").write_text("\n".join(md))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse;"
             "font-size:12px}td,th{border:1px solid #ccc;padding:2px 6px}img{max-width:100%}")
    (rep / "index.html").write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>Experiments: {profile}"
                                    f"</title><style>{style}</style></head><body><h1>Experiments report: {profile}</h1>"
                                    f"<p>{html.escape(head)}</p>{''.join(sections[n]['html'] for n in order)}"
                                    "</body></html>")
    for f in [*(rep / "tables").glob("*"), *(rep / "img").glob("*.png")]:
        if f.stem not in sections:  # a table the profile no longer has
            f.unlink()
    record = {"profile": profile, "revision": rev, "stats": stats, "tables": {n: sections[n] for n in order}}
    (rep / "report.json").write_text(json.dumps(record, indent=1, default=str))
    return rep
