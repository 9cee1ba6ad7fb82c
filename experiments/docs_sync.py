"""The docs take their tables and plots from the report: marked blocks, rewritten by the report.

A Markdown file marks where a report table goes::

    <!-- report:codec_awgn -->
    (written by swarm-experiments: the table, its plot and where it came from)
    <!-- /report:codec_awgn -->

``swarm-experiments`` rewrites every marked block of ``<out>/*.md`` whose table its report
has (``--no-docs`` leaves them), so no figure of a marked table is copied by hand;
``tests/test_docs_report.py`` fails when a block differs from what the shipped report renders.
Prose around the blocks stays the author's.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

__all__ = ["BLOCK", "render_block", "sync_docs", "stale_blocks"]

BLOCK = re.compile(r"(<!-- report:(?P<name>[A-Za-z_][\w.-]*) -->\n)(?P<body>.*?)(<!-- /report:(?P=name) -->)", re.S)


def render_block(name: str, table: dict, doc: Path, report_dir: Path) -> str:
    """The body of ``name``'s block in ``doc``: the table, its plot (linked relative to ``doc``)
    and a line saying which revision made it and which command rebuilds it."""
    from .report import _markdown

    lines = [_markdown(table["columns"], table["rows"]), ""]
    if table.get("plot"):
        rel = os.path.relpath(report_dir / table["plot"], doc.parent).replace(os.sep, "/")
        lines += [f"![{table['title']}]({rel})", ""]
    lines += [f"*{table['title']}.* From the experiments report at revision `{table.get('revision', '?')}`; "
              f"rebuild: `{table['rebuild']}`.", ""]
    return "\n".join(lines)


def _blocks(text: str, doc: Path, record: dict, report_dir: Path):
    """Each marked block of ``doc`` (its ``text``) and what the report renders there (None: the
    report has no such table)."""
    for m in BLOCK.finditer(text):
        table = record["tables"].get(m["name"])
        yield m, (render_block(m["name"], table, doc, report_dir) if table else None)


def sync_docs(report_dir: Path, docs: list[Path]) -> tuple[dict[str, list[str]], list[str]]:
    """Rewrite the marked blocks of ``docs`` from ``report_dir/report.json``. Returns the
    blocks rewritten per file and the blocks whose table the report does not have."""
    record = json.loads((report_dir / "report.json").read_text())
    changed: dict[str, list[str]] = {}
    missing: list[str] = []
    for doc in docs:
        text = doc.read_text()
        out, pos = [], 0
        for m, body in _blocks(text, doc, record, report_dir):
            if body is None:
                missing.append(f"{doc.name}: {m['name']}")
                continue
            out += [text[pos:m.start("body")], body]
            pos = m.end("body")
            if m["body"] != body:
                changed.setdefault(str(doc), []).append(m["name"])
        if str(doc) in changed:
            doc.write_text("".join(out) + text[pos:])
    return changed, missing


def stale_blocks(report_dir: Path, docs: list[Path]) -> list[str]:
    """The marked blocks that differ from what the report renders (or whose table it lacks)."""
    record = json.loads((report_dir / "report.json").read_text())
    return [f"{doc.name}: {m['name']}" + ("" if body is not None else " (not in the report)")
            for doc in docs for m, body in _blocks(doc.read_text(), doc, record, report_dir) if m["body"] != body]
