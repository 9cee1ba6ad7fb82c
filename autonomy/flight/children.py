"""The launcher's child processes: started with their signing key on an inherited pipe, each
logging to its own file, stopped with SIGTERM and then SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from comms.radio.signing import key_pipe

__all__ = ["Children"]


class Children:
    def __init__(self, log_dir: Path) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.log_dir = log_dir

    def start(self, name: str, cmd: list[str], *, capture_first_line: bool = False, key=None) -> str | None:
        """Start a child; with ``key`` it gets ``--signing-key /dev/fd/N``, N an inherited pipe
        holding the key (module docstring)."""
        path = self.log_dir / f"{name}.log"
        self.logs[name] = path
        fds: tuple[int, ...] = ()
        if key is not None:
            fd = key_pipe(key)
            fds = (fd,)
            cmd = [*cmd, "--signing-key", f"/dev/fd/{fd}"]
        try:
            return self._start(name, cmd, path, capture_first_line, fds)
        finally:
            for fd in fds:
                os.close(fd)  # the child holds its own copy

    def _start(self, name: str, cmd: list[str], path: Path, capture_first_line: bool, fds: tuple[int, ...]) -> str | None:
        if capture_first_line:
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                 pass_fds=fds)
            first = p.stdout.readline()
            # keep draining into the log file in the background
            log = open(path, "w")
            log.write(first)
            import threading
            threading.Thread(target=lambda: [log.write(line) or log.flush() for line in p.stdout], daemon=True).start()
            self.procs[name] = p
            return first
        self.procs[name] = subprocess.Popen(cmd, stdout=open(path, "w"), stderr=subprocess.STDOUT, pass_fds=fds)
        return None

    def dead(self) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if p.poll() is not None]

    def tail(self, name: str, lines: int = 8) -> str:
        try:
            return "".join(self.logs[name].read_text().splitlines(keepends=True)[-lines:])
        except OSError:
            return ""

    def stop(self, names: list[str] | None = None, grace_s: float = 5.0) -> None:
        names = list(self.procs) if names is None else names
        for n in names:
            p = self.procs[n]
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for n in names:
            p = self.procs[n]
            try:
                p.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
