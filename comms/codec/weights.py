"""The project's weights file format: one ``.pt`` file plus a sibling ``.manifest.json``.

Every shipped model (codec, detector, policy) is saved with :func:`save_weights` and loaded
with :func:`load_weights`, in tests, in SITL and in companion mode alike, with no network.

Layout for ``models/codec_ppo.pt``:

- ``models/codec_ppo.pt``: ``torch.save`` of a plain dict ``{"format", "kind", "config",
  "state_dicts"}`` (tensors, strings and numbers only, so it loads with
  ``weights_only=True``: a weight file can never run code).
- ``models/codec_ppo.manifest.json``: what a reader needs to trust and reproduce the file:
  kind, config, seed, command, data recipe, metrics, sha256 and size of the ``.pt``, torch
  version, storage dtype, creation time, and any extra fields the trainer adds.

Loading verifies, in this order: both files exist, the manifest parses, the ``.pt`` hash and
size match the manifest (catches truncation and flipped bytes before unpickling), the file
unpickles under ``weights_only=True``, the kind matches the one asked for, the config inside
the ``.pt`` equals the manifest's, and the caller's ``config_check`` accepts it. Any failure
raises :class:`WeightsError` naming the file and what to do.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

__all__ = [
    "FORMAT",
    "WeightsError",
    "manifest_path",
    "read_manifest",
    "save_weights",
    "load_weights",
    "sha256_file",
]

FORMAT = "semanticbc-weights/1"
_REQUIRED_EXTRA = ("seed", "command", "data_recipe")
_STORAGE_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


class WeightsError(RuntimeError):
    """A weights file is missing, corrupt, or not the one the caller expects."""


def manifest_path(path: str | os.PathLike) -> Path:
    """``models/x.pt`` -> ``models/x.manifest.json``."""
    p = Path(path)
    return p.with_name(p.stem + ".manifest.json")


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _json_safe(obj: Any, where: str) -> Any:
    """Check that ``obj`` survives JSON (and weights_only pickling) unchanged."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{where}: non-finite float {obj!r} cannot go into a manifest")
        return obj
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: keys must be strings, got {k!r}")
            out[k] = _json_safe(v, f"{where}.{k}")
        return out
    raise ValueError(f"{where}: {type(obj).__name__} is not JSON-serialisable; "
                     "convert it to numbers, strings, lists or dicts")


def _cast_state(state: Mapping[str, torch.Tensor], dtype: torch.dtype | None) -> dict:
    out = {}
    for name, t in state.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"state dict entry {name!r} is {type(t).__name__}, not a tensor")
        t = t.detach().cpu()
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        out[name] = t.clone().contiguous()
    return out


