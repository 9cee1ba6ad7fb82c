"""Coverage-guided fuzz harnesses (atheris, libFuzzer's engine) for every parser of the stack
that takes bytes from outside; issue 31.

Each target is a function ``fuzz(data: bytes) -> None`` that feeds ``data`` to the real parser,
in process (no sockets where the parser has none of its own), and checks the parser's own
invariants: only the documented error types, bounded state, nothing delivered that was not
sent whole (and, on signed links, nothing accepted that the test key did not sign).
A broken invariant raises :class:`tests.fuzz_cov.common.InvariantError`; any other exception
that escapes is a crash. (:class:`tests.fuzz_cov.common.KnownOpen` marks a failure whose fix
is known but not yet made, so that a long bench run counts it and goes on; none is open now.)

Targets are looked up by name (:data:`TARGETS`) and imported on demand, so that
``bench/fuzz_cov.py`` can import them inside ``atheris.instrument_imports()``. Seed corpora
(from the real encoders, ``scripts/record_fuzz_corpus.py``) are in ``corpus/<target>/``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

CORPUS_DIR = Path(__file__).parent / "corpus"
CRASH_DIR = Path(__file__).parent / "crashes"

# name -> (module, description); every module defines fuzz_<name>
TARGETS: dict[str, tuple[str, str]] = {
    "fastmav": ("tests.fuzz_cov.t_mavlink",
                "sitl.fastmav.FastParser per datagram vs pymavlink's parser (same messages, same bad count)"),
    "signing": ("tests.fuzz_cov.t_mavlink",
                "comms.radio.signing.verified_messages + Verifier vs the spec's rules; timestamp edges"),
    "sitl_link": ("tests.fuzz_cov.t_mavlink",
                  "sitl's per-datagram receive (SimServer._datagram), signed: parse, verify, authorise, handle"),
    "autopilot": ("tests.fuzz_cov.t_mavlink",
                  "autonomy.flight.autopilot.AutopilotLink.recv over pymavlink's UDP parser, signed"),
    "radio_client": ("tests.fuzz_cov.t_radio",
                     "comms.radio.client.RadioProtocol.receive, unsigned and signed"),
    "shim": ("tests.fuzz_cov.t_radio",
             "comms.radio.shim_core.ShimCore.ingest + poll_due, unsigned and signed"),
    "reassembly": ("tests.fuzz_cov.t_radio",
                   "comms.radio.reassembly.Reassembler: fragments reordered, duplicated, lost, forged"),
    "payload": ("tests.fuzz_cov.t_radio",
                "comms.radio.framing.parse_fragment / payload.unpack_header / unpack_codes"),
    "png_pose": ("tests.fuzz_cov.t_files",
                 "sitl.camera.read_png_pose and the agent's MavlinkCamera frame assembly"),
    "scenario": ("tests.fuzz_cov.t_files",
                 "sitl.world.load_scenario (TOML/JSON) and a world drawn from it"),
    "shim_config": ("tests.fuzz_cov.t_files",
                    "comms.radio.shim_config.load_config (TOML/JSON) + dotted overrides"),
    "key_file": ("tests.fuzz_cov.t_files",
                 "comms.radio.signing.load_key / parse_key"),
}


def target(name: str) -> Callable[[bytes], None]:
    """The harness function of ``name`` (imports its module)."""
    if name not in TARGETS:
        raise KeyError(f"unknown fuzz target {name!r}; targets: {', '.join(TARGETS)}")
    return getattr(importlib.import_module(TARGETS[name][0]), f"fuzz_{name}")
