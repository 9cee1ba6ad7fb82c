"""One way to build a frozen config dataclass from a TOML/JSON table: unknown keys fail loudly.

Shared by the codec, the detector and their trainers (autonomy may import comms; sitl keeps
its own, since it imports no other package of ours).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

__all__ = ["dataclass_from_mapping"]


def dataclass_from_mapping(cls, data: Mapping[str, Any], where: str):
    """Build ``cls`` from a dict; unknown keys fail with the allowed ones, lists become tuples."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a table/dict, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; allowed keys are {sorted(names)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
