"""A last-line collision shield between the formation policy and the autopilot.

Flying code should not trust a learned policy alone near obstacles and neighbours: like
ArduPilot's simple avoidance or PX4's collision prevention, this filter passes the policy's
acceleration through unchanged unless it would close on something too fast. For every
obstacle surface, geofence wall or neighbour closer than ``warning_m`` it bounds the closing
speed one policy period from now by ``closing_gain_per_s`` x the room left before the safety
distance (a discrete control-barrier condition: the room then shrinks at most exponentially
and never reaches zero; inside the safety distance it asks for separation at that rate). All
contacts' bounds are half-planes on the acceleration; the command is moved onto their
intersection by cyclic projection, the least change that satisfies them all, so a push away
from one contact is never a push into another (the shield before session 8 summed one edit
and one push per contact, and a UAV squeezed between neighbours was pushed into them). Pure:
arrays in, arrays out; the agent counts the steps on which it changed the command.
:func:`shield_accelerations` is the same filter over a batch of UAVs (an agent host's tick),
:func:`shield_acceleration` the one-UAV reference it is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl.dynamics import DEFAULT_AIRFRAME

__all__ = ["ShieldConfig", "shield_acceleration", "shield_accelerations"]


@dataclass(frozen=True)
class ShieldConfig:
    enabled: bool = True
    safety_m: float = 0.2
    """Gap never to be crossed (the paper's minimum safety distance, UAV to UAV)."""
    warning_m: float = 1.0
    """Gap below which a contact is considered (the closing-speed bound is inactive further out:
    gain x the room exceeds any closing speed this airframe reaches)."""
    obstacle_margin_m: float = 0.15
    """Extra gap kept from obstacle surfaces (the vehicle's body radius and some)."""
    neighbour_margin_m: float = 0.15
    """Extra gap kept from neighbours: their states come over the radio at 5-10 Hz with latency,
    so they are up to ~0.2 s old (reckoned forward with a velocity that old)."""
    max_accel_m_s2: float = DEFAULT_AIRFRAME.max_accel_m_s2
    """The airframe's horizontal acceleration limit (sitl.dynamics, not a copy)."""
    closing_gain_per_s: float = 1.5
    """Closing speed allowed per metre of room left before the safety distance (1/s): the room
    decays no faster than exp(-gain t). With neighbour states 0.2 s old, 1.5 with the 0.15 m
    margin kept 10-UAV crossings contact-free where 2.0 with 0.1 m did not (tests/test_safety.py)."""
    period_s: float = 0.1
    """The policy period: the bound is on the closing speed one period after the command."""
    rounds: int = 4
    """Rounds of cyclic projection over the contacts' half-planes."""

    def __post_init__(self) -> None:
        if not 0 < self.safety_m < self.warning_m:
            raise ValueError(f"need 0 < safety_m < warning_m, got {self.safety_m}, {self.warning_m}")
        if not (self.max_accel_m_s2 > 0 and self.closing_gain_per_s > 0 and self.period_s > 0 and self.rounds >= 1
                and self.obstacle_margin_m >= 0 and self.neighbour_margin_m >= 0):
            raise ValueError("max_accel_m_s2, closing_gain_per_s, period_s and rounds must be > 0; the margins >= 0")


def shield_acceleration(accel_ne: np.ndarray, pos_ne: np.ndarray, vel_ne: np.ndarray, *,
                        neighbour_ne: np.ndarray, neighbour_vel_ne: np.ndarray,
                        obstacle_ne: np.ndarray, obstacle_radius_m: np.ndarray,
                        fence_ne_m: tuple[float, float, float, float] | None = None,
                        cfg: ShieldConfig = ShieldConfig()) -> tuple[np.ndarray, int]:
    """Return (the shielded acceleration [2], the number of contacts whose bound changed it).

    ``fence_ne_m`` = (north_min, north_max, east_min, east_max) adds the geofence's four walls,
    each as a contact at the nearest point of the wall.
    """
    a = np.asarray(accel_ne, np.float64).copy()
    if not cfg.enabled:
        return a, 0
    pos, vel = np.asarray(pos_ne, np.float64), np.asarray(vel_ne, np.float64)
    if fence_ne_m is not None:
        n0, n1, e0, e1 = fence_ne_m
        walls = np.array([[n0, pos[1]], [n1, pos[1]], [pos[0], e0], [pos[0], e1]])
        obstacle_ne = np.concatenate((np.asarray(obstacle_ne, np.float64).reshape(-1, 2), walls))
        obstacle_radius_m = np.concatenate((np.asarray(obstacle_radius_m, np.float64).reshape(-1), np.zeros(4)))
    # contacts: direction towards it, gap, and the velocity it closes with (a neighbour's own
    # velocity taken as constant; each UAV keeps the whole bound, so two that meet both brake)
    rel_n = np.asarray(neighbour_ne, np.float64).reshape(-1, 2) - pos
    rel_o = np.asarray(obstacle_ne, np.float64).reshape(-1, 2) - pos
    dist_n, dist_o = np.linalg.norm(rel_n, axis=-1), np.linalg.norm(rel_o, axis=-1)
    gap = np.concatenate((dist_n - cfg.neighbour_margin_m,
                          dist_o - np.asarray(obstacle_radius_m, np.float64).reshape(-1) - cfg.obstacle_margin_m))
    near = gap < cfg.warning_m
    if not near.any():
        return a, 0
    rel = np.concatenate((rel_n, rel_o))[near]
    u = rel / np.maximum(np.linalg.norm(rel, axis=-1), 1e-6)[:, None]
    other_vel = np.concatenate((np.asarray(neighbour_vel_ne, np.float64).reshape(-1, 2), np.zeros_like(rel_o)))[near]
    # (vel + a T - other_vel) . u <= gain (gap - safety)   <=>   a . u <= bound
    bound = (cfg.closing_gain_per_s * (gap[near] - cfg.safety_m) - np.einsum("kd,kd->k", vel - other_vel, u)) \
        / cfg.period_s
    changed = np.zeros(len(u), bool)
    for _ in range(cfg.rounds):
        for k in range(len(u)):
            excess = float(a @ u[k]) - bound[k]
            if excess > 1e-9:
                a -= excess * u[k]
                changed[k] = True
    n = np.linalg.norm(a)
    if n > cfg.max_accel_m_s2:
        a *= cfg.max_accel_m_s2 / n
    return a, int(changed.sum())


def shield_accelerations(accel_ne: np.ndarray, pos_ne: np.ndarray, vel_ne: np.ndarray, *,
                         neighbour_ne: np.ndarray, neighbour_vel_ne: np.ndarray, neighbour_valid: np.ndarray,
                         obstacle_ne: np.ndarray, obstacle_radius_m: np.ndarray, obstacle_valid: np.ndarray,
                         fence_ne_m: list, cfg: ShieldConfig = ShieldConfig()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`shield_acceleration` for B UAVs at once: (accelerations [B, 2], contacts that
    changed each [B]). ``neighbour_* [B, M, ...]`` and ``obstacle_* [B, K, ...]`` are padded,
    rows past a UAV's own marked invalid; ``fence_ne_m`` one entry per UAV (a 4-tuple or None).

    Each UAV's near contacts keep the reference's order (neighbours, obstacles, walls) and are
    projected on in the same sequence, so each row is the reference's answer up to the
    rounding of a two-term dot product (tests/test_safety.py)."""
    a = np.array(accel_ne, np.float64).reshape(-1, 2)
    b = len(a)
    if not cfg.enabled or b == 0:
        return a, np.zeros(b, np.int64)
    pos, vel = np.asarray(pos_ne, np.float64), np.asarray(vel_ne, np.float64)
    nb, nb_vel = np.asarray(neighbour_ne, np.float64), np.asarray(neighbour_vel_ne, np.float64)
    ob, ob_r = np.asarray(obstacle_ne, np.float64), np.asarray(obstacle_radius_m, np.float64)
    nb_ok, ob_ok = np.asarray(neighbour_valid, bool), np.asarray(obstacle_valid, bool)
    # the geofence's four walls, each a contact at the nearest point of the wall (radius 0)
    walls = np.zeros((b, 4, 2))
    wall_ok = np.zeros((b, 4), bool)
    for i, g in enumerate(fence_ne_m):
        if g is not None:
            n0, n1, e0, e1 = g
            walls[i] = [[n0, pos[i, 1]], [n1, pos[i, 1]], [pos[i, 0], e0], [pos[i, 0], e1]]
            wall_ok[i] = True
    rel_n = nb - pos[:, None]
    rel_o = np.concatenate((ob, walls), 1) - pos[:, None]
    dist_n = np.sqrt((rel_n * rel_n).sum(-1))  # np.linalg.norm's arithmetic
    dist_o = np.sqrt((rel_o * rel_o).sum(-1))
    gap = np.concatenate((dist_n - cfg.neighbour_margin_m,
                          dist_o - np.concatenate((ob_r, np.zeros((b, 4))), 1) - cfg.obstacle_margin_m), 1)
    near = np.concatenate((nb_ok, ob_ok, wall_ok), 1) & (gap < cfg.warning_m)
    counts = near.sum(1)
    c = int(counts.max())
    if c == 0:
        return a, np.zeros(b, np.int64)
    # each UAV's near contacts packed to the front, in order; slots past its own never bind
    order = np.argsort(~near, axis=1, kind="stable")[:, :c]
    used = np.take_along_axis(near, order, 1)
    rel = np.take_along_axis(np.concatenate((rel_n, rel_o), 1), order[..., None], 1)
    other = np.take_along_axis(np.concatenate((nb_vel, np.zeros_like(rel_o)), 1), order[..., None], 1)
    g = np.take_along_axis(gap, order, 1)
    u = rel / np.maximum(np.sqrt((rel * rel).sum(-1)), 1e-6)[..., None]
    w = vel[:, None] - other
    bound = (cfg.closing_gain_per_s * (g - cfg.safety_m) - (w[..., 0] * u[..., 0] + w[..., 1] * u[..., 1])) \
        / cfg.period_s
    bound = np.where(used, bound, np.inf)
    changed = np.zeros((b, c), bool)
    for _ in range(cfg.rounds):
        for k in range(c):
            excess = a[:, 0] * u[:, k, 0] + a[:, 1] * u[:, k, 1] - bound[:, k]
            hit = excess > 1e-9
            if hit.any():
                a -= np.where(hit, excess, 0.0)[:, None] * u[:, k]
                changed[:, k] |= hit
    n = np.sqrt((a * a).sum(-1))
    over = (n > cfg.max_accel_m_s2) & (counts > 0)  # a UAV with nothing near passes unclipped, as in the reference
    a[over] *= (cfg.max_accel_m_s2 / n[over])[:, None]
    return a, changed.sum(1)
