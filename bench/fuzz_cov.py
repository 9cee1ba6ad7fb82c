"""Coverage-guided fuzzing of one parser of the stack (issue 31): atheris, libFuzzer's engine.

    .venv/bin/python bench/fuzz_cov.py --list
    .venv/bin/python bench/fuzz_cov.py --target signing --seconds 600
    .venv/bin/python bench/fuzz_cov.py --target shim --runs 10000000 --corpus /tmp/shim-corpus

The harnesses are ``tests/fuzz_cov`` (one function per target; their invariants are in their
docstrings). The code under test (comms, sitl, autonomy, pymavlink) is imported inside
``atheris.instrument_imports()``, so libFuzzer sees its branch coverage. The seed corpus is
``tests/fuzz_cov/corpus/<target>/`` (read only: new inputs go to ``--corpus``, by default a
fresh folder under /tmp). Prints one JSON line at the end: executions, seconds, executions/s,
libFuzzer's final ``cov`` (edges) and ``ft`` (features), the corpus size, and crashes (an
exception other than a known open bug, or an invariant failure; its input is written to
``--artifacts``). A failure that matches a known open bug (``KnownOpen``) is counted by key and
fuzzing goes on, unless ``--strict``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _parse(argv):
    p = argparse.ArgumentParser(prog="bench/fuzz_cov.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Targets: see --list. libFuzzer's own flags can follow '--'.")
    p.add_argument("--target", help="harness name (tests/fuzz_cov TARGETS)")
    p.add_argument("--seconds", type=float, default=60.0, help="wall-clock budget (libFuzzer -max_total_time)")
    p.add_argument("--runs", type=int, default=-1, help="stop after this many executions (-1: no limit)")
    p.add_argument("--corpus", help="working corpus folder (created; default: a fresh /tmp folder)")
    p.add_argument("--artifacts", default=None, help="where crashing inputs go (default: /tmp/fuzz_cov_crashes/)")
    p.add_argument("--max-len", type=int, default=4096, help="largest input libFuzzer tries (bytes)")
    p.add_argument("--timeout", type=int, default=10, help="seconds one input may take before it counts as a hang")
    p.add_argument("--rss-limit-mb", type=int, default=2048, help="memory limit (libFuzzer -rss_limit_mb)")
    p.add_argument("--strict", action="store_true", help="stop on known open bugs too")
    p.add_argument("--list", action="store_true", help="list the targets and exit")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("libfuzzer", nargs="*", help="extra libFuzzer flags (after --)")
    return p.parse_args(argv)


_UNDER_TEST = ("pymavlink.dialects.v20.common", "pymavlink.mavutil", "comms.radio.signing", "comms.radio.datagram",
               "comms.radio.payload", "comms.radio.framing", "comms.radio.reassembly", "comms.radio.client",
               "comms.radio.shim_config", "comms.radio.shim_core", "comms.dataclass_config", "sitl.fastmav",
               "sitl.camera", "sitl.world", "sitl.server", "autonomy.flight.autopilot", "autonomy.flight.camera")


def _child(args) -> None:
    """Runs under libFuzzer: instrument, import the harness, fuzz."""
    import atheris
    from tests.fuzz_cov import TARGETS  # the registry itself (no code under test)
    with atheris.instrument_imports(include=["comms", "sitl", "autonomy", "pymavlink", "tests.fuzz_cov"]):
        import importlib
        for mod in _UNDER_TEST:  # what the harnesses import lazily: instrumented now, not later
            importlib.import_module(mod)
        from tests.fuzz_cov import target
        from tests.fuzz_cov.common import KnownOpen
        fn = target(args.target)
    known: dict[str, int] = {}
    strict = args.strict
    report = os.environ.get("FUZZ_COV_KNOWN")

    def one(data: bytes) -> None:
        try:
            fn(data)
        except KnownOpen as e:
            if strict:
                raise
            if e.key not in known and report:
                Path(report).write_text(json.dumps(known | {e.key: 1}))
            known[e.key] = known.get(e.key, 0) + 1
            if report and sum(known.values()) % 1000 == 0:
                Path(report).write_text(json.dumps(known))

    flags = [sys.argv[0]] + args.libfuzzer
    import atexit
    atexit.register(lambda: report and Path(report).write_text(json.dumps(known)))
    atheris.Setup(flags, one)
    atheris.Fuzz()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parse(argv)
    if args.child:
        _child(args)
        return 0
    from tests.fuzz_cov import CORPUS_DIR, TARGETS
    if args.list or not args.target:
        for name, (_, what) in TARGETS.items():
            n = len(list((CORPUS_DIR / name).glob("*"))) if (CORPUS_DIR / name).is_dir() else 0
            print(f"{name:14s} {what}  [{n} seeds]")
        return 0 if args.list else 2
    if args.target not in TARGETS:
        print(f"unknown target {args.target!r}; see --list", file=sys.stderr)
        return 2
    work = Path(args.corpus or tempfile.mkdtemp(prefix=f"fuzz_cov_{args.target}_"))
    work.mkdir(parents=True, exist_ok=True)
    arts = Path(args.artifacts or "/tmp/fuzz_cov_crashes") / args.target
    arts.mkdir(parents=True, exist_ok=True)
    known_file = Path(tempfile.mkstemp(prefix="fuzz_cov_known_", suffix=".json")[1])
    seeds = CORPUS_DIR / args.target
    lf = [f"-max_total_time={int(args.seconds)}", f"-runs={args.runs}", f"-max_len={args.max_len}",
          f"-timeout={args.timeout}", f"-rss_limit_mb={args.rss_limit_mb}", f"-artifact_prefix={arts}/",
          "-print_final_stats=1", str(work)] + ([str(seeds)] if seeds.is_dir() else []) + args.libfuzzer
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--target", args.target] + (
        ["--strict"] if args.strict else []) + ["--"] + lf
    env = dict(os.environ, FUZZ_COV_KNOWN=str(known_file), PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    last_cov = last_ft = execs = None
    tail: list[str] = []
    crashed = False
    stats: dict[str, int] = {}
    for line in proc.stdout:
        tail = (tail + [line.rstrip()])[-40:]
        m = re.search(r"#(\d+)\s.*?cov: (\d+) ft: (\d+)", line)
        if m:
            execs, last_cov, last_ft = int(m.group(1)), int(m.group(2)), int(m.group(3))
        m = re.match(r"stat::(\w+):\s+(\d+)", line)
        if m:
            stats[m.group(1)] = int(m.group(2))
        if "Uncaught Python exception" in line or "==ERROR" in line or "Test unit written" in line:
            crashed = True
        if os.environ.get("FUZZ_COV_VERBOSE"):
            print(line, end="")
    rc = proc.wait()
    secs = time.monotonic() - t0
    try:
        known = json.loads(known_file.read_text() or "{}")
    except ValueError:
        known = {}
    known_file.unlink(missing_ok=True)
    execs = stats.get("number_of_executed_units", execs)
    out = {"target": args.target, "executions": execs, "seconds": round(secs, 1),
           "exec_per_s": stats.get("average_exec_per_sec"), "peak_rss_mb": stats.get("peak_rss_mb"), "cov": last_cov, "ft": last_ft,
           "corpus_files": len(list(work.iterdir())), "corpus": str(work), "crashes": int(crashed or rc not in (0,)),
           "known_open": known, "rc": rc}
    if crashed or rc:
        print("\n".join(tail))
        out["artifacts"] = sorted(str(p) for p in arts.iterdir())
    print(json.dumps(out))
    return 1 if (crashed or rc) else 0


if __name__ == "__main__":
    sys.exit(main())
