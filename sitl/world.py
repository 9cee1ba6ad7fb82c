"""Scenarios and worlds: arena, start cluster, target and static circular obstacles.

A *scenario* (:class:`ScenarioConfig`) is data: the recipe for a family of worlds. A
*world* (:class:`World`) is one or many seeded draws of that recipe, batch axis first, so
the training environment (B worlds) and the MAVLink simulator (B = 1) share one truth.

Frame: local NED, metres. Only north/east matter for the layout; the flight altitude is a
scenario field. Obstacles are vertical cylinders of infinite height (the swarm flies at one
altitude), drawn so that they keep ``clearance_m`` away from the start cluster and target.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import dacite
import numpy as np

__all__ = [
    "ScenarioConfig",
    "ScenarioError",
    "World",
    "SCENARIOS",
    "LAYOUTS",
    "scenario_by_name",
    "load_scenario",
    "generate_worlds",
    "start_positions",
]

LAYOUTS = ("random", "corridor", "cul_de_sac", "lane")
MAX_EXTENT_M = 1e5
"""Largest coordinate or length a scenario may give (gap_offset_m aside: it is clipped to the
zone): beyond it a layout's disc count overflows (issue 31's fuzzing: a 1e12 m corridor)."""


class ScenarioError(ValueError):
    """A scenario file or config is invalid; the message names the field and what is allowed."""


@dataclass(frozen=True)
class ScenarioConfig:
    """Recipe for a world. Every field is plain data so it round-trips through TOML/JSON."""

    name: str = "sparse"
    arena_north_m: tuple[float, float] = (-4.0, 24.0)
    """Arena bounds along north [min, max]; leaving them is a collision."""
    arena_east_m: tuple[float, float] = (-12.0, 12.0)
    """Arena bounds along east [min, max]."""
    start_ne_m: tuple[float, float] = (0.0, 0.0)
    """Centre of the start cluster (the MAVLink home is here)."""
    start_spacing_m: float = 0.8
    """Grid spacing of the start cluster; > 0.2 m safety distance with margin."""
    target_ne_m: tuple[float, float] = (18.0, 0.0)
    """Where the swarm must go."""
    target_jitter_m: float = 0.0
    """Uniform jitter of the target per world (training diversity), metres."""
    n_obstacles: int = 6
    """Number of obstacles K (the maximum for the corridor layout)."""
    obstacle_radius_m: tuple[float, float] = (0.5, 0.9)
    """Obstacle radius range [min, max]."""
    obstacle_zone_north_m: tuple[float, float] = (4.0, 14.0)
    """North band in which obstacles are placed."""
    obstacle_zone_east_m: tuple[float, float] = (-5.0, 5.0)
    """East band in which obstacles are placed."""
    clearance_m: float = 2.5
    """Minimum gap between an obstacle edge and the start cluster / target."""
    obstacle_gap_m: float = 0.6
    """Minimum gap between two obstacle edges (so the swarm can thread between)."""
    layout: str = "random"
    """'random' (rejection-sampled discs), 'corridor' (two rows of touching discs across the
    obstacle zone's width leaving one passage: across the whole arena it is the 'wall' scene),
    'cul_de_sac' (a U of touching discs open towards the start, in the direct line) or 'lane'
    (random discs with one clear lane along north at a random east offset)."""
    corridor_width_m: float = 3.0
    """Free passage width of the corridor layout (the gap between disc surfaces) and the
    lane's width."""
    gap_offset_m: tuple[float, float] = (-1e9, 1e9)
    """Range of the passage's / lane's east centre (clipped to what the zone allows); the
    U's lateral offset for 'cul_de_sac'."""
    u_size_m: tuple[float, float] = (7.0, 4.0)
    """'cul_de_sac': inner width (east) and depth (north) of the U."""
    altitude_m: float = 5.0
    """Flight altitude above home (the camera footprint follows from it)."""

    def __post_init__(self) -> None:
        def pair(name: str) -> None:
            v = getattr(self, name)
            if len(v) != 2 or not all(np.isfinite(v)) or v[0] > v[1]:
                raise ScenarioError(f"scenario {self.name!r}: {name} must be [min, max] with min <= max, got {v!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))

        for n in ("arena_north_m", "arena_east_m", "obstacle_radius_m", "obstacle_zone_north_m", "obstacle_zone_east_m",
                  "gap_offset_m"):
            pair(n)
        for n in ("start_ne_m", "target_ne_m", "u_size_m"):
            v = getattr(self, n)
            if len(v) != 2 or not all(np.isfinite(v)):
                raise ScenarioError(f"scenario {self.name!r}: {n} must be [north, east] in metres, got {v!r}")
            object.__setattr__(self, n, (float(v[0]), float(v[1])))
        if self.layout not in LAYOUTS:
            raise ScenarioError(f"scenario {self.name!r}: layout must be one of {LAYOUTS}, got {self.layout!r}")
        if not (isinstance(self.n_obstacles, int) and 0 <= self.n_obstacles <= 64):
            raise ScenarioError(f"scenario {self.name!r}: n_obstacles must be an integer in 0..64, got {self.n_obstacles!r}")
        for n in ("start_spacing_m", "altitude_m"):
            if not getattr(self, n) > 0:
                raise ScenarioError(f"scenario {self.name!r}: {n} must be > 0, got {getattr(self, n)!r}")
        for n in ("clearance_m", "obstacle_gap_m", "target_jitter_m", "corridor_width_m"):
            if not getattr(self, n) >= 0:
                raise ScenarioError(f"scenario {self.name!r}: {n} must be >= 0, got {getattr(self, n)!r}")
        if self.obstacle_radius_m[0] <= 0:
            raise ScenarioError(f"scenario {self.name!r}: obstacle_radius_m must be positive")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name != "gap_offset_m" and not isinstance(v, (str, int)) and not all(
                    abs(x) <= MAX_EXTENT_M for x in (v if isinstance(v, tuple) else (v,))):
                raise ScenarioError(f"scenario {self.name!r}: {f.name} beyond {MAX_EXTENT_M:g} m, got {v!r}")
        for n, (lo, hi) in (("start_ne_m", self.start_ne_m), ("target_ne_m", self.target_ne_m)):
            if not (self.arena_north_m[0] < lo < self.arena_north_m[1] and self.arena_east_m[0] < hi < self.arena_east_m[1]):
                raise ScenarioError(f"scenario {self.name!r}: {n} {(lo, hi)} lies outside the arena")

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "scenario") -> "ScenarioConfig":
        # dacite in strict mode, as comms.dataclass_config loads the other packages' configs
        try:
            return dacite.from_dict(cls, data, dacite.Config(cast=[tuple], strict=True))
        except dacite.UnexpectedDataError as e:
            raise ScenarioError(f"{source}: unknown keys {sorted(e.keys)}; allowed keys are "
                                f"{sorted(f.name for f in fields(cls))}") from None
        except dacite.WrongTypeError as e:  # e.g. a string where a pair was expected
            raise ScenarioError(f"{source}: {e.field_path} must be {getattr(e.field_type, '__name__', e.field_type)}, "
                                f"got {data[e.field_path]!r}") from None
        except ScenarioError:
            raise
        except (dacite.DaciteError, TypeError, ValueError) as e:  # e.g. a number where a pair was expected
            raise ScenarioError(f"{source}: {e}") from None

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


SCENARIOS: dict[str, ScenarioConfig] = {
    "empty": ScenarioConfig(name="empty", n_obstacles=0),
    "sparse": ScenarioConfig(name="sparse", n_obstacles=6),
    "dense": ScenarioConfig(name="dense", n_obstacles=16, obstacle_radius_m=(0.45, 0.8), obstacle_gap_m=0.5,
                            obstacle_zone_east_m=(-6.0, 6.0)),
    "corridor": ScenarioConfig(name="corridor", n_obstacles=24, layout="corridor", obstacle_radius_m=(0.6, 0.6),
                               corridor_width_m=3.0, obstacle_zone_east_m=(-7.0, 7.0)),
    # Scenes where the route is chosen beyond the 1.5 m local sensing radius (issue 11):
    # a double wall across the whole arena with one 2.5 m gap at a random lateral offset,
    "wall": ScenarioConfig(name="wall", n_obstacles=64, layout="corridor", obstacle_radius_m=(0.6, 0.6),
                           corridor_width_m=2.5, obstacle_zone_north_m=(5.0, 12.0), obstacle_zone_east_m=(-12.0, 12.0),
                           gap_offset_m=(-9.0, 9.0)),
    # a U open towards the start across the direct line (flying straight in is a dead end),
    "cul_de_sac": ScenarioConfig(name="cul_de_sac", n_obstacles=40, layout="cul_de_sac", obstacle_radius_m=(0.6, 0.6),
                                 obstacle_zone_north_m=(6.0, 11.0), obstacle_zone_east_m=(-12.0, 12.0),
                                 gap_offset_m=(-1.5, 1.5), u_size_m=(7.0, 4.5)),
    # and a dense field across the whole width with one clear 2.5 m lane at a random offset.
    "lane": ScenarioConfig(name="lane", n_obstacles=48, obstacle_radius_m=(0.45, 0.8), obstacle_gap_m=0.3,
                           layout="lane", corridor_width_m=2.5, obstacle_zone_north_m=(6.0, 12.0),
                           obstacle_zone_east_m=(-12.0, 12.0), gap_offset_m=(-8.0, 8.0)),
}


def scenario_by_name(name: str) -> ScenarioConfig:
    """A named scenario, or a path to a TOML/JSON scenario file."""
    if name in SCENARIOS:
        return SCENARIOS[name]
    p = Path(name)
    if p.suffix.lower() in (".toml", ".json"):
        return load_scenario(p)
    raise ScenarioError(f"unknown scenario {name!r}; choose one of {sorted(SCENARIOS)} or give a .toml/.json file")


def load_scenario(path: str | Path) -> ScenarioConfig:
    """Load a scenario file. A file may set ``base = "dense"`` to start from a named scenario."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError(f"cannot read scenario file {path}: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ScenarioError(f"scenario file {path} is not UTF-8 text: {e}") from None
    try:
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise ScenarioError(f"scenario file {path} is not valid {path.suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario file {path}: expected a table of fields at the top level")
    base = data.pop("base", None)
    if base is not None:
        if not isinstance(base, str) or base not in SCENARIOS:
            raise ScenarioError(f"scenario file {path}: base must be one of {sorted(SCENARIOS)}, got {base!r}")
        data = {**SCENARIOS[base].to_dict(), "name": path.stem, **data}
    data.setdefault("name", path.stem)
    return ScenarioConfig.from_dict(data, source=f"scenario file {path}")


@dataclass(frozen=True)
class World:
    """B drawn worlds, batch axis first. Obstacle rows past ``obstacle_valid`` are padding."""

    config: ScenarioConfig
    target_ne_m: np.ndarray        # [B, 2]
    obstacle_ne_m: np.ndarray      # [B, K, 2]
    obstacle_radius_m: np.ndarray  # [B, K]  (0 where invalid)
    obstacle_valid: np.ndarray     # [B, K]  bool
    seed: int | None = field(default=None)

    @property
    def batch_size(self) -> int:
        return self.target_ne_m.shape[0]

    def obstacles(self, b: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Valid obstacles of world ``b``: centres [k, 2] and radii [k]."""
        m = self.obstacle_valid[b]
        return self.obstacle_ne_m[b, m], self.obstacle_radius_m[b, m]


def start_positions(config: ScenarioConfig, n_uavs: int) -> np.ndarray:
    """Start cluster: a near-square grid centred on ``start_ne_m``, [N, 2] metres.

    The MAVLink vehicles spawn here (vehicle i at row i), and training starts here too.
    """
    if n_uavs < 1:
        raise ScenarioError(f"n_uavs must be >= 1, got {n_uavs}")
    cols = int(np.ceil(np.sqrt(n_uavs)))
    i = np.arange(n_uavs)
    grid = np.stack((-(i // cols), i % cols), axis=-1).astype(np.float64)
    grid -= grid.mean(axis=0)
    return grid * config.start_spacing_m + np.asarray(config.start_ne_m)


def _cluster_radius(config: ScenarioConfig, n_uavs: int) -> float:
    return float(np.max(np.linalg.norm(start_positions(config, n_uavs) - np.asarray(config.start_ne_m), axis=-1)))


def generate_worlds(config: ScenarioConfig, batch_size: int, rng: np.random.Generator, *,
                    n_uavs: int = 16) -> World:
    """Draw ``batch_size`` worlds. ``n_uavs`` sizes the start cluster the obstacles keep clear of."""
    b, k = int(batch_size), config.n_obstacles
    target = np.tile(np.asarray(config.target_ne_m), (b, 1))
    if config.target_jitter_m > 0:
        target = target + rng.uniform(-config.target_jitter_m, config.target_jitter_m, (b, 2))
    centres = np.zeros((b, k, 2))
    radii = np.zeros((b, k))
    valid = np.zeros((b, k), dtype=bool)
    keep_clear = [(np.asarray(config.start_ne_m), _cluster_radius(config, n_uavs) + config.clearance_m)]
    for w in range(b):
        zones = keep_clear + [(target[w], config.clearance_m)]
        if config.layout == "corridor":
            placed = _corridor(config, rng)
        elif config.layout == "cul_de_sac":
            placed = _cul_de_sac(config, rng)
        else:
            placed = _random_discs(config, rng, zones, lane=_lane(config, rng) if config.layout == "lane" else None)
        for j, (c, r) in enumerate(placed[:k]):
            centres[w, j], radii[w, j], valid[w, j] = c, r, True
    return World(config=config, target_ne_m=target, obstacle_ne_m=centres, obstacle_radius_m=radii,
                 obstacle_valid=valid)


def _gap_centre(config: ScenarioConfig, rng: np.random.Generator, half_width_m: float) -> float:
    """East centre of a passage of half width ``half_width_m`` inside the zone and gap_offset_m."""
    e0, e1 = config.obstacle_zone_east_m
    lo = max(e0 + half_width_m, config.gap_offset_m[0])
    hi = min(e1 - half_width_m, config.gap_offset_m[1])
    return float(rng.uniform(lo, hi)) if hi > lo else 0.5 * (e0 + e1)


def _lane(config: ScenarioConfig, rng: np.random.Generator) -> tuple[float, float]:
    """(east centre, half width) of the lane kept free of obstacles."""
    half = 0.5 * config.corridor_width_m
    return _gap_centre(config, rng, half), half


def _random_discs(config: ScenarioConfig, rng: np.random.Generator, keep_clear,
                  lane: tuple[float, float] | None = None) -> list:
    (n0, n1), (e0, e1) = config.obstacle_zone_north_m, config.obstacle_zone_east_m
    placed: list[tuple[np.ndarray, float]] = []
    misses = 0
    for _ in range(200 * max(config.n_obstacles, 1)):  # bounded: a crowded zone gets fewer
        if len(placed) == config.n_obstacles or (lane is not None and misses > 400):
            break  # (a full-width lane field saturates long before K: stop once it does)
        misses += 1
        r = rng.uniform(*config.obstacle_radius_m)
        c = np.array([rng.uniform(n0, n1), rng.uniform(e0, e1)])
        if any(np.linalg.norm(c - z) < r + zr for z, zr in keep_clear):
            continue
        if lane is not None and abs(c[1] - lane[0]) < lane[1] + r:
            continue
        if any(np.linalg.norm(c - pc) < r + pr + config.obstacle_gap_m for pc, pr in placed):
            continue
        placed.append((c, r))
        misses = 0
    return placed


def _corridor(config: ScenarioConfig, rng: np.random.Generator) -> list:
    """Two rows of discs across the zone's middle, leaving one passage of corridor_width_m."""
    (n0, n1), (e0, e1) = config.obstacle_zone_north_m, config.obstacle_zone_east_m
    r = float(np.mean(config.obstacle_radius_m))
    gap_centre = _gap_centre(config, rng, config.corridor_width_m)
    rows = (n0 + 0.35 * (n1 - n0), n0 + 0.65 * (n1 - n0))
    placed = []
    pitch = 2 * r + 0.05  # touching discs: a wall the swarm cannot slip through
    half = 0.5 * config.corridor_width_m
    # each side of the passage is filled end to end with evenly spaced discs, so the only way
    # through is the passage (no slot left at the zone's edge: across the arena it is the wall)
    for lo, hi in ((e0 + r, gap_centre - half - r), (gap_centre + half + r, e1 - r)):
        if hi < lo - 1e-9:
            continue
        k = int(np.ceil((hi - lo) / pitch)) + 1 if hi > lo else 1
        for row in rows:
            for e in np.linspace(lo, hi, k):
                if len(placed) == config.n_obstacles:
                    return placed  # the world keeps the first n_obstacles
                placed.append((np.array([row, e]), r))
    return placed


def _cul_de_sac(config: ScenarioConfig, rng: np.random.Generator) -> list:
    """A U of touching discs open towards the start: its bottom across the direct line at the
    zone's far north edge, its arms reaching south, laterally offset by gap_offset_m."""
    (n0, n1), _ = config.obstacle_zone_north_m, config.obstacle_zone_east_m
    r = float(np.mean(config.obstacle_radius_m))
    width, depth = config.u_size_m
    lo, hi = max(config.gap_offset_m[0], -1e3), min(config.gap_offset_m[1], 1e3)
    centre_e = float(rng.uniform(lo, hi)) if hi > lo else 0.0
    bottom_n = n1 - r
    pitch = 2 * r + 0.05
    half = 0.5 * width + r  # arm centres: the inner width is free between disc surfaces
    placed = []
    # evenly spaced so the corners close: touching discs with no gap a UAV could slip through
    for e in np.linspace(centre_e - half, centre_e + half, int(np.ceil(2 * half / pitch)) + 1):
        if len(placed) == config.n_obstacles:
            return placed  # the world keeps the first n_obstacles
        placed.append((np.array([bottom_n, e]), r))
    k = max(int(np.ceil(depth / pitch)), 1)
    for n in np.linspace(bottom_n, bottom_n - depth, k + 1)[1:]:
        placed.append((np.array([n, centre_e - half]), r))
        placed.append((np.array([n, centre_e + half]), r))
    return placed
