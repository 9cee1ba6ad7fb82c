"""``swarm-experiments``: run a profile of the experiments file and write the report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .spec import DEFAULT_FILE, SpecError, load_profile

ROOT = Path(__file__).resolve().parent.parent


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm-experiments", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Regenerate the evaluation's tables and figures: the cells of one profile of an experiments "
                    "file run as Ray tasks (cached by their hash: a rerun computes only what changed), then one "
                    "report with provenance per figure (<out>/report/index.md and index.html).")
    p.add_argument("--profile", default="quick", help="profile of the experiments file (the default file has "
                                                       "quick: about a minute; full: the shipped evaluation, "
                                                       "about 45 minutes from an empty cache on 2 cores)")
    p.add_argument("--file", default="", help=f"experiments file (TOML; default {DEFAULT_FILE.relative_to(ROOT)})")
    p.add_argument("--out", default="docs", help="the report goes to OUT/report/")
    p.add_argument("--cache", default="runs/experiments_cache", help="cell results by hash")
    p.add_argument("--no-cache", action="store_true", help="recompute every cell (the cache is still written)")
    p.add_argument("--only", nargs="+", default=[], metavar="TABLE",
                   help="run only these tables (the report keeps the profile's others from its last run)")
    p.add_argument("--executor", choices=("ray", "local"), default="ray",
                   help="ray: cells as Ray tasks; local: one by one in this process")
    p.add_argument("--address", default="", help="join this Ray cluster (default: start Ray on this machine)")
    p.add_argument("--num-cpus", type=int, default=0, help="CPUs of the local Ray (0: all)")
    p.add_argument("--no-docs", action="store_true",
                   help="leave the marked report blocks of OUT/*.md as they are (experiments/docs_sync.py)")
    p.add_argument("--list", action="store_true", help="list the profile's tables and cells, run nothing")
    return p


def _shown(path: str) -> str:
    """The experiments file as the report names it: relative to the project where it lies
    inside, else its name only (a report is shipped; no machine's paths in it)."""
    if not path:
        return "default"
    p = Path(path).resolve()
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return p.name


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        tables = load_profile(a.profile, a.file or None)
        profile_tables = [t.name for t in tables]
        if a.only:
            names = {t.name for t in tables}
            if unknown := [n for n in a.only if n not in names]:
                raise SpecError(f"--only: no table {unknown} in profile {a.profile!r}; it has {sorted(names)}")
            tables = [t for t in tables if t.name in a.only]
    except SpecError as e:
        print(f"swarm-experiments: error: {e}", file=sys.stderr)
        return 2
    cells = [c for t in tables for c in t.cells]
    if a.list:
        for t in tables:
            print(f"{t.name} ({t.kind}, {len(t.cells)} cells): {t.title}")
            for c in t.cells:
                print(f"    {c.key}  {c.label}")
        return 0
    if a.executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            print("swarm-experiments: error: Ray is not installed (pip install 'ray>=2.9'), or use --executor local",
                  file=sys.stderr)
            return 2
    from .report import write_report
    from .runner import run_cells

    t0 = time.monotonic()
    try:
        results, stats = run_cells(cells, Path(a.cache), executor=a.executor, address=a.address or None,
                                   num_cpus=a.num_cpus or None, use_cache=not a.no_cache)
    except (FileNotFoundError, ValueError) as e:
        print(f"swarm-experiments: error: {e}", file=sys.stderr)
        return 2
    stats["wall_s"] = round(time.monotonic() - t0, 1)
    stats["only"] = list(a.only)
    rep = write_report(Path(a.out), a.profile, tables, results, stats, experiments_file=_shown(a.file), root=ROOT,
                       profile_tables=profile_tables)
    if not a.no_docs:
        from .docs_sync import sync_docs
        changed, missing = sync_docs(rep, sorted(Path(a.out).glob("*.md")))
        for doc, names in changed.items():
            print(f"swarm-experiments: {doc}: rewrote {', '.join(names)}")
        if missing:
            print(f"swarm-experiments: blocks whose table the report lacks (left as they are): {', '.join(missing)}")
    shared = f"{stats['shared']} the same as another table's, " if stats.get("shared") else ""
    print(f"swarm-experiments: {stats['cells']} cells ({stats['computed']} computed, {stats['cached']} cached, {shared}"
          f"{stats['ray_tasks']} Ray tasks) in {stats['wall_s']:.0f} s; report {rep / 'index.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
