"""Open a recording in Rerun's web viewer, in headless Chromium, and ask the viewer what it shows.

``rerun RRD --web-viewer`` (the rerun-sdk's own CLI) serves the recording and the viewer on
127.0.0.1; Playwright drives Debian's ``chromium`` (never a browser downloaded by
``playwright install``) with software WebGL. The viewer in the page answers Rerun's
viewer-control API (``rr.Viewer``: state, blueprint, recording schema, logs, time cursor)
through its ``WebHandle.viewer_control``; :class:`WebViewer` relays that API from a small
gRPC endpoint on 127.0.0.1 into the page, so the checks below read the viewer's own answers:

- :func:`filters_matching_nothing`: every ``+``/``-`` rule of every view's contents (after
  ``$origin`` substitution) against the entity paths the viewer holds, with Rerun's
  entity-path-filter semantics (a trailing ``/**`` is the subtree, anything else an exact
  path; no other wildcard exists);
- :func:`view_entities`: which entities a view's rules include (the most specific rule wins);
- each view's ``reports`` (what failed to visualise) and the viewer's warnings.

``python -m viz.web_check RUN_DIR/run.rrd --screenshot out.png`` runs it by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent import futures
from pathlib import Path
from typing import Any, Callable

__all__ = ["WebViewer", "find_chromium", "recording_contents", "filters_matching_nothing", "view_entities", "view_rules", "main"]

CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
# the page keeps the viewer's WebHandle in a local variable; its constructor registers it
# with a FinalizationRegistry, which is where we pick it up (without rewriting the page)
_CAPTURE_HANDLE = """
const register = FinalizationRegistry.prototype.register;
FinalizationRegistry.prototype.register = function (target, ...rest) {
  if (target && target.constructor && target.constructor.name === "WebHandle") window.__rerun_handle = target;
  return register.call(this, target, ...rest);
};
"""
# messages of the web build that say nothing about the recording
_BENIGN_LOGS = ("not implemented in web backend", "Failed to load examples", "RequestUserAttention",
                "Software rasterizer", "event handlers installed")


def find_chromium() -> str | None:
    """Debian's chromium (or ``$CHROMIUM``), or None when no browser is installed."""
    for cand in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser"):
        if cand and (path := shutil.which(cand)):
            return path
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def recording_contents(rrd: str | Path, timeline: str = "sim_time") -> tuple[list[str], int | None]:
    """What a file's (first) recording holds, read without a viewer: its entity paths and the
    last time on ``timeline`` (ns). The viewer has loaded the file once it holds both."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    paths, end = set(), None
    for chunk in RrdReader(rrd).stream():
        paths.add(chunk.entity_path)
        rb = chunk.to_record_batch()
        if timeline in rb.schema.names and rb.num_rows:
            t = pc.max(rb.column(timeline).cast(pa.int64())).as_py()
            end = t if end is None or (t is not None and t > end) else end
    return sorted(paths - {"/__properties"}), end


# ---- entity-path filters (pure) ----------------------------------------------------------------

def view_rules(view_blueprint: dict, contents: dict | None) -> list[tuple[str, str]]:
    """``[(sign, path)]`` of one view: its ViewContents queries with ``$origin`` substituted."""
    origin = "/" + str(view_blueprint.get("space_origin", "/")).strip("/")
    query = (contents or {}).get("query", "$origin/**")
    rules = []
    for q in [query] if isinstance(query, str) else list(query):
        for line in str(q).splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            sign = line[0] if line[0] in "+-" else "+"
            path = line[1:].strip() if line[0] in "+-" else line
            path = path.replace("$origin", origin)
            path = "/" + "/".join(p for p in path.split("/") if p)
            rules.append((sign, path))
    return rules


def _rule_matches(path: str, entity: str) -> bool:
    if path.endswith("/**"):
        base = path[:-3] or "/"
        return base == "/" or entity == base or entity.startswith(base + "/")
    return entity == path


def filters_matching_nothing(rules: list[tuple[str, str]], entities: list[str]) -> list[str]:
    """The rules (as ``"+ /path"``) that match none of ``entities``."""
    return [f"{s} {p}" for s, p in rules if not any(_rule_matches(p, e) for e in entities)]


def view_entities(rules: list[tuple[str, str]], entities: list[str]) -> list[str]:
    """Entities a view includes: for each, the most specific matching rule decides (the last one
    of equal specificity; an exact path is more specific than a subtree of the same path)."""
    def specificity(path: str) -> tuple[int, int]:
        sub = path.endswith("/**")
        base = path[:-3] if sub else path
        return (len([p for p in base.split("/") if p]), 0 if sub else 1)
    out = []
    for e in entities:
        best = None
        for k, (s, p) in enumerate(rules):
            if _rule_matches(p, e):
                key = (specificity(p), k)
                if best is None or key >= best[0]:
                    best = (key, s)
        if best is not None and best[1] == "+":
            out.append(e)
    return out


def blueprint_views(blueprint: dict) -> list[dict]:
    """``[{name, class, origin, rules}]`` from the viewer's blueprint JSON (``get_blueprint``)."""
    views = []
    for key, value in blueprint.items():
        if key.startswith("/view/") and key.count("/") == 2 and "ViewBlueprint" in value:
            vb = value["ViewBlueprint"]
            contents = blueprint.get(f"{key}/ViewContents", {}).get("ViewContents")
            views.append({"id": key.rsplit("/", 1)[1], "name": vb.get("display_name"),
                          "class": vb.get("class_identifier"), "origin": vb.get("space_origin"),
                          "rules": view_rules(vb, contents)})
    return views


