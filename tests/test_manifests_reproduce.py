"""Shipped files name no machine paths, and every shipped model's manifest names a command that
rebuilds it from the repository alone (no --resume, no run folder that is not shipped)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MACHINE_PATH = re.compile(r"(?<![\w.~-])(?:/(?:work|home|tmp|Users|root|mnt|opt|var|private|scratch)/|[A-Za-z]:\\\\)")
OUTPUT_FLAGS = {"--out", "--run-dir", "--log-dir", "--output"}
def _not_yet(name: str) -> bool:
    return False  # every manifest rebuilds from the repository (the policies since issue 11)


def _shipped_text_files():
    for d in ("models", "docs"):
        for p in sorted((ROOT / d).rglob("*")):
            if p.is_file() and p.suffix in (".json", ".md", ".csv", ".txt", ".toml"):
                yield p


def test_no_machine_paths_in_models_and_docs():
    bad = []
    for p in _shipped_text_files():
        for k, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                bad.append(f"{p.relative_to(ROOT)}:{k}: {line.strip()[:120]}")
    assert not bad, "machine paths in shipped files:\n" + "\n".join(bad)


def test_the_path_check_catches_machine_paths():
    assert MACHINE_PATH.search('"path": "/work/main/models/detector.pt"')
    assert MACHINE_PATH.search("cache in /tmp/det_cache")
    assert not MACHINE_PATH.search('"path": "models/detector.pt", "run_dir": "runs/codec_mse"')


def _problems(manifest: dict) -> list[str]:
    cmd = manifest.get("command")
    if not cmd:
        return ["no command"]
    args = shlex.split(cmd) if isinstance(cmd, str) else list(cmd)
    out = []
    for i, a in enumerate(args):
        if a in ("--resume", "--init-from", "--resume-from"):
            if a != "--init-from" or i + 1 >= len(args) or not (ROOT / args[i + 1]).is_file():
                out.append(f"{a} {args[i + 1] if i + 1 < len(args) else ''}: not rebuildable from the repository")
        elif i and args[i - 1] in OUTPUT_FLAGS:
            continue
        elif "/" in a and re.search(r"\.(json|toml|pt|yaml|yml)$", a) and not (ROOT / a).is_file():
            # a config or input file, or one resolved inside the repository's config folders
            if not any((ROOT / d / Path(a).name).is_file() for d in ("autonomy/configs", "comms/configs")):
                out.append(f"{a}: no such file in the repository")
    init = (manifest.get("config") or {}).get("train", {}).get("init_from") if isinstance(manifest.get("config"), dict) else None
    if init and not (ROOT / init).is_file():
        out.append(f"config init_from {init}: not shipped")
    return out


MANIFESTS = sorted(p.name for p in (ROOT / "models").glob("*.manifest.json")) + ["perception_error.json"]


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=False, reason="issue 11: the lead "
                                  "regenerates the policy manifests")) if _not_yet(n) else n for n in MANIFESTS])
def test_manifest_command_rebuilds_from_the_repository(name):
    problems = _problems(json.loads((ROOT / "models" / name).read_text()))
    assert not problems, f"{name}: " + "; ".join(problems)


def test_the_manifest_check_catches_runs_and_resume():
    assert _problems({"command": "codec-train --config comms/configs/codec_mse.json --resume"})
    assert _problems({"command": "policy-train --init-from runs/Q/stage_c_best.ckpt --out runs/R/policy.pt"})
    assert not _problems({"command": "codec-train --config comms/configs/codec_mse.json"})
