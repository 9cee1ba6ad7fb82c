"""The formation policy's networks, its weights loader and its inference class.

Owns: :class:`PolicyConfig`; the two-part actor (:class:`Actor`: action = formation part +
avoidance part, both visible, as in the paper's three-stage training); the centralised
critic (:class:`Critic`); :class:`FormationPolicy`, which loads a shipped ``.pt`` through
``comms.weights`` and turns observations into acceleration setpoints for flight.

The actor's outputs are in units of the airframe's acceleration limit; :class:`FormationPolicy`
multiplies by ``max_accel_m_s2`` and clips the horizontal norm, so the flying agent gets
``accel_ne_m_s2`` directly.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from torch import nn

from comms.weights import WeightsError, load_weights

from .observation import ObservationConfig, ObservationError, ObservationLayout

__all__ = [
    "POLICY_KIND",
    "PolicyConfig",
    "SwarmSizeError",
    "layer_init",
    "mlp",
    "Actor",
    "Critic",
    "FormationPolicy",
]

POLICY_KIND = "formation_policy"


class SwarmSizeError(ValueError):
    """The swarm size in the observation lies outside the range the policy was trained on."""


@dataclass(frozen=True)
class PolicyConfig:
    """Network sizes and the facts inference needs (observation layout, limits, sizes)."""

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    formation_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the formation part (CPU budget: 64 wide trains ~4x faster than 128)."""
    avoidance_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (64, 64)
    """Critic widths (64: the update dominates the CPU budget)."""
    state_extra_dim: int = 8
    """Critic input = observation + this many swarm-level features."""
    max_accel_m_s2: float = 2.0
    """Action scale: the airframe's horizontal acceleration limit."""
    avoidance_gain: float = 4.0
    """Fixed scale on the avoidance head: the stage (a) formation part already saturates the
    acceleration limit far from the target, so a unit-scale avoidance output barely turns the
    clipped command and learned too slowly in stage (b)."""
    avoidance_gated: bool = False
    """Multiply the avoidance part by 'any obstacle in view' (the valid flags): exactly zero
    without obstacles, so it cannot learn a bias that disturbs obstacle-free flight (the
    first shipped policies had 0.3-0.5 m/s^2 of it). False for files made before it existed."""
    init_log_std: float = -0.5
    """Initial log std of the Gaussian action, in action units (std 0.6 x 2 m/s^2)."""
    n_uavs_min: int = 4
    n_uavs_max: int = 16
    """Swarm sizes the policy was trained on; act() refuses others."""

    def __post_init__(self) -> None:
        if isinstance(self.observation, dict):
            object.__setattr__(self, "observation", ObservationConfig.from_dict(self.observation))
        for n in ("formation_hidden", "avoidance_hidden", "critic_hidden"):
            v = tuple(getattr(self, n))
            if not v or not all(isinstance(h, int) and h > 0 for h in v):
                raise ValueError(f"PolicyConfig.{n} must be a non-empty list of positive ints, got {v!r}")
            object.__setattr__(self, n, v)
        if not (isinstance(self.n_uavs_min, int) and isinstance(self.n_uavs_max, int) and 2 <= self.n_uavs_min <= self.n_uavs_max):
            raise ValueError(f"PolicyConfig: need 2 <= n_uavs_min <= n_uavs_max, got {self.n_uavs_min}, {self.n_uavs_max}")
        if not self.max_accel_m_s2 > 0:
            raise ValueError("PolicyConfig.max_accel_m_s2 must be > 0")

    @property
    def layout(self) -> ObservationLayout:
        return self.observation.layout

    @property
    def state_dim(self) -> int:
        return self.layout.obs_dim + self.state_extra_dim

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, data: dict) -> "PolicyConfig":
        allowed = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ValueError(f"unknown PolicyConfig field(s) {unknown}; allowed: {sorted(allowed)}")
        return cls(**data)