# ---- the browser ---------------------------------------------------------------------------------

class WebViewer:
    """``rerun RRD --web-viewer`` on 127.0.0.1, opened in headless Chromium, driven through ``rr.Viewer``.

    Use as a context manager; :meth:`control` runs ``fn(rr.Viewer)`` against the viewer in the page.
    """

    def __init__(self, rrd: str | Path | list, *, chromium: str | None = None, width: int = 1600, height: int = 1000,
                 log: Path | None = None) -> None:
        """``rrd``: one recording, or several files the viewer opens together (``rrd/*.rrd``)."""
        self.rrds = [Path(p) for p in (rrd if isinstance(rrd, (list, tuple)) else [rrd])]
        self.width, self.height = width, height
        self.chromium = chromium or find_chromium()
        if self.chromium is None:
            raise RuntimeError("no chromium found (apt-get install chromium, or set $CHROMIUM)")
        self.log_path = log
        self.console: list[str] = []
        self._jobs: queue.Queue = queue.Queue()

    # -- lifetime -----------------------------------------------------------------------------
    def __enter__(self) -> "WebViewer":
        import grpc
        from playwright.sync_api import sync_playwright

        self.grpc_port, self.web_port = _free_port(), _free_port()
        env = {**os.environ, "BROWSER": "true"}  # the CLI must not try to open a browser itself
        self._log = open(self.log_path, "w") if self.log_path else subprocess.DEVNULL
        # its own process group: `.venv/bin/rerun` is a wrapper that starts the real binary as a child
        self.server = subprocess.Popen([_rerun_cli(), *map(str, self.rrds), "--web-viewer", "--bind", "127.0.0.1",
                                        "--port", str(self.grpc_port), "--web-viewer-port", str(self.web_port)],
                                       stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        try:
            self._wait_port(self.web_port, 30.0)
            self.relay = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
            self.relay.add_generic_rpc_handlers((_Relay(self._jobs),))
            self.relay_port = self.relay.add_insecure_port("127.0.0.1:0")
            self.relay.start()
            self._pw = sync_playwright().start()
            self.browser = self._pw.chromium.launch(executable_path=self.chromium, headless=True, args=CHROMIUM_ARGS)
            self.page = self.browser.new_page(viewport={"width": self.width, "height": self.height})
            self.page.add_init_script(_CAPTURE_HANDLE)
            self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
            data = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{self.grpc_port}%2Fproxy"
            self.page.goto(f"http://127.0.0.1:{self.web_port}/?url={data}&hide_welcome_screen")
            self.page.wait_for_function("() => window.__rerun_handle !== undefined", timeout=120_000)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        for close in (lambda: self.browser.close(), lambda: self._pw.stop(), lambda: self.relay.stop(0)):
            try:
                close()
            except Exception:
                pass
        if getattr(self, "server", None) is not None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(self.server.pid, sig)  # the wrapper and the viewer binary it started
                except ProcessLookupError:
                    break
                try:
                    self.server.wait(10)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self._log not in (None, subprocess.DEVNULL):
            self._log.close()

    def _wait_port(self, port: int, timeout_s: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.server.poll() is not None:
                raise RuntimeError(f"rerun --web-viewer exited with {self.server.returncode}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return
            time.sleep(0.2)
        raise RuntimeError(f"rerun --web-viewer did not listen on {port} within {timeout_s:.0f} s")

    # -- the viewer-control API, relayed into the page ----------------------------------------
    def control(self, fn: Callable[[Any], Any], *, timeout_s: float = 60.0) -> Any:
        """Run ``fn(viewer)`` (an ``rr.Viewer`` talking to the page) in a worker thread while this
        thread (the only one allowed to touch Playwright) carries its requests into the page."""
        import rerun as rr

        box: dict = {}

        def work() -> None:
            try:
                box["value"] = fn(rr.Viewer.connect(f"rerun+http://127.0.0.1:{self.relay_port}/proxy"))
            except BaseException as e:  # handed back to the caller
                box["error"] = e
        th = threading.Thread(target=work, daemon=True)
        th.start()
        t0 = time.monotonic()
        while th.is_alive():
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"the viewer did not answer within {timeout_s:.0f} s")
            try:
                request, reply = self._jobs.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                out = self.page.evaluate(
                    "async (b) => Array.from(await window.__rerun_handle.viewer_control(new Uint8Array(b)))",
                    list(request))
                reply.put(("ok", bytes(out)))
            except Exception as e:
                reply.put(("error", str(e).splitlines()[0][:500]))
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def wait_loaded(self, *, timeline: str, until_ns: int, entities: list[str], timeout_s: float = 300.0) -> dict:
        """Poll the viewer until its active recording reaches ``until_ns`` on ``timeline`` and holds
        every path in ``entities``; returns the last state seen (raises TimeoutError with it)."""
        t0, last = time.monotonic(), {}
        while time.monotonic() - t0 < timeout_s:
            def probe(v):
                st = v.get_state()
                rec = next((r for r in st.recordings if r.store_id == st.active_recording), None)
                end = next((t.end for t in (rec.timelines if rec else []) if t.name == timeline), None)
                paths = [e.entity_path for e in v.get_recording_schema(paths_only=True).entities] if rec else []
                return {"loading": [s.status for s in st.loading], "end_ns": end, "entities": paths,
                        "store_id": st.active_recording}
            try:
                last = self.control(probe)
            except Exception as e:  # the page is still starting: no recording yet
                last = {"error": str(e)}
            if (not last.get("loading") and last.get("end_ns") is not None and last["end_ns"] >= until_ns
                    and set(entities) <= set(last.get("entities", []))):
                return last
            time.sleep(1.0)
        raise TimeoutError(f"the viewer did not load the recording within {timeout_s:.0f} s: "
                           f"{ {k: v for k, v in last.items() if k != 'entities'} }")

    def report(self) -> dict:
        """The viewer's views (with their reports and filter checks), entities and warnings."""
        def read(v):
            st = v.get_state()
            return {"views": [{"id": str(w.view_id), "name": w.name, "class": w.view_class, "origin": w.origin,
                               "visible": w.visible, "reports": [f"{r.severity}: {r.summary}" for r in w.reports]}
                              for w in st.views],
                    "blueprint": v.get_blueprint().blueprint,
                    "entities": [e.entity_path for e in v.get_recording_schema(paths_only=True).entities],
                    "logs": [f"{x.level} {x.target}: {x.message}" for x in v.get_logs()]}
        r = self.control(read)
        r["rules"] = {bv["name"]: bv["rules"] for bv in blueprint_views(r["blueprint"])}
        r["filters_matching_nothing"] = {name: bad for name, rules in r["rules"].items()
                                         if (bad := filters_matching_nothing(rules, r["entities"]))}
        r["warnings"] = [x for x in r["logs"] if not x.startswith("INFO") and not any(b in x for b in _BENIGN_LOGS)]
        return r

    def set_time(self, timeline: str, seconds: float) -> None:
        self.control(lambda v: v.set_time(timeline, duration=seconds, play_state="paused"))

    def screenshot(self, path: str | Path) -> None:
        self.page.screenshot(path=str(path))


class _Relay:
    """A gRPC endpoint that hands each ViewerControl request (raw bytes) to the page thread."""

    def __init__(self, jobs: queue.Queue) -> None:
        self.jobs = jobs

    def service(self, details):
        import grpc

        def unary(request: bytes, context):
            reply: queue.Queue = queue.Queue()
            self.jobs.put((request, reply))
            try:
                kind, value = reply.get(timeout=30)
            except queue.Empty:
                context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "the page did not answer")
            if kind == "error":
                context.abort(grpc.StatusCode.UNKNOWN, value)
            return value
        return grpc.unary_unary_rpc_method_handler(unary)  # bytes in, bytes out: no schema needed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m viz.web_check", description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", nargs="+", help="a recording, e.g. runs/<run>/run.rrd, or files to open together")
    ap.add_argument("--screenshot", help="write a PNG of the page here")
    ap.add_argument("--time", type=float, help="put the time cursor here (sim_time seconds) before the screenshot")
    ap.add_argument("--size", default="1600x1000", help="browser viewport WxH")
    a = ap.parse_args(argv)
    for path in a.rrd:
        if not Path(path).is_file():
            print(f"web_check: error: no such recording: {path}", file=sys.stderr)
            return 2
    if find_chromium() is None:
        print("web_check: error: no chromium installed (apt-get install chromium)", file=sys.stderr)
        return 2
    try:
        w, h = (int(x) for x in a.size.lower().split("x"))
    except ValueError:
        print(f"web_check: error: --size must be WIDTHxHEIGHT, got {a.size!r}", file=sys.stderr)
        return 2
    try:
        with WebViewer(a.rrd, width=w, height=h) as wv:
            contents = [recording_contents(p) for p in a.rrd]
            paths = sorted({e for c, _ in contents for e in c})
            end = max((t for _, t in contents if t is not None), default=0)
            wv.wait_loaded(timeline="sim_time", until_ns=end, entities=paths)
            if a.time is not None:
                wv.set_time("sim_time", a.time)
                time.sleep(3.0)
            r = wv.report()
            if a.screenshot:
                wv.screenshot(a.screenshot)
    except (RuntimeError, TimeoutError) as e:
        print(f"web_check: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({k: r[k] for k in ("views", "filters_matching_nothing", "warnings")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
