"""The command line both firmware backends share (sitl.ardupilot_json, sitl.px4_backend): build
the backend from its config, print its first line (what the launcher waits for), serve until
SIGINT/SIGTERM or ``duration`` physics seconds, then print and write its summary."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Callable

__all__ = ["serve"]


def serve(cli_cls: type, make: Callable, first_line: Callable[[object], dict], argv: list[str] | None, *,
          prog: str, description: str) -> int:
    """``cli_cls``: a dataclass with ``backend`` (the backend's config), ``duration`` and
    ``summary`` fields; ``make(config)`` the backend (OSError / ValueError: exit 2)."""
    from comms.dataclass_config import cli_from_dataclass
    a = cli_from_dataclass(cli_cls, argv, prog=prog, description=description)
    try:
        backend = make(a.backend)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    print(json.dumps(first_line(backend)), flush=True)
    try:
        backend.run(duration_s=a.duration, stop=lambda: bool(stopping))
    finally:
        summary = {"summary": backend.status()}
        backend.close()
        print(json.dumps(summary), flush=True)
        if a.summary:
            Path(a.summary).write_text(json.dumps(summary["summary"], indent=1))
    return 0
