"""The formation environment's configuration: :class:`EnvConfig` and its parts
(:class:`RewardConfig`, :class:`PerceptionErrorModel`), their checks and dict loaders
(:class:`EnvConfigError` names the field and what is allowed), and the obstacle sources.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from comms.dataclass_config import dataclass_from_mapping
from sitl.dynamics import AIRFRAMES, DEFAULT_AIRFRAME
from sitl.world import SCENARIOS, ScenarioConfig, scenario_by_name

from .map_source import perception_rates
from .observation import ObservationConfig
from .route import RouteConfig

__all__ = ["OBSTACLE_SOURCES", "EnvConfigError", "PerceptionErrorModel", "RewardConfig", "EnvConfig"]

OBSTACLE_SOURCES = ("footprint", "global", "local", "none")


class EnvConfigError(ValueError):
    """The environment config is invalid; the message names the field and what is allowed."""


def _positive(obj, names, *, allow_zero=False):
    for n in names:
        v = getattr(obj, n)
        ok = isinstance(v, (int, float)) and np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
        if not ok:
            raise EnvConfigError(f"{type(obj).__name__}.{n} must be a finite {'non-negative' if allow_zero else 'positive'} "
                                 f"number, got {v!r}")


@dataclass(frozen=True)
class PerceptionErrorModel:
    """Error of the obstacle list a follower gets from the leader's broadcast (``global`` source).

    Until the perception work measures its error, plain noise: Gaussian centre error with
    ``position_std_m`` per axis and a per-obstacle miss probability. Drop the measured values
    in here (same names) when they exist. Redrawn every policy step, one draw per world and
    obstacle: every follower decodes the same broadcast.
    """

    position_std_m: float = 0.1
    """Std of the obstacle centre error per axis (placeholder until perception measures it)."""
    radius_std_m: float = 0.0
    """Std of the obstacle radius error."""
    miss_probability: float = 0.02
    """Probability that an obstacle is missing from the list at a step."""

    def __post_init__(self) -> None:
        _positive(self, ("position_std_m", "radius_std_m"), allow_zero=True)
        if not (0.0 <= self.miss_probability < 1.0):
            raise EnvConfigError(f"PerceptionErrorModel.miss_probability must be in [0, 1), got {self.miss_probability!r}")


@dataclass(frozen=True)
class RewardConfig:
    """Per-agent reward terms (weights and shapes start from the analogues in NOTES.md)."""

    navigation_weight: float = 4.0
    """Per metre of progress toward the template disc laid on the target (analogue weight 4);
    ~0.4 per step at full speed."""
    formation_weight: float = 1.0
    """Per step per metre of formation error (mean of swarm Hausdorff and own template distance)."""
    anchor_weight: float = 0.5
    """Per step per metre from the UAV's assigned point of the template laid on the target, counted
    up to anchor_distance_cap_m: a persistent per-agent pull near the target, where progress
    alone (a few cm per step) is too weak a signal."""
    anchor_distance_cap_m: float = 3.0
    proximity_weight: float = 1.0
    """Scale of the piecewise proximity penalty (analogue shape, not its weight 100: our terms are per step)."""
    safety_distance_m: float = 0.2
    """Minimum safety distance (UAV-UAV centres; UAV centre to obstacle surface)."""
    warning_distance_m: float = 0.5
    """Warning distance: the penalty starts here."""
    obstacle_warning_distance_m: float = 0.8
    """Warning distance to an obstacle surface: wider than between UAVs, because steering round
    a 0.5-0.9 m disc at 1 m/s must start earlier than the 0.5 m band leaves time for."""
    hit_slope: float = 24.0
    """Penalty below the safety distance: hit_slope * (safety - d) + hit_offset (analogue 24, 3)."""
    hit_offset: float = 3.0
    warn_slope: float = 8.0
    """Penalty in the warning band: warn_slope * (warning - d) + warn_offset (analogue 8, 1)."""
    warn_offset: float = 1.0
    closing_weight: float = 0.0
    """Per step per m/s of velocity toward the nearest obstacle surface inside its warning
    distance, scaled by how deep in the band the UAV is ((w - d) / w): an immediate signal
    for the action that causes a contact, where the proximity and collision terms only pay
    a step or more later. 0 in the first shipped files."""
    uav_closing_weight: float = 0.0
    """The same signal between UAVs: per step per m/s of closing speed on the nearest neighbour
    inside warning_distance_m, scaled by (w - d) / w. The UAV-UAV contacts of the session 6
    pair were slow squeezes (0.2-0.6 m/s over 0.5-1 s, the obstacle rows pushing UAVs into each
    other) that the proximity band alone did not price. 0 in files made before it existed."""
    collision_penalty: float = 30.0
    """One-off penalty to an agent that collides (obstacle, UAV or arena bounds). It must exceed
    the discounted cost of flying on (about -1.6 per step in transit, -16 over the 1/(1-gamma)
    horizon), or ending the episode by a crash pays."""
    success_bonus: float = 10.0
    """One-off bonus to every agent when the swarm succeeds."""

    def __post_init__(self) -> None:
        _positive(self, ("navigation_weight", "formation_weight", "anchor_weight", "anchor_distance_cap_m", "proximity_weight", "closing_weight", "uav_closing_weight", "hit_slope", "hit_offset",
                         "warn_slope", "warn_offset", "collision_penalty", "success_bonus"), allow_zero=True)
        _positive(self, ("safety_distance_m", "warning_distance_m", "obstacle_warning_distance_m"))
        if self.warning_distance_m <= self.safety_distance_m:
            raise EnvConfigError("RewardConfig.warning_distance_m must exceed safety_distance_m")


@dataclass(frozen=True)
class EnvConfig:
    """One batched environment: B worlds of one scenario, N UAVs each."""

    n_uavs: int = 8
    """Swarm size N (the template is scaled to it)."""
    batch_size: int = 64
    """Number of parallel worlds B."""
    scenario: str = "sparse"
    """A name in sitl.world.SCENARIOS or a .toml/.json scenario file."""
    target_jitter_m: float | None = None
    """Override of the scenario's target jitter (training diversity); None keeps the scenario's."""
    obstacle_source: str = "global"
    """'footprint' (SemanticBC-DecAF as it flies: the leader's camera footprint history through
    the measured perception of ``perception_scheme`` at ``channel``/``snr_db`` and the EKF map,
    autonomy.policy.map_source), 'global' (ablation: every obstacle of the world, truth + the
    placeholder ``perception`` error), 'local' (DecAF: sensing radius), 'none'."""
    sensing_radius_m: float = 1.5
    """Local sensing range (obstacle surface distance) of the 'local' source."""
    perception_scheme: str = "codec_ppo"
    """'footprint' source: whose measured perception (codec_ppo, codec_mse, digital, clean)."""
    channel: str = "awgn"
    """'footprint' source: the broadcast channel (awgn, rayleigh)."""
    snr_db: float = 10.0
    """'footprint' source: the broadcast SNR."""
    planner: bool = True
    """The policy's target block points along the planned route round the obstacles the UAV
    knows (autonomy.policy.route); False: straight at the mission target (the session 2 design)."""
    route: RouteConfig = field(default_factory=RouteConfig)
    route_reference: str = "centroid"
    """Where each UAV's route is followed from: 'own' (its own position: UAVs either side of
    a watershed go different ways) or 'centroid' (the swarm's path, from the centroid of
    the UAVs it sees, each UAV taking its own lookahead point on it: one route per swarm)."""
    geodesic_reward: bool = True
    """Navigation progress is measured along the shortest path round the TRUE obstacles
    (a reward-side, centralised signal), not in a straight line: flying into a dead end
    earns nothing."""
    route_time_scale: bool = True
    """Each world's time limit is max_steps x (shortest route / straight line) from the start
    to the target, so a detour the scene forces does not time out."""
    perception: PerceptionErrorModel = field(default_factory=PerceptionErrorModel)
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    airframe: str = DEFAULT_AIRFRAME.name
    """Name in sitl.dynamics.AIRFRAMES."""
    dt_s: float = 0.1
    """Policy step (10 Hz, the MAVLink agents' rate)."""
    substeps: int = 1
    """Dynamics sub-steps per policy step."""
    max_steps: int = 400
    """Timeout in policy steps (40 s; the 18 m route takes about 20 s at 1 m/s)."""
    size_time_ref_n: int = 16
    """Swarms larger than this get their time limit scaled by sqrt(N / this) too: the
    template's radius, the start grid and each UAV's way to its slot grow as sqrt N (at N = 32
    the shipped policy's sparse episodes were still closing in on the formation at 40 s).
    Sizes up to it (every size trained before session 8) keep max_steps; 0: off."""
    end_on_collision: bool = True
    """End the episode at the first collision (else only penalise and count it)."""
    formation_spacing_m: float = 0.8
    """Neighbour spacing of the template (> warning distance, so a formed swarm is penalty free)."""
    success_radius_m: float = 1.0
    """Success needs the swarm centroid within this distance of the target ..."""
    formation_tolerance_m: float = 0.5
    """... and the formation error (Hausdorff) at most this."""
    start_jitter_m: float = 0.1
    """Uniform jitter of each start position (keeps > 0.2 m spacing on the 0.8 m grid)."""
    world_pool_size: int = 0
    """Worlds drawn once and re-used on reset (0: a fresh draw at every reset, exact seeding)."""
    autoreset: bool = True
    """Reset finished worlds inside step (training); else they freeze until reset (evaluation)."""

    def __post_init__(self) -> None:
        for name, typ in (("perception", PerceptionErrorModel), ("reward", RewardConfig), ("observation", ObservationConfig),
                          ("route", RouteConfig)):
            v = getattr(self, name)
            if isinstance(v, dict):
                object.__setattr__(self, name, dataclass_from_mapping(typ, v, f"EnvConfig.{name}", EnvConfigError))
            elif not isinstance(v, typ):
                raise EnvConfigError(f"EnvConfig.{name} must be a {typ.__name__} or a dict, got {type(v).__name__}")
        if not (isinstance(self.n_uavs, int) and 2 <= self.n_uavs <= 64):
            raise EnvConfigError(f"EnvConfig.n_uavs must be an integer in 2..64, got {self.n_uavs!r}")
        for n in ("batch_size", "substeps", "max_steps"):
            if not (isinstance(getattr(self, n), int) and getattr(self, n) >= 1):
                raise EnvConfigError(f"EnvConfig.{n} must be a positive integer, got {getattr(self, n)!r}")
        if not (isinstance(self.size_time_ref_n, int) and self.size_time_ref_n >= 0):
            raise EnvConfigError(f"EnvConfig.size_time_ref_n must be an integer >= 0 (0: off), got {self.size_time_ref_n!r}")
        if not (isinstance(self.world_pool_size, int) and self.world_pool_size >= 0):
            raise EnvConfigError(f"EnvConfig.world_pool_size must be an integer >= 0, got {self.world_pool_size!r}")
        if self.obstacle_source not in OBSTACLE_SOURCES:
            raise EnvConfigError(f"EnvConfig.obstacle_source must be one of {OBSTACLE_SOURCES}, got {self.obstacle_source!r} "
                                 "(the live perception map is fed to build_observation by the flying agent)")
        if self.obstacle_source == "footprint":
            try:
                perception_rates(self.perception_scheme, self.channel, self.snr_db)
            except (ValueError, OSError, KeyError) as e:
                raise EnvConfigError(f"EnvConfig footprint source: {e}") from None
        if self.route_reference not in ("own", "centroid"):
            raise EnvConfigError(f"EnvConfig.route_reference must be 'own' or 'centroid', got {self.route_reference!r}")
        if self.airframe not in AIRFRAMES:
            raise EnvConfigError(f"EnvConfig.airframe must be one of {sorted(AIRFRAMES)}, got {self.airframe!r}")
        _positive(self, ("sensing_radius_m", "dt_s", "formation_spacing_m", "success_radius_m", "formation_tolerance_m"))
        _positive(self, ("start_jitter_m",), allow_zero=True)
        if self.target_jitter_m is not None:
            _positive(self, ("target_jitter_m",), allow_zero=True)
        if not isinstance(self.scenario, str):
            raise EnvConfigError(f"EnvConfig.scenario must be a scenario name or file path, got {self.scenario!r}")
        sc = self.scenario_config  # raises ScenarioError for an unknown name
        if self.start_jitter_m * 2 >= sc.start_spacing_m - self.reward.safety_distance_m:
            raise EnvConfigError(f"EnvConfig.start_jitter_m {self.start_jitter_m} would let start positions come "
                                 f"within the safety distance; keep it below {(sc.start_spacing_m - self.reward.safety_distance_m) / 2:.2f} m")

    @property
    def scenario_config(self) -> ScenarioConfig:
        sc = scenario_by_name(_resolve_scenario(self.scenario))
        if self.target_jitter_m is not None:
            sc = replace(sc, target_jitter_m=float(self.target_jitter_m))
        return sc

    @classmethod
    def from_dict(cls, data: dict) -> "EnvConfig":
        return dataclass_from_mapping(cls, data, "EnvConfig", EnvConfigError)

    def to_dict(self) -> dict:
        return asdict(self)


def _resolve_scenario(name: str) -> str:
    """A scenario name, a file path, or a file under autonomy/ (e.g. 'configs/empty_near.toml')."""
    if name in SCENARIOS or Path(name).exists():
        return name
    here = Path(__file__).parent.parent / name
    return str(here) if here.exists() else name
