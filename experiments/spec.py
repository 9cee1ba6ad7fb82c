"""The experiments file: profiles of cell grids, expanded into cells with a stable hash.

A profile holds tables; each table names its ``kind`` (``KINDS``), the grid axes (lists: every
combination is one cell) and the fixed parameters. ``digital`` is the HEVC + LDPC + QAM
baseline at a channel-use budget; a ``perception`` cell with a ``digital_scheme`` detects on
the digital baseline's reconstructions, and with ``map_flights`` flies the obstacle map too;
``codec_pair`` compares two recipes (lists of codecs: their training seeds) paired over the
same views and channel draws; ``curve`` is a shipped model's training curve
(``experiments/curves.py``)::

    [profile.quick.tables.formation_wall]
    kind = "formation"
    title = "Formation success, wall scene"
    grid = { policy = ["models/policy_semanticbc.pt", "models/policy_decaf.pt"], n_uavs = [8] }
    params = { scene = "wall", episodes = 20, seed = 8007 }

Unknown kinds, axes that are not lists, and parameters the kind does not take are refused
with the allowed names, before anything runs.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from comms.dataclass_config import dataclass_from_mapping

__all__ = ["Cell", "SpecError", "Table", "load_profile", "KINDS", "DEFAULT_FILE"]

DEFAULT_FILE = Path(__file__).with_name("default.toml")

REQUIRED = "<required>"

KINDS: dict[str, dict[str, object]] = {
    # kind -> its parameters and their defaults
    "codec": {"codec": REQUIRED, "channel": "awgn", "snr_db": 10.0, "images": 256, "seed": 4004,
              "link": "ideal", "fragment_loss": 0.0},
    "codec_pair": {"a": REQUIRED, "b": REQUIRED, "channel": "awgn", "snr_db": 10.0, "images": 256, "seed": 4004,
                   "link": "ideal", "fragment_loss": 0.0},
    "curve": {"model": REQUIRED, "metric": REQUIRED},
    "digital": {"scheme": "ldpc23_16qam", "channel_uses": 1152, "channel": "awgn", "snr_db": 10.0, "images": 256,
                "seed": 4004},
    "perception": {"codec": "", "channel": "awgn", "snr_db": 10.0, "views": 200, "seed": 3003,
                   "detector": "models/detector.pt", "digital_scheme": "", "channel_uses": 0, "map_flights": 0,
                   "loss_prob": 0.2},
    "formation": {"policy": REQUIRED, "scene": "sparse", "n_uavs": 8, "episodes": 100, "seed": 7,
                  "source": "", "perception_scheme": "", "channel": "", "snr_db": None},
    "flight": {"scheme": "semantic", "scene": "sparse", "n_uavs": 4, "seed": 0, "timeout_s": 90.0,
               "flavour": "ardupilot", "shield": True, "channel": "awgn", "snr_db": 10.0},
}


LIST_PARAMS = {"codec_pair": ("a", "b")}
"""Parameters that are lists of model files (one per training seed of a recipe)."""


class SpecError(ValueError):
    """The experiments file asks for something that does not exist."""


@dataclass(frozen=True)
class Cell:
    kind: str
    params: dict = field(hash=False)
    table: str = ""

    @property
    def key(self) -> str:
        """A hash of what the cell computes (its kind and parameters; the runner adds the
        model files' sha256 and the code revision of the measurement)."""
        blob = json.dumps({"kind": self.kind, "params": self.params}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        return f"{self.kind}: " + ", ".join(f"{k}={Path(v).stem if isinstance(v, str) and v.endswith('.pt') else v}"
                                           for k, v in self.params.items() if k != "seed")


@dataclass(frozen=True)
class Table:
    name: str
    kind: str
    title: str
    cells: tuple[Cell, ...]
    grid_axes: tuple[str, ...]
    plot: dict = field(default_factory=dict, hash=False)


@dataclass(frozen=True)
class _TableSpec:
    """One ``[profile.P.tables.T]`` table as written (which parameters a kind takes is KINDS')."""

    kind: str = ""
    title: str | None = None
    grid: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    plot: dict = field(default_factory=dict)


def _expand(name: str, table: dict) -> Table:
    spec = dataclass_from_mapping(_TableSpec, table, f"table {name!r}", SpecError)
    kind = spec.kind
    if kind not in KINDS:
        raise SpecError(f"table {name!r}: kind must be one of {sorted(KINDS)}, got {kind!r}")
    defaults = KINDS[kind]
    grid, params = dict(spec.grid), dict(spec.params)
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise SpecError(f"table {name!r}: grid axis {k!r} must be a non-empty list, got {v!r}")
    for k in [*grid, *params]:
        if k not in defaults:
            raise SpecError(f"table {name!r}: {kind} cells take no {k!r}; they take {sorted(defaults)}")
    if both := set(grid) & set(params):
        raise SpecError(f"table {name!r}: {sorted(both)} is both a grid axis and a fixed parameter")
    cells = []
    axes = list(grid)
    for combo in itertools.product(*(grid[a] for a in axes)):
        p = {**defaults, **params, **dict(zip(axes, combo))}
        if missing := [k for k, v in p.items() if v == REQUIRED]:
            raise SpecError(f"table {name!r}: {kind} cells need {missing}")
        for k in LIST_PARAMS.get(kind, ()):
            if not isinstance(p[k], list) or not p[k] or not all(isinstance(x, str) for x in p[k]):
                raise SpecError(f"table {name!r}: {kind}'s {k!r} is a list of model files, got {p[k]!r}")
        cells.append(Cell(kind, p, name))
    return Table(name, kind, name if spec.title is None else spec.title, tuple(cells), tuple(axes), dict(spec.plot))


def load_profile(profile: str, path: str | Path | None = None) -> list[Table]:
    path = Path(path) if path else DEFAULT_FILE
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise SpecError(f"cannot read the experiments file {path}: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path} is not valid TOML: {e}") from None
    profiles = data.get("profile", {})
    if profile not in profiles:
        raise SpecError(f"{path} has no profile {profile!r}; it has {sorted(profiles)}")
    tables = profiles[profile].get("tables", {})
    if not tables:
        raise SpecError(f"profile {profile!r} in {path} has no tables")
    return [_expand(n, t) for n, t in tables.items()]