def save_weights(path: str | os.PathLike, *, kind: str, config: dict,
                 state_dicts: Mapping[str, Mapping[str, torch.Tensor]], metrics: dict,
                 extra_manifest: dict, storage_dtype: str = "float32") -> dict:
    """Write ``path`` (.pt) and its manifest; return the manifest dict.

    ``extra_manifest`` must hold ``seed``, ``command`` and ``data_recipe`` (so the file can
    be reproduced); any other keys are copied into the manifest as they are.
    ``storage_dtype="float16"`` halves the file; :func:`load_weights` returns float32.
    """
    path = Path(path)
    if path.suffix != ".pt":
        raise ValueError(f"weights path must end in .pt, got {path}")
    if not kind or not isinstance(kind, str):
        raise ValueError("kind must be a non-empty string such as 'codec_ppo'")
    missing = [k for k in _REQUIRED_EXTRA if k not in extra_manifest]
    if missing:
        raise ValueError(f"extra_manifest lacks {missing}: record how the file was made "
                         "(seed, the command that reproduces it, and the data recipe)")
    if storage_dtype not in _STORAGE_DTYPES:
        raise ValueError(f"storage_dtype must be one of {sorted(_STORAGE_DTYPES)}, got {storage_dtype!r}")
    config = _json_safe(config, "config")
    metrics = _json_safe(metrics, "metrics")
    extra = _json_safe(extra_manifest, "extra_manifest")
    dtype = None if storage_dtype == "float32" else _STORAGE_DTYPES[storage_dtype]
    payload = {
        "format": FORMAT,
        "kind": kind,
        "config": config,
        "state_dicts": {name: _cast_state(sd, dtype) for name, sd in state_dicts.items()},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write to a temporary name, then rename: a crash mid-write never leaves a half file
    # under the real name.
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    manifest = {
        "format": FORMAT,
        "kind": kind,
        "file": path.name,
        "sha256": sha256_file(path),
        "size_bytes": path.stat().st_size,
        "storage_dtype": storage_dtype,
        "torch_version": torch.__version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": config,
        "metrics": metrics,
    }
    for k, v in extra.items():
        if k in manifest:
            raise ValueError(f"extra_manifest key {k!r} collides with a reserved manifest field")
        manifest[k] = v
    mp = manifest_path(path)
    tmp = mp.with_name(mp.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, mp)
    return manifest


def read_manifest(path: str | os.PathLike) -> dict:
    """The manifest of weights file ``path`` (checks only that it exists and parses)."""
    path = Path(path)
    mp = manifest_path(path)
    if not mp.exists():
        raise WeightsError(f"{path}: manifest {mp.name} is missing; restore both files with "
                           f"`git checkout -- {path} {mp}` or retrain the model")
    try:
        manifest = json.loads(mp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise WeightsError(f"{mp}: manifest is not valid JSON ({e}); restore it with "
                           f"`git checkout -- {mp}`") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise WeightsError(f"{mp}: not a {FORMAT} manifest (format={manifest.get('format') if isinstance(manifest, dict) else None!r})")
    return manifest


def load_weights(path: str | os.PathLike, *, kind: str,
                 config_check: Callable[[dict], Any] | None = None) -> tuple[dict, dict]:
    """Verify and load ``path``; return ``(state_dicts, manifest)`` with float32 tensors.

    ``config_check(config)`` may raise (any exception) or return ``False`` or a string
    (the reason) to refuse the file; ``None``/``True`` accepts it.
    """
    path = Path(path)
    redo = "restore it with `git checkout -- {p}` or retrain with the manifest's command{c}"
    if not path.exists():
        raise WeightsError(f"{path}: weights file not found; " + redo.format(p=path, c=""))
    manifest = read_manifest(path)
    cmd = f" ({manifest['command']!r})" if isinstance(manifest.get("command"), str) else ""
    redo = redo.format(p=path, c=cmd)
    size = path.stat().st_size
    if size != manifest.get("size_bytes"):
        raise WeightsError(f"{path}: size {size} B differs from the manifest's "
                           f"{manifest.get('size_bytes')} B (truncated or replaced); {redo}")
    digest = sha256_file(path)
    if digest != manifest.get("sha256"):
        raise WeightsError(f"{path}: sha256 {digest[:12]}... does not match the manifest's "
                           f"{str(manifest.get('sha256'))[:12]}... (corrupt or replaced); {redo}")
    if manifest.get("kind") != kind:
        raise WeightsError(f"{path}: holds a {manifest.get('kind')!r} model, but a {kind!r} "
                           "model was asked for; pass the right file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the same to the user
        raise WeightsError(f"{path}: cannot be read as weights ({type(e).__name__}: {e}); {redo}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise WeightsError(f"{path}: not a {FORMAT} file; {redo}")
    if payload.get("kind") != kind:
        raise WeightsError(f"{path}: file kind {payload.get('kind')!r} differs from {kind!r}; {redo}")
    if payload.get("config") != manifest.get("config"):
        raise WeightsError(f"{path}: config inside the file differs from the manifest's; {redo}")
    if config_check is not None:
        try:
            verdict = config_check(manifest["config"])
        except Exception as e:  # noqa: BLE001 - report the checker's reason with the file name
            raise WeightsError(f"{path}: config refused: {e}") from None
        if verdict is False or isinstance(verdict, str):
            reason = verdict if isinstance(verdict, str) else "config_check returned False"
            raise WeightsError(f"{path}: config refused: {reason}")
    state_dicts = {}
    for name, sd in payload["state_dicts"].items():
        state_dicts[name] = {k: (t.float() if t.is_floating_point() else t) for k, t in sd.items()}
    return state_dicts, manifest
