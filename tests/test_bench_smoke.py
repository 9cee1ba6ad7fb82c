"""Every benchmark runs with its smallest sizes (``--quick``) and prints its figures, so that
they cannot rot unseen (bench_env once broke on a renamed mpe2 environment). No figure is
checked against a number: speed depends on the machine; only that the script ran and printed
figures."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHES = sorted(p.name for p in (ROOT / "bench").glob("bench_*.py"))
NUMBER = re.compile(r"\d+\.\d+|\d{2,}")


def test_every_benchmark_has_a_quick_mode():
    assert BENCHES, "no benchmarks found"
    for name in BENCHES:
        assert "--quick" in (ROOT / "bench" / name).read_text(), f"{name} has no --quick smoke mode"


@pytest.mark.slow
@pytest.mark.parametrize("name", BENCHES)
def test_benchmark_quick_runs_and_prints_figures(name):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, f"bench/{name}", "--quick"], cwd=ROOT, capture_output=True, text=True,
                       timeout=280, env=env)
    assert r.returncode == 0, f"{name} --quick failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    assert len(NUMBER.findall(r.stdout)) >= 3, f"{name} printed no figures:\n{r.stdout[-2000:]}"
