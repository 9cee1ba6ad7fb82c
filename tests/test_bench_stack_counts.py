"""bench_stack's control-step accounting on synthetic timestamps: every step that did not
happen on time (late, skipped or merged) is missed. Once, 30 % of the expected steps never
ran while the benchmark reported 0 missed deadlines; these tests fail on that."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_stack", ROOT / "bench" / "bench_stack.py")
bench_stack = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_stack)
classify, summarise = bench_stack.classify_control_steps, bench_stack.summarise_control_steps
P = 0.1


def test_on_time_late_and_skipped():
    r = classify(10, [0.01] * 6 + [0.15, 0.35], P)
    assert (r["expected"], r["ran"], r["on_time"], r["late"], r["skipped"], r["missed"]) == (10, 8, 6, 2, 2, 4)
    assert r["missed_fraction"] == pytest.approx(0.4)
    assert np.allclose(sorted(r["late_by_s"]), [0.05, 0.25])


def test_steps_that_never_ran_are_missed_even_if_every_one_that_ran_was_fast():
    # the old figure: 3095 of ~4390 expected steps ran, each well inside 100 ms -> "0 missed"
    r = classify(4390, [0.02] * 3095, P)
    assert r["late"] == 0 and r["skipped"] == 4390 - 3095
    assert r["missed_fraction"] == pytest.approx((4390 - 3095) / 4390)


def test_a_step_exactly_at_the_deadline_is_on_time_and_unknown_latency_is_not_on_time():
    r = classify(3, [P, P + 1e-6, math.nan], P)
    assert (r["on_time"], r["late"], r["unknown"], r["skipped"]) == (1, 1, 1, 0)
    assert r["missed"] == 1  # the unknown one ran; it is neither on time nor missed


def test_summary_worst_mean_and_histogram_cover_every_expected_step():
    per = [classify(10, [0.01] * 10, P), classify(10, [0.01] * 5 + [0.12, 0.25, 0.7], P)]
    s = summarise(per)
    assert s["missed_fraction_worst"] == pytest.approx(0.5) and s["worst_uav"] == 1
    assert s["missed_fraction_mean"] == pytest.approx(0.25)
    h = s["histogram"]
    assert h["on time"] == 15 and h["skipped"] == 2
    assert h["late 0-50 ms"] == 1 and h["late 100-200 ms"] == 1 and h["late 500-1000 ms"] == 1
    assert sum(h.values()) == s["expected"] == 20
    assert s["latency_ms"]["max"] == pytest.approx(700.0)


def _run_folder(tmp_path: Path, *, with_control: bool) -> Path:
    """Two UAVs at 5 m from t = 1 s to t = 3 s; UAV 0 answers every 10 Hz step in 20 ms, UAV 1
    answers every other step, one of them 150 ms late."""
    rows = []
    for k in range(0, 151):  # 50 Hz truth rows, 0..3 s
        t = round(k * 0.02, 3)
        z = -5.0 if t >= 1.0 else -1.0
        row = {"t_s": t, "wall_s": t, "pos_ned_m": [[0, 0, z], [2, 0, z]], "contacts": []}
        if with_control and k % 5 == 0:
            ctl = [[0, t, 20.0, None]]
            if k % 10 == 0:
                ctl.append([1, t, 150.0 if k == 100 else 30.0, None])
            else:
                ctl.append([1, t, None, 80.0])
            row["control"] = ctl
        rows.append(row)
    (tmp_path / "truth.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "agents").mkdir()
    for i in range(2):
        recs = [{"t_s": round(k * 0.1, 3), "step_ms": 5.0} for k in range(0, 31) if i == 0 or k % 2 == 0]
        (tmp_path / "agents" / f"agent_{i}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return tmp_path


def test_run_folder_with_sitl_evidence(tmp_path):
    run = _run_folder(tmp_path, with_control=True)
    per, info = bench_stack.control_steps_of_run(run, 2, altitude_m=5.0, end_s=3.0)
    assert info["evidence"] == "sitl" and info["window_s"] == (1.0, 2.9)
    assert [r["expected"] for r in per] == [19, 19]
    assert (per[0]["on_time"], per[0]["late"], per[0]["skipped"]) == (19, 0, 0)
    # UAV 1: steps at 1.0, 1.2, ... 2.8 ran (10), the one at 2.0 late; 9 skipped
    assert (per[1]["on_time"], per[1]["late"], per[1]["skipped"]) == (9, 1, 9)
    assert per[1]["missed_fraction"] == pytest.approx(10 / 19)


def test_run_folder_without_sitl_evidence_falls_back_to_the_agent_logs(tmp_path):
    run = _run_folder(tmp_path, with_control=False)
    per, info = bench_stack.control_steps_of_run(run, 2, altitude_m=5.0, end_s=3.0)
    assert info["evidence"] == "agent logs"
    assert [r["ran"] for r in per] == [19, 10] and [r["skipped"] for r in per] == [0, 9]
    assert per[0]["on_time"] == 0 and per[0]["unknown"] == 19  # the agents cannot tell lateness
