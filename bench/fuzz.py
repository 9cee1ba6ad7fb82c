"""Fuzz each UDP server with >= 1 M mutated datagrams while a genuine client flies through it.

Same harness as tests/test_fuzz.py (tests/fuzzgen.py), at bench scale, and it prints the
figures the issue's target asks for: crashes (exit code), hangs (the genuine client never
went silent for more than ``--hang-s`` wall seconds), genuine telemetry against its rate
(frames received over frames due in simulated time, and over the nominal wall rate), what
the vehicle acted on against what the station sent, and what was refused.

    .venv/bin/python bench/fuzz.py --frames 1000000                # sitl and shim, signed
    .venv/bin/python bench/fuzz.py --frames 1000000 --server sitl --no-signing
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.fuzzgen import fuzz_shim, fuzz_sitl  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench/fuzz.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="mutated datagrams per server")
    ap.add_argument("--server", choices=("sitl", "shim", "both"), default="both")
    ap.add_argument("--no-signing", action="store_true", help="stock unsigned links (forged frames are then obeyed)")
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hang-s", type=float, default=2.0, help="genuine silence longer than this counts as a hang")
    a = ap.parse_args(argv)
    if a.frames < 1:
        ap.error("--frames must be >= 1")
    signing = not a.no_signing
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if a.server in ("sitl", "both"):
            r = fuzz_sitl(a.frames, Path(tmp), flavour=a.flavour, signing=signing, seed=a.seed)
            r["telemetry_pct_of_sim_rate"] = round(100 * r["telemetry_received"] / max(r["telemetry_expected"], 1), 2)
            r["telemetry_pct_of_wall_rate"] = round(100 * r["telemetry_received"] / (10.0 * r["wall_s"]), 2)
            r["hang"] = r["max_wall_silence_s"] > a.hang_s
            r["acted_on_not_sent"] = max(0, r["vehicle_messages_in"] - r["genuine_frames_sent"])
            results["sitl"] = r
            print(f"sitl: {r['fuzz_datagrams']} datagrams in {r['wall_s']:.0f} s, exit {r['exit_code']}, "
                  f"telemetry {r['telemetry_pct_of_sim_rate']} % of its simulated rate "
                  f"({r['telemetry_pct_of_wall_rate']} % of 10/s wall), longest silence {r['max_wall_silence_s']} s, "
                  f"handled {r['vehicle_messages_in']} of the station's {r['genuine_frames_sent']} frames, "
                  f"refused {r['refused']}, failsafes {r['failsafe_brake']}/{r['failsafe_land']}", flush=True)
        if a.server in ("shim", "both"):
            r = fuzz_shim(a.frames, Path(tmp), signing=signing, seed=a.seed)
            r["states_pct"] = round(100 * r["states_received"] / max(r["states_sent"], 1), 2)
            results["shim"] = r
            print(f"shim: {r['fuzz_datagrams']} datagrams in {r['wall_s']:.0f} s, alive {r['shim_alive_at_end']}, "
                  f"exit {r['shim_exit_code']}, states {r['states_received']}/{r['states_sent']} "
                  f"({r['states_pct']} %), payloads complete {r['payloads_complete']}/{r['payloads_sent']}, "
                  f"forged frames at the follower {r['follower_refused'] or 0}", flush=True)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
