"""The review in a real browser: a short run's ``run.rrd`` served by ``rerun --web-viewer`` on
127.0.0.1, opened in headless Chromium (Debian's ``chromium``, software WebGL), and the viewer
itself asked (through its viewer-control API) what it holds and shows.

Skipped with a message where no browser is installed; ``.ci/run`` installs one.
The screenshot is kept as an artifact: under pytest's tmp dir and copied to
``runs/test-artifacts/viewer_browser.png``.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.mav_client import free_port_block
from viz.web_check import find_chromium

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "runs" / "test-artifacts"


def _browser_or_skip():
    missing = []
    for mod in ("playwright", "grpc"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        pytest.skip(f"browser test: python packages {missing} missing (pip install -e '.[test]')")
    if find_chromium() is None:
        pytest.skip("browser test: no chromium installed (apt-get install -y chromium, or set $CHROMIUM)")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    _browser_or_skip()
    out = tmp_path_factory.mktemp("browser") / "run"
    r = subprocess.run([sys.executable, "-m", "autonomy.flight.launcher", "--out", str(out), "--base-port",
                        # 6 s of policy: every follower's map gets several images (at 3 s, in one CI run, a
                        # follower had decoded a single image and its map stream was still empty)
                        str(free_port_block(8)), "--timeout", "6"], capture_output=True, text=True, timeout=240)
    assert (out / "summary.json").exists(), r.stdout[-2000:] + r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "viz.review", str(out)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


@pytest.mark.timeout(900)
def test_browser_viewer_shows_every_stream_with_no_dead_filter(short_run, tmp_path):
    from viz.web_check import WebViewer, recording_contents, view_entities

    rrd = short_run / "run.rrd"
    cfg = json.loads((short_run / "config.json").read_text())
    n = cfg["n_uavs"]
    # what the file holds, read without the viewer: the viewer must end up holding all of it
    in_file, end_ns = recording_contents(rrd)
    assert end_ns is not None and len(in_file) > 50
    shot = tmp_path / "viewer_browser.png"
    with WebViewer(rrd, log=tmp_path / "rerun_web_viewer.log") as wv:
        wv.wait_loaded(timeline="sim_time", until_ns=end_ns, entities=in_file, timeout_s=480)
        wv.set_time("sim_time", end_ns / 1e9 - 0.5)
        wv.page.wait_for_timeout(3000)
        report = wv.report()
        wv.screenshot(shot)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, ARTIFACTS / shot.name)
    (ARTIFACTS / "viewer_browser_report.json").write_text(json.dumps(
        {k: report[k] for k in ("views", "rules", "filters_matching_nothing", "warnings", "entities")}, indent=1))

    names = {v["name"] for v in report["views"]}
    assert "world: truth + every UAV's map" in names, f"the project's blueprint is not active: {sorted(names)}"
    # every rule of every view matches something the viewer holds
    assert report["filters_matching_nothing"] == {}, report["filters_matching_nothing"]
    # the world view draws every UAV's obstacle map (and the world)
    world = view_entities(report["rules"]["world: truth + every UAV's map"], report["entities"])
    for i in range(n):
        assert f"/uav/{i}/obstacle_map" in world and f"/uav/{i}/obstacle_map/outline" in world, world
    assert {"/world/obstacles", "/world/uav/0", "/world/leader_footprint", "/world/formation"} <= set(world)
    # each stream a user needs is in some view
    shown = {e for rules in report["rules"].values() for e in view_entities(rules, report["entities"])}
    needed = ["/leader/camera", "/run/events", "/summary/formation_error_m", "/comms/radio_bytes_out/uav0"]
    for i in range(n):
        needed += [f"/uav/{i}/decoded", f"/uav/{i}/decoded/detections", f"/uav/{i}/events",
                   f"/policy/{i}/accel/command_n"]
    assert not [e for e in needed if e not in shown], [e for e in needed if e not in shown]
    # no view reports a failure to visualise (e.g. a 2-D entity without a pinhole in a 3-D view)
    assert not [(v["name"], v["reports"]) for v in report["views"] if v["reports"]]
    assert shot.stat().st_size > 50_000  # a rendered page, not a blank one
