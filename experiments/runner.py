"""Run cells as Ray tasks, with a cache keyed by each cell's hash.

The key of a cell is its kind and parameters, the sha256 of every model file it reads and
its kind's ``CELL_VERSION``: a rerun computes only the cells whose inputs changed, and an
interrupted run resumes (each result is written as it arrives). ``ray.init()`` starts a
local Ray on this machine unless ``address`` names a cluster to join; each task runs torch
on one thread. ``executor="local"`` runs the cells one by one in this process (no Ray).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path

from .cells import CELL_VERSION, cell_models, run_cell, sha256_file
from .spec import Cell

__all__ = ["cache_key", "run_cells"]


def _resolve(path: str) -> str:
    from autonomy.flight.config import resolve_model_path
    return resolve_model_path(path)


def cache_key(cell: Cell, shas: dict[str, str]) -> str:
    blob = json.dumps({"cell": cell.key, "version": CELL_VERSION[cell.kind],
                       "models": {m: shas[m] for m in cell_models(cell.kind, cell.params)}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _task(kind: str, params: dict) -> dict:
    t = time.perf_counter()
    row = run_cell(kind, params)
    return {"row": row, "seconds": round(time.perf_counter() - t, 2), "host": os.uname().nodename}


def run_cells(cells: list[Cell], cache_dir: Path, *, executor: str = "ray", address: str | None = None,
              num_cpus: int | None = None, use_cache: bool = True, progress: bool = True) -> tuple[list[dict], dict]:
    """Results in the order of ``cells``: ``{"cell", "key", "models", "row", "seconds", "cached"}``."""
    from tqdm import tqdm

    cache_dir.mkdir(parents=True, exist_ok=True)
    paths = sorted({m for c in cells for m in cell_models(c.kind, c.params)})
    missing = [m for m in paths if not Path(_resolve(m)).exists()]
    if missing:
        raise FileNotFoundError(f"model files the cells need are missing: {missing}")
    shas = {m: sha256_file(_resolve(m)) for m in paths}
    results: list[dict | None] = [None] * len(cells)
    todo, same = [], {}  # same: cell indices waiting on an identical cell of another table
    for i, c in enumerate(cells):
        key = cache_key(c, shas)
        f = cache_dir / f"{key}.json"
        if use_cache and f.exists():
            results[i] = {**json.loads(f.read_text()), "cached": True}
        elif key in same:
            same[key].append(i)
        else:
            same[key] = []
            todo.append((i, c, key))
    n_same = sum(len(v) for v in same.values())
    stats = {"cells": len(cells), "cached": len(cells) - len(todo) - n_same, "computed": len(todo),
             "shared": n_same, "executor": executor, "ray_tasks": 0}
    bar = tqdm(total=len(cells), initial=stats["cached"], desc="experiments", unit="cell",
               file=sys.stderr, disable=not progress)

    def done(i: int, c: Cell, key: str, out: dict) -> None:
        rec = {"cell": {"kind": c.kind, "table": c.table, "params": c.params}, "key": key,
               "models": {m: shas[m] for m in cell_models(c.kind, c.params)}, **out}
        (cache_dir / f"{key}.json").write_text(json.dumps(rec, indent=1))
        results[i] = {**rec, "cached": False}
        for j in same[key]:  # the same measurement in another table: computed once
            results[j] = {**rec, "cell": {**rec["cell"], "table": cells[j].table}, "cached": False}
        bar.set_postfix_str(c.label[:60])
        bar.update(1 + len(same[key]))

    if todo and executor == "ray":
        import ray
        if not ray.is_initialized():
            kw = {"address": address} if address else {"num_cpus": num_cpus or os.cpu_count() or 1}
            # the workers import this project: run them from its root, quietly
            ray.init(**kw, include_dashboard=False, logging_level="ERROR", log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}})
        remote = ray.remote(num_cpus=1)(_task)
        pending = {remote.remote(c.kind, c.params): (i, c, key) for i, c, key in todo}
        stats["ray_tasks"] = len(pending)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i, c, key = pending.pop(ref)
                done(i, c, key, ray.get(ref))
    else:
        for i, c, key in todo:
            done(i, c, key, _task(c.kind, c.params))
    bar.close()
    return results, stats
