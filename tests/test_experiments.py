"""swarm-experiments: the experiments file, the cache and the quick profile run on Ray for real."""

import json
import subprocess
import sys

import pytest

from experiments.cells import cell_models
from experiments.runner import cache_key
from experiments.spec import KINDS, SpecError, load_profile


def _write(tmp_path, text):
    f = tmp_path / "exp.toml"
    f.write_text(text)
    return f


def test_the_experiments_file_is_checked_before_anything_runs(tmp_path):
    good = '[profile.p.tables.t]\nkind = "codec"\ngrid = { snr_db = [0.0, 10.0] }\nparams = { codec = "models/codec_ppo.pt" }\n'
    (t,) = load_profile("p", _write(tmp_path, good))
    assert len(t.cells) == 2 and t.grid_axes == ("snr_db",)
    assert {c.params["snr_db"] for c in t.cells} == {0.0, 10.0} and t.cells[0].params["images"] == KINDS["codec"]["images"]
    bad = {
        '[profile.p.tables.t]\nkind = "video"\n': "kind must be one of",
        '[profile.p.tables.t]\nkind = "codec"\ngrid = { snr_db = 3 }\nparams = { codec = "x.pt" }\n': "non-empty list",
        '[profile.p.tables.t]\nkind = "codec"\nparams = { codec = "x.pt", snr = 3 }\n': "take no 'snr'",
        '[profile.p.tables.t]\nkind = "codec"\n': "need ['codec']",
        '[profile.p.tables.t]\nkind = "codec"\ncolour = 1\n': "unknown keys",
        '[profile.p.tables.t]\nkind = "codec_pair"\nparams = { a = "models/codec_ppo.pt", b = ["x.pt"] }\n':
            "'a' is a list of model files",
    }
    for text, msg in bad.items():
        with pytest.raises(SpecError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            load_profile("p", _write(tmp_path, text))
    with pytest.raises(SpecError, match="no profile 'q'"):
        load_profile("q", _write(tmp_path, good))
    assert {t.name for t in load_profile("full")} >= {"codec_awgn", "formation", "flight_wall"}


def test_a_cells_cache_key_follows_its_parameters_and_its_models():
    (t, *_) = load_profile("quick")
    c0, c1 = t.cells[0], t.cells[1]
    shas = {m: "a" * 64 for c in t.cells for m in cell_models(c.kind, c.params)}
    assert cache_key(c0, shas) == cache_key(c0, dict(shas)) and cache_key(c0, shas) != cache_key(c1, shas)
    changed = dict(shas, **{c0.params["codec"]: "b" * 64})
    assert cache_key(c0, changed) != cache_key(c0, shas)  # a retrained model invalidates its cells


@pytest.mark.slow
def test_quick_profile_on_ray_writes_the_report_and_a_rerun_comes_from_the_cache(tmp_path):
    cmd = [sys.executable, "-m", "experiments.cli", "--profile", "quick", "--out", str(tmp_path / "docs"),
           "--cache", str(tmp_path / "cache")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = tmp_path / "docs" / "report"
    record = json.loads((rep / "report.json").read_text())
    assert record["stats"]["ray_tasks"] == record["stats"]["cells"] == 14
    for name in ("codec_snr", "digital_snr", "perception_snr", "codec_pair_snr", "curves_codec", "formation_wall",
                 "flight_sparse"):
        assert (rep / "tables" / f"{name}.csv").exists() and (rep / "tables" / f"{name}.md").exists()
    html = (rep / "index.html").read_text()
    assert html.count("data:image/png;base64,") == 4  # the plots inlined: the page stands alone
    index = (rep / "index.md").read_text()
    assert "sha256" in index and "rebuild: `swarm-experiments --profile quick --only formation_wall`" in index
    t = record["tables"]
    # what the figures must show: the codecs beat the mean image (25.5 dB) at 10 dB; the leader's
    # broadcast buys the followers the wall (their intervals apart); the flight succeeds cleanly
    for c in t["codec_snr"]["cells"]:
        if c["params"]["snr_db"] == 10.0:
            assert c["row"]["psnr_db"] > 28.0, c
    form = {c["params"]["policy"]: c["row"] for c in t["formation_wall"]["cells"]}
    sem, dec = form["models/policy_semanticbc.pt"], form["models/policy_decaf.pt"]
    assert sem["success_ci95"][0] > dec["success_ci95"][1], (sem, dec)
    # the paired comparison is the difference of the two codecs' figures on the same views and draws
    (pair,) = t["codec_pair_snr"]["cells"]
    row = pair["row"]
    assert row["diff_db"] == pytest.approx(row["psnr_a_db"] - row["psnr_b_db"], abs=1e-9)
    assert row["diff_ci95"][0] < row["diff_db"] < row["diff_ci95"][1] and row["images"] == 16
    # the perception cell measured the map after its flight too
    assert all(c["row"]["map_flights"] == 1 and c["row"]["map_final_recall"] is not None
               for c in t["perception_snr"]["cells"])
    # the PPO fine-tune's curve carries on from the MSE codec's last round, which trained upwards
    curves = {c["params"]["model"]: c["row"] for c in t["curves_codec"]["cells"]}
    mse, ppo = curves["models/codec_mse.pt"], curves["models/codec_ppo.pt"]
    assert mse["last"] > mse["first"] + 3.0 and ppo["series"][0]["x"][0] > mse["series"][0]["x"][-1]
    (flight,) = t["flight_sparse"]["cells"]
    assert flight["row"]["result"] == "success" and flight["row"]["collisions"] == 0, flight
    # a rerun computes nothing
    r2 = subprocess.run(cmd + ["--only", "codec_snr", "formation_wall"], capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert "6 cells (0 computed, 6 cached, 0 Ray tasks)" in r2.stdout, r2.stdout
    # a run of some tables keeps the others in the report, whole
    again = json.loads((rep / "report.json").read_text())
    assert list(again["tables"]) == list(record["tables"])
    assert "come from earlier runs" in (rep / "index.md").read_text()


def test_a_cell_two_tables_share_is_computed_once(tmp_path):
    from experiments.runner import run_cells

    text = "".join(f'[profile.p.tables.{t}]\nkind = "curve"\ngrid = {{ model = ["models/codec_mse.pt"] }}\n'
                   f'params = {{ metric = "awgn@10" }}\n' for t in ("one", "two"))
    tables = load_profile("p", _write(tmp_path, text))
    cells = [c for t in tables for c in t.cells]
    results, stats = run_cells(cells, tmp_path / "cache", executor="local", progress=False)
    assert (stats["computed"], stats["shared"], stats["cached"]) == (1, 1, 0)
    assert [r["cell"]["table"] for r in results] == ["one", "two"] and results[0]["row"] == results[1]["row"]
    _, again = run_cells(cells, tmp_path / "cache", executor="local", progress=False)
    assert (again["computed"], again["shared"], again["cached"]) == (0, 0, 2)