def layer_init(layer: nn.Linear, gain: float = float(np.sqrt(2))) -> nn.Linear:
    """Orthogonal weights, zero bias (MAPPO/PPO practice)."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(inp: int, hidden: tuple[int, ...], out: int, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [layer_init(nn.Linear(inp, h)), nn.Tanh()]
        inp = h
    layers.append(layer_init(nn.Linear(inp, out), out_gain))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Parameter-shared actor: mean = formation(self + neighbours) + avoidance(all)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        lay = cfg.layout
        self.formation_dim = lay.formation_dim
        # gain 0.01 on the heads: near-zero initial actions; for the avoidance head this
        # also means stage (b) starts from exactly the stage (a) behaviour
        self.formation = mlp(lay.formation_dim, cfg.formation_hidden, 2, 0.01)
        self.avoidance = mlp(lay.obs_dim, cfg.avoidance_hidden, 2, 0.01)
        self.log_std = nn.Parameter(torch.full((2,), float(cfg.init_log_std)))
        self.avoidance_gain = float(cfg.avoidance_gain)
        lay = cfg.layout
        # the valid flag of each obstacle row (last field of the row)
        self.obstacle_valid_idx = [lay.obstacles_start + k * lay.obstacle_row + lay.obstacle_row - 1
                                   for k in range(lay.max_obstacles)] if cfg.avoidance_gated else []

    def parts(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.avoidance_gain * self.avoidance(obs)
        if self.obstacle_valid_idx:
            a = a * obs[..., self.obstacle_valid_idx].amax(-1, keepdim=True)
        return self.formation(obs[..., : self.formation_dim]), a

    def mean(self, obs: torch.Tensor, avoidance_on: bool = True) -> torch.Tensor:
        f, a = self.parts(obs)
        return f + a if avoidance_on else f

    def distribution(self, obs: torch.Tensor, avoidance_on: bool = True) -> torch.distributions.Normal:
        mu = self.mean(obs, avoidance_on)
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))


class Critic(nn.Module):
    """Centralised critic on the agent-specific global state."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.net = mlp(cfg.state_dim, cfg.critic_hidden, 1, 1.0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state).squeeze(-1)


class FormationPolicy:
    """Inference: observations ``[M, obs_dim]`` -> ``accel_ne_m_s2 [M, 2]`` (deterministic mean)."""

    def __init__(self, cfg: PolicyConfig, actor: Actor, manifest: dict | None = None):
        torch.set_num_threads(1)  # the companion computer and the shared CI box have few cores
        self.cfg = cfg
        self.actor = actor.eval()
        self.manifest = manifest or {}

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FormationPolicy":
        """Load a verified policy file (``.pt`` + manifest); raises ``WeightsError`` if it is bad."""
        state, manifest = load_weights(path, kind=POLICY_KIND, config_check=lambda c: "policy" in c or "no 'policy' section")
        try:
            cfg = PolicyConfig.from_dict(manifest["config"]["policy"])
            actor = Actor(cfg)
            actor.load_state_dict(state["actor"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise WeightsError(f"{path}: policy weights do not fit their config ({e}); retrain with the "
                               f"manifest's command") from None
        return cls(cfg, actor, manifest)

    def check(self, obs: np.ndarray) -> torch.Tensor:
        """Validate an observation batch and return it as a tensor."""
        o = np.asarray(obs, dtype=np.float32)
        dim = self.cfg.layout.obs_dim
        if o.ndim != 2 or o.shape[1] != dim:
            raise ObservationError(f"obs must be [M, {dim}] (from build_observation with this policy's "
                                   f"ObservationConfig), got shape {o.shape}")
        if not np.isfinite(o).all():
            raise ObservationError("obs holds NaN/inf; build it with build_observation, which refuses bad telemetry")
        n = np.rint(o[:, 5] * self.cfg.observation.n_uavs_scale).astype(int)
        bad = (n < self.cfg.n_uavs_min) | (n > self.cfg.n_uavs_max)
        if bad.any():
            raise SwarmSizeError(f"swarm size {int(n[bad][0])} is outside the trained range "
                                 f"{self.cfg.n_uavs_min}..{self.cfg.n_uavs_max}; split the swarm or retrain with "
                                 "a wider n_uavs range")
        return torch.from_numpy(o)

    def _to_accel(self, u: torch.Tensor) -> np.ndarray:
        a = u.numpy().astype(np.float64) * self.cfg.max_accel_m_s2
        norm = np.linalg.norm(a, axis=-1, keepdims=True)
        return a * np.minimum(1.0, self.cfg.max_accel_m_s2 / np.maximum(norm, 1e-12))

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Acceleration setpoints, north/east m/s^2, ``[M, 2]``, clipped to the airframe limit."""
        return self._to_accel(self.actor.mean(self.check(obs)))

    @torch.no_grad()
    def act_parts(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The formation and avoidance parts, m/s^2, unclipped (their sum is act() before clipping)."""
        f, a = self.actor.parts(self.check(obs))
        s = self.cfg.max_accel_m_s2
        return f.numpy().astype(np.float64) * s, a.numpy().astype(np.float64) * s
