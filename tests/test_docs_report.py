"""The docs take their tables from the experiments report, and the report's curves from the
runs: the marked blocks of docs/*.md are what the shipped report renders, no hand copy."""

import json
import shutil
from pathlib import Path

from experiments.curves import collect, curve_series
from experiments.docs_sync import stale_blocks, sync_docs
from experiments.spec import load_profile

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
REPORT = DOCS / "report"


def _blocks(doc: Path) -> list[str]:
    import re
    return re.findall(r"<!-- report:([A-Za-z_][\w.-]*) -->", doc.read_text())


def test_the_docs_tables_are_the_shipped_reports():
    docs = sorted(DOCS.glob("*.md"))
    assert stale_blocks(REPORT, docs) == []  # rerun swarm-experiments (it rewrites them), never edit by hand
    marked = {n for d in docs for n in _blocks(d)}
    # every table of the full profile is in the docs, and the report holds all of them
    full = {t.name for t in load_profile("full")}
    assert marked == full, (full - marked, marked - full)
    record = json.loads((REPORT / "report.json").read_text())
    assert record["profile"] == "full" and set(record["tables"]) == full
    assert "report/index.md" in (ROOT / "README.md").read_text()


def test_sync_restores_a_hand_edited_block_and_leaves_unknown_ones(tmp_path):
    rep = tmp_path / "docs" / "report"
    shutil.copytree(REPORT, rep)
    doc = tmp_path / "docs" / "codec.md"
    shutil.copy(DOCS / "codec.md", doc)
    assert "codec_awgn" in _blocks(doc)
    text = doc.read_text()
    start = text.index("<!-- report:codec_awgn -->")
    edited = text[:start] + text[start:].replace("| ", "| 99.9", 1)
    doc.write_text(edited + "\n<!-- report:no_such_table -->\nmine\n<!-- /report:no_such_table -->\n")
    assert stale_blocks(rep, [doc]) == ["codec.md: codec_awgn", "codec.md: no_such_table (not in the report)"]
    changed, missing = sync_docs(rep, [doc])
    assert changed == {str(doc): ["codec_awgn"]} and missing == ["codec.md: no_such_table"]
    after = doc.read_text()
    assert after.startswith(text) and after.endswith("<!-- report:no_such_table -->\nmine\n<!-- /report:no_such_table -->\n")
    assert stale_blocks(rep, [doc]) == ["codec.md: no_such_table (not in the report)"]


def test_policy_curves_are_collected_from_the_runs_with_the_kept_seed(tmp_path):
    runs = tmp_path / "runs"
    for seed, evals in ((1, [0.5, 0.75]), (2, [0.5, 0.25])):
        d = runs / "route" / f"semanticbc_s{seed}"
        d.mkdir(parents=True)
        hist = [{"stage": "c", "iteration": 0, "eval_wall_n8": {"success_rate": evals[0]}, "eval_dense_n8": evals[0]}]
        hist += [{"stage": "c", "iteration": i, "train_success": float(i % 2)} for i in range(1, 7)]
        hist[-1].update({"eval_wall_n8": {"success_rate": evals[1]}, "eval_dense_n8": evals[1]})
        (d / "history.json").write_text(json.dumps(hist))
    (runs / "route" / "selection.json").write_text(json.dumps({"semanticbc": {"picked_seed": 1}}))
    out = collect(runs, stages=("route", "frame"))
    (s1, s2) = out["models"]["policy_semanticbc"]["runs"]
    assert (s1["seed"], s1["kept"], s2["kept"]) == (1, True, False)
    assert s1["curves"]["validation_success"] == {"x": [0, 6], "y": [0.5, 0.75]}
    # the training success is a running mean over 5 iterations
    assert s1["curves"]["train_success"]["y"] == [1.0, 0.5, 0.6667, 0.5, 0.6, 0.4]


def test_the_shipped_curves_cover_both_policies_and_the_codecs():
    for policy in ("models/policy_semanticbc.pt", "models/policy_decaf.pt"):
        series = curve_series(policy, "validation_success")
        assert len(series) >= 4 and sum("(kept)" in s["label"] for s in series) >= 4
    (ppo,) = curve_series("models/codec_ppo.pt", "awgn@10")
    (mse,) = curve_series("models/codec_mse.pt", "awgn@10")
    assert ppo["x"][0] == mse["x"][-1] + 100 and "from codec_mse" in ppo["label"]
