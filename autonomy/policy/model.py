"""The formation policy's networks, its weights loader and its inference class.

Owns: :class:`PolicyConfig`; the two-part actor (:class:`Actor`: action = formation part +
avoidance part, both visible, as in the paper's three-stage training); the centralised
critic (:class:`Critic`); :class:`FormationPolicy`, which loads a shipped ``.pt`` through
``comms.codec.weights`` and turns observations into acceleration setpoints for flight.

The action the environment and the autopilot get is always a horizontal acceleration setpoint
``accel_ne_m_s2``. What the actor's network outputs depends on ``PolicyConfig.action``:

- ``"accel"``: the acceleration itself, in units of the airframe's limit (the paper's action;
  the first shipped files);
- ``"velocity"``: a desired velocity in units of the speed limit. A fixed layer with no
  parameters (:meth:`Actor.to_accel`) turns it into the acceleration the airframe's own
  velocity loop would command over one policy step (``sitl.dynamics``' exact first-order
  gain plus drag feed-forward), from the own velocity in the observation. The avoidance part
  then has full authority: it adds a velocity, and a sum that asks for more than the speed
  limit is cut back along its own direction, instead of two accelerations that both
  saturate the 2 m/s^2 limit in transit.

:class:`FormationPolicy` applies the same layer and clips the horizontal norm, so the flying
agent gets ``accel_ne_m_s2`` directly.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from comms.codec.weights import WeightsError, load_weights
from comms.dataclass_config import dataclass_from_mapping
from sitl.dynamics import DEFAULT_AIRFRAME, velocity_loop_gain

from .observation import ObservationConfig, ObservationError, ObservationLayout

__all__ = [
    "POLICY_KIND",
    "ACTIONS",
    "PolicyConfig",
    "SwarmSizeError",
    "layer_init",
    "mlp",
    "Actor",
    "Critic",
    "FormationPolicy",
]

POLICY_KIND = "formation_policy"
ACTIONS = ("accel", "velocity")
AVOIDANCE_ARCHS = ("mlp", "per_obstacle")
FRAMES = ("ned", "route")


class SwarmSizeError(ValueError):
    """The swarm size in the observation lies outside the range the policy was trained on."""


@dataclass(frozen=True)
class PolicyConfig:
    """Network sizes and the facts inference needs (observation layout, limits, sizes)."""

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    formation_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the formation part (CPU budget: 64 wide trains ~4x faster than 128)."""
    avoidance_hidden: tuple[int, ...] = (64, 64)
    avoidance_arch: str = "mlp"
    """'mlp': one network on the whole observation (the first shipped files); 'per_obstacle':
    one small network applied to each obstacle row (with the UAV's own block), its outputs
    masked by the row's valid flag and summed: a learned potential field. Every obstacle
    encounter then trains the same function, and it does not depend on how many obstacles or
    in which row order. A second such network on the neighbour rows keeps the UAVs apart
    while the first turns them (turning round a disc pushed UAVs into each other)."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """Critic widths (64: the update dominates the CPU budget)."""
    state_extra_dim: int = 8
    """Critic input = observation + this many swarm-level features."""
    max_accel_m_s2: float = DEFAULT_AIRFRAME.max_accel_m_s2
    """The airframe's horizontal acceleration limit (the action scale of 'accel'); defaults
    here and below are read from ``sitl.dynamics.DEFAULT_AIRFRAME``, never copied."""
    action: str = "accel"
    """What the network outputs: 'accel' (units of max_accel_m_s2) or 'velocity' (a desired
    velocity in units of the observation's max_speed_m_s, turned into acceleration by
    Actor.to_accel). 'accel' for files made before 'velocity' existed."""
    tau_s: float = DEFAULT_AIRFRAME.tau_s
    """'velocity': time constant of the velocity loop Actor.to_accel imitates (sitl's quad_1kg)."""
    drag_per_s: float = DEFAULT_AIRFRAME.drag_per_s
    """'velocity': linear drag fed forward (sitl's quad_1kg)."""
    dt_s: float = 0.1
    """'velocity': the policy step the loop gain is exact for (10 Hz)."""
    avoidance_gain: float = 4.0
    """Fixed scale on the avoidance head: the stage (a) formation part already saturates the
    acceleration limit far from the target, so a unit-scale avoidance output barely turns the
    clipped command and learned too slowly in stage (b)."""
    avoidance_range_m: float = 1.5
    """'per_obstacle': an obstacle row acts only while its surface is nearer than this, and is
    exactly zero beyond (a cut-off radius, as in local interaction kernels): the learnt rows
    are never exactly zero far away, and six far obstacles' residuals (~0.05 m/s each) kept
    a swarm at the target from settling into its formation."""
    neighbour_range_m: float = 1.0
    """'per_obstacle': the same cut-off for neighbour rows (centre distance)."""
    avoidance_gated: bool = False
    """Multiply the avoidance part by 'any obstacle in view' (the valid flags): exactly zero
    without obstacles, so it cannot learn a bias that disturbs obstacle-free flight (the
    first shipped policies had 0.3-0.5 m/s^2 of it). False for files made before it existed."""
    formation_bounded: bool = False
    """Squash the formation part's norm into [0, 1) (f tanh|f| / |f|): it can then ask for at
    most the speed (or acceleration) limit, and an avoidance part of gain > 1 can always
    override it. Without it, stage (a) learnt formation outputs of ~1.75x the limit that the
    clip throws away, so the avoidance part could barely turn the command. False for files
    made before it existed."""
    frame: str = "ned"
    """The frame the networks see vectors in. 'ned': north/east as built (files made before
    'route' existed: every training mission flew north, and those networks learnt a northward
    bias: told to fly east with nothing in view they settled 56-63 degrees off it, and a UAV left
    inside a cul-de-sac, told to fly back out, circled). 'route': every vector of the
    observation is turned into a frame whose first axis is the target block's direction (the
    route) and the outputs are turned back, so on the way the policy is rotation-equivariant by
    construction: a mission's heading, and a route that doubles back, look alike to it. Near
    the target the frame turns back to north (see route_frame_near_m), because there the swarm
    arranges itself into the formation template, which keeps a fixed north/east orientation."""
    route_frame_near_m: float = 2.0
    route_frame_far_m: float = 4.0
    """'route': beyond far_m of (route) target distance the frame is the route's; within near_m
    it is north/east; in between its first axis is the normalised blend of the two directions.
    A frame that followed the target direction all the way in spun as UAVs passed round the
    target point and broke the formation (wall N = 16: 96 -> 71 % success, zero-shot)."""
    separation_gain_per_s: float = 0.0
    """'velocity': the separation layer of the action (0: off, files made before it existed).
    The desired velocity's closing speed on each neighbour row nearer than separation_range_m
    (relative to that neighbour's own velocity, both read from the row) is capped at
    gain x (distance - separation_min_m), and on each known obstacle row nearer than that at
    gain x (gap - separation_obstacle_margin_m): barrier-function conditions, met by cyclic
    projection (Actor.separate) before the velocity loop. It reads only the observation,
    so it is the same function in training (where PPO sees it as part of the action map),
    evaluation and flight, for both policies. Why: the contacts left after session 6 were slow
    squeezes, the obstacle rows (gain 2) pushing UAVs into each other faster than the learnt
    neighbour rows pushed them apart."""
    separation_min_m: float = 0.25
    """Centre distance at which the allowed closing speed reaches zero (the 0.2 m safety distance + 0.05)."""
    separation_range_m: float = 0.6
    """Neighbours nearer than this (centre distance) and known obstacle surfaces nearer than this
    constrain the action; the formation's 0.8 m spacing stays free."""
    separation_obstacle_margin_m: float = 0.15
    """Surface distance at which the allowed closing speed on an obstacle reaches zero (body 0.1 + 0.05)."""
    separation_rounds: int = 3
    """Cyclic projection passes over the caps (1: each cap once, in row order)."""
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
        if self.avoidance_arch not in AVOIDANCE_ARCHS:
            raise ValueError(f"PolicyConfig.avoidance_arch must be one of {AVOIDANCE_ARCHS}, got {self.avoidance_arch!r}")
        if self.frame not in FRAMES:
            raise ValueError(f"PolicyConfig.frame must be one of {FRAMES}, got {self.frame!r}")
        if not (0 <= self.route_frame_near_m < self.route_frame_far_m <= self.observation.target_distance_clip_m):
            raise ValueError("PolicyConfig: need 0 <= route_frame_near_m < route_frame_far_m <= the observation's "
                             f"target_distance_clip_m, got {self.route_frame_near_m}, {self.route_frame_far_m}")
        if self.action not in ACTIONS:
            raise ValueError(f"PolicyConfig.action must be one of {ACTIONS}, got {self.action!r}")
        if not (self.separation_gain_per_s >= 0 and 0 < self.separation_min_m < self.separation_range_m
                <= self.observation.observation_distance_m):
            raise ValueError("PolicyConfig: need separation_gain_per_s >= 0 and 0 < separation_min_m < separation_range_m "
                             f"<= observation_distance_m, got {self.separation_gain_per_s}, {self.separation_min_m}, "
                             f"{self.separation_range_m}")
        if not (isinstance(self.separation_rounds, int) and self.separation_rounds >= 1 and self.separation_obstacle_margin_m >= 0):
            raise ValueError("PolicyConfig: need separation_rounds >= 1 (an int) and separation_obstacle_margin_m >= 0")
        if self.separation_gain_per_s > 0 and self.action != "velocity":
            raise ValueError("PolicyConfig.separation_gain_per_s needs action = 'velocity'")
        if not (self.tau_s > 0 and self.dt_s > 0 and self.drag_per_s >= 0):
            raise ValueError("PolicyConfig: need tau_s > 0, dt_s > 0 and drag_per_s >= 0")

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
        return dataclass_from_mapping(cls, data, "PolicyConfig")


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
        self.formation_bounded = bool(cfg.formation_bounded)
        self.obs_cfg = cfg.observation
        self.per_obstacle = cfg.avoidance_arch == "per_obstacle"
        self.self_dim, self.obstacles_start = lay.self_dim, lay.obstacles_start
        self.n_obstacles, self.obstacle_row = lay.max_obstacles, lay.obstacle_row
        avoid_in = lay.self_dim + lay.obstacle_row if self.per_obstacle else lay.obs_dim
        self.avoidance = mlp(avoid_in, cfg.avoidance_hidden, 2, 0.01)
        self.n_neighbours, self.neighbour_row = lay.max_neighbours, lay.neighbour_row
        self.avoidance_range_m, self.neighbour_range_m = float(cfg.avoidance_range_m), float(cfg.neighbour_range_m)
        self.obstacle_clip_m = float(cfg.observation.obstacle_distance_clip_m)
        self.neighbour_scale_m = float(cfg.observation.observation_distance_m)
        self.neighbours_start = lay.neighbours_start
        # 'per_obstacle' also keeps the neighbours apart while it turns the swarm round obstacles
        self.avoidance_nb = (mlp(lay.self_dim + lay.neighbour_row, cfg.avoidance_hidden, 2, 0.01)
                             if self.per_obstacle else None)
        self.separation_gain = float(cfg.separation_gain_per_s)
        self.separation_min_m, self.separation_range_m = float(cfg.separation_min_m), float(cfg.separation_range_m)
        self.separation_obstacle_margin_m = float(cfg.separation_obstacle_margin_m)
        self.separation_rounds = int(cfg.separation_rounds)
        self.log_std = nn.Parameter(torch.full((2,), float(cfg.init_log_std)))
        self.avoidance_gain = float(cfg.avoidance_gain)
        self.action = cfg.action
        self.max_accel = float(cfg.max_accel_m_s2)
        self.max_speed = float(cfg.observation.max_speed_m_s)
        self.loop_gain = velocity_loop_gain(cfg.tau_s, cfg.dt_s)
        self.drag = float(cfg.drag_per_s)
        # the valid flag of each obstacle row (last field of the row); 'per_obstacle' needs no
        # gate: its obstacle rows are zero when invalid or far, and its neighbour rows must keep
        # acting in open space (gated, they switched off whenever no obstacle was in view, and
        # a swarm trained with them flew into itself there)
        gated = cfg.avoidance_gated and not self.per_obstacle
        self.obstacle_valid_idx = [lay.obstacles_start + k * lay.obstacle_row + lay.obstacle_row - 1
                                   for k in range(lay.max_obstacles)] if gated else []
        # 'route' frame: the (north, east) index pairs of every vector in the observation (own
        # velocity, target direction; each neighbour's relative position and velocity; each
        # obstacle's direction). Scalars (distances, radii, flags, swarm size) do not turn.
        self.route_frame = cfg.frame == "route"
        self.frame_near, self.frame_far = float(cfg.route_frame_near_m), float(cfg.route_frame_far_m)
        self.target_clip_m = float(cfg.observation.target_distance_clip_m)
        pairs = [0, 2]
        pairs += [lay.neighbours_start + k * lay.neighbour_row + j for k in range(lay.max_neighbours) for j in (0, 2)]
        pairs += [lay.obstacles_start + k * lay.obstacle_row for k in range(lay.max_obstacles)]
        self.register_buffer("_pair_n", torch.tensor(pairs, dtype=torch.long), persistent=False)
        self.register_buffer("_pair_e", torch.tensor(pairs, dtype=torch.long) + 1, persistent=False)
        self.register_buffer("_north", torch.tensor([1.0, 0.0]), persistent=False)

    def to_frame(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(the observation in the route frame, the frame's (cos, sin) [..., 2]) for 'route';
        (obs, None) for 'ned'. The frame's first axis is the target block's direction far from
        the target, north near it, their normalised blend in between (PolicyConfig.route_frame_*);
        where that blend vanishes (exactly opposite halves) it keeps north."""
        if not self.route_frame:
            return obs, None
        d = obs[..., 2:4]
        n = d.norm(dim=-1, keepdim=True)
        north = self._north.to(obs.dtype)
        w = ((obs[..., 4:5] * self.target_clip_m - self.frame_near) / (self.frame_far - self.frame_near)).clamp(0.0, 1.0)
        v = w * d / n.clamp(min=1e-6) + (1.0 - w) * north
        nv = v.norm(dim=-1, keepdim=True)
        cs = torch.where(nv > 1e-6, v / nv.clamp(min=1e-6), north)
        c, s = cs[..., 0:1], cs[..., 1:2]
        xn, xe = obs[..., self._pair_n], obs[..., self._pair_e]
        out = obs.clone()
        out[..., self._pair_n] = c * xn + s * xe
        out[..., self._pair_e] = c * xe - s * xn
        return out, cs

    @staticmethod
    def from_frame(u: torch.Tensor, cs: torch.Tensor | None) -> torch.Tensor:
        """A route-frame vector ``u [..., 2]`` back in north/east."""
        if cs is None:
            return u
        c, s = cs[..., 0:1], cs[..., 1:2]
        return torch.cat((c * u[..., 0:1] - s * u[..., 1:2], s * u[..., 0:1] + c * u[..., 1:2]), -1)

    def _avoidance(self, obs: torch.Tensor) -> torch.Tensor:
        if not self.per_obstacle:
            return self.avoidance(obs)
        lead = obs.shape[:-1]
        rows = obs[..., self.obstacles_start:].reshape(*lead, self.n_obstacles, self.obstacle_row)
        own = obs[..., None, : self.self_dim].expand(*lead, self.n_obstacles, self.self_dim)
        near = (rows[..., 2:3] * self.obstacle_clip_m < self.avoidance_range_m).to(obs.dtype)
        per_row = self.avoidance(torch.cat((own, rows), -1)) * rows[..., -1:] * near  # invalid or far rows add nothing
        nb = obs[..., self.neighbours_start:self.obstacles_start].reshape(*lead, self.n_neighbours, self.neighbour_row)
        own_nb = obs[..., None, : self.self_dim].expand(*lead, self.n_neighbours, self.self_dim)
        near_nb = (nb[..., 0:2].norm(dim=-1, keepdim=True) * self.neighbour_scale_m < self.neighbour_range_m).to(obs.dtype)
        per_nb = self.avoidance_nb(torch.cat((own_nb, nb), -1)) * nb[..., -1:] * near_nb
        return per_row.sum(-2) + per_nb.sum(-2)

    def avoidance_parameters(self) -> list[nn.Parameter]:
        """The parameters of the avoidance part (both networks of 'per_obstacle')."""
        return list(self.avoidance.parameters()) + (list(self.avoidance_nb.parameters()) if self.avoidance_nb else [])

    def parts(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(formation part, avoidance part) of the mean action, both north/east."""
        x, cs = self.to_frame(obs)
        a = self.avoidance_gain * self._avoidance(x)
        if self.obstacle_valid_idx:
            a = a * obs[..., self.obstacle_valid_idx].amax(-1, keepdim=True)
        f = self.formation(x[..., : self.formation_dim])
        if self.formation_bounded:
            n = f.norm(dim=-1, keepdim=True).clamp(min=1e-6)
            f = f * (torch.tanh(n) / n)
        return self.from_frame(f, cs), self.from_frame(a, cs)

    def mean(self, obs: torch.Tensor, avoidance_on: bool = True) -> torch.Tensor:
        f, a = self.parts(obs)
        return f + a if avoidance_on else f

    def to_accel(self, u: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Network-space action ``u [..., 2]`` -> acceleration setpoint, m/s^2, norm-clipped to
        the airframe limit. 'velocity': u x max speed, norm-clipped to it, tracked by the
        airframe's velocity loop over one step from the own velocity (obs[..., 0:2])."""
        return self.accel_and_velocity(u, obs)[0]

    def accel_and_velocity(self, u: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(to_accel's acceleration, the desired velocity it tracks: None for 'accel'), the
        separation layer run once for both (a flying agent sends one and logs the other)."""
        v_des = None
        if self.action == "accel":
            a = u * self.max_accel
        else:
            v = obs[..., 0:2] * self.max_speed
            v_des = self.desired_velocity(u, obs)
            a = (v_des - v) * self.loop_gain + self.drag * v
        n = a.norm(dim=-1, keepdim=True)
        return a * (self.max_accel / n.clamp(min=self.max_accel)), v_des

    def desired_velocity(self, u: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """'velocity': network-space ``u [..., 2]`` -> the desired velocity, m/s: u x max speed,
        norm-clipped to it, then the separation layer (if on). What the velocity loop tracks in
        training and evaluation, and the velocity setpoint a flying agent sends."""
        v_des = u * self.max_speed
        n = v_des.norm(dim=-1, keepdim=True)
        v_des = v_des * (self.max_speed / n.clamp(min=self.max_speed))
        if self.separation_gain > 0:
            v_des = self.separate(v_des, obs[..., 0:2] * self.max_speed, obs)
        return v_des

    def separate(self, v_des: torch.Tensor, v: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """The separation layer (PolicyConfig.separation_gain_per_s): ``v_des [..., 2]`` moved the
        least way that caps its closing speed on every near neighbour row (relative to that
        neighbour's velocity) and every near obstacle row it knows (the obstacle is still) at
        gain x (gap - margin). The caps are half-planes in velocity space; cyclic projection onto
        them (separation_rounds passes) approaches the nearest velocity that meets them all, so a
        UAV squeezed between a neighbour and a disc is not pushed from one into the other."""
        lead = obs.shape[:-1]
        nb = obs[..., self.neighbours_start:self.obstacles_start].reshape(*lead, self.n_neighbours, self.neighbour_row)
        rel = nb[..., 0:2] * self.neighbour_scale_m                      # [..., M, 2] metres
        v_nb = v[..., None, :] + nb[..., 2:4] * (2.0 * self.max_speed)  # the neighbour's velocity
        d = rel.norm(dim=-1)                                             # [..., M]
        u = [rel / d.clamp(min=1e-6)[..., None]]
        act = [(nb[..., -1] > 0.5) & (d < self.separation_range_m)]
        cap = [self.separation_gain * (d - self.separation_min_m) + (v_nb * u[0]).sum(-1)]  # on v_des . u
        if self.n_obstacles:
            ob = obs[..., self.obstacles_start:].reshape(*lead, self.n_obstacles, self.obstacle_row)
            gap = ob[..., 2] * self.obstacle_clip_m                      # surface distance, m
            u.append(ob[..., 0:2] / ob[..., 0:2].norm(dim=-1, keepdim=True).clamp(min=1e-6))
            act.append((ob[..., -1] > 0.5) & (gap < self.separation_range_m))
            cap.append(self.separation_gain * (gap - self.separation_obstacle_margin_m))
        u, act, cap = torch.cat(u, -2), torch.cat(act, -1), torch.cat(cap, -1)
        # a row active nowhere in the batch moves nothing (its excess is an exact zero): leave it
        # out of the loop. A flying UAV has one or two near rows of its 14-20; the result is
        # bit-identical (tests/test_separation_layer.py)
        rows = act.reshape(-1, act.shape[-1]).any(0).nonzero().flatten().tolist()
        for _ in range(self.separation_rounds):
            for k in rows:
                excess = (v_des * u[..., k, :]).sum(-1) - cap[..., k]
                excess = torch.where(act[..., k], excess.clamp(min=0.0), torch.zeros_like(excess))
                v_des = v_des - excess[..., None] * u[..., k, :]
        return v_des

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

    def __init__(self, cfg: PolicyConfig, actor: Actor, manifest: dict | None = None, path: Path | None = None):
        torch.set_num_threads(1)  # the companion computer and the shared CI box have few cores
        self.cfg = cfg
        self.actor = actor.eval()
        self.manifest = manifest or {}
        self.path = path
        """The file it was loaded from (its manifest's fallback_policy is named beside it)."""

    def fallback(self, load=None) -> "FormationPolicy | None":
        """The policy a follower flies while it has no fresh broadcast: the manifest's
        ``fallback_policy`` (a file beside this one; SemanticBC-DecAF names DecAF), or None.
        ``load(path)`` loads it (default FormationPolicy.load; a flying agent passes its shared
        models' loader). Raises ValueError if it reads another observation layout."""
        name = self.manifest.get("fallback_policy")
        if not name or self.path is None:
            return None
        path = self.path.parent / name
        fb = (load or FormationPolicy.load)(str(path))
        if fb.cfg.observation != self.cfg.observation:
            raise ValueError(f"the fallback policy {path} reads another observation layout than {self.path}")
        return fb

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
        return cls(cfg, actor, manifest, Path(path))

    def with_separation(self, gain_per_s: float) -> "FormationPolicy":
        """The same networks with the action's separation layer at ``gain_per_s`` (0: off): an
        ablation of the layer, not a file; the manifest says which gain the file ships."""
        cfg = replace(self.cfg, separation_gain_per_s=float(gain_per_s))
        actor = Actor(cfg)
        actor.load_state_dict(self.actor.state_dict())
        return FormationPolicy(cfg, actor, self.manifest, self.path)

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

    @property
    def part_units(self) -> str:
        """Units of act_parts(): 'm/s^2' ('accel' policies) or 'm/s' ('velocity' policies)."""
        return "m/s^2" if self.cfg.action == "accel" else "m/s"

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Acceleration setpoints, north/east m/s^2, ``[M, 2]``, clipped to the airframe limit."""
        o = self.check(obs)
        return self.actor.to_accel(self.actor.mean(o), o).numpy().astype(np.float64)

    @torch.no_grad()
    def act_parts(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The formation and avoidance parts, unclipped, in :attr:`part_units` (m/s^2 for an
        'accel' policy, desired velocity m/s for a 'velocity' one); their sum is the action
        before the limits."""
        f, a = self.actor.parts(self.check(obs))
        s = self.cfg.max_accel_m_s2 if self.cfg.action == "accel" else self.cfg.observation.max_speed_m_s
        return f.numpy().astype(np.float64) * s, a.numpy().astype(np.float64) * s
