"""The pure pieces of MAPPO that drift and are oracle-tested: generalised advantage estimation,
the clipped PPO surrogate, the clipped Huber value loss, and the running value normalisation.
"""

from __future__ import annotations

import torch

__all__ = ["gae", "policy_loss", "value_loss", "ValueNorm"]


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a rollout ``[T, E]``.

    ``dones[t]`` = 1 when the episode ended at step t (no bootstrap from t+1); ``next_value``
    ``[E]`` is the value of the observation after the last step. Returns (advantages, returns).
    """
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(t_len)):
        v_next = next_value if t == t_len - 1 else values[t + 1]
        keep = 1.0 - dones[t]
        delta = rewards[t] + gamma * v_next * keep - values[t]
        last = delta + gamma * lam * keep * last
        adv[t] = last
    return adv, adv + values


def policy_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """Clipped PPO surrogate, to minimise: -mean(min(r A, clip(r, 1-e, 1+e) A)). (The codec's
    trainer has its own copy of these lines, inside a one-step-bandit loss: see
    comms.codec.ppo.ppo_loss for why the two cores stay apart.)"""
    ratio = (new_logp - old_logp).exp()
    return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()


def value_loss(new_v: torch.Tensor, old_v: torch.Tensor, target: torch.Tensor, clip: float, delta: float) -> torch.Tensor:
    """Clipped Huber value loss (MAPPO): mean(max(huber(v - R), huber(v_clipped - R)))."""
    clipped = old_v + (new_v - old_v).clamp(-clip, clip)
    h = torch.nn.functional.huber_loss
    return torch.max(h(new_v, target, reduction="none", delta=delta), h(clipped, target, reduction="none", delta=delta)).mean()


class ValueNorm:
    """Running mean/std of the value targets (debiased EMA, as MAPPO's ValueNorm)."""

    def __init__(self, beta: float = 0.99):
        self.beta = beta
        self.mean = torch.zeros(())
        self.mean_sq = torch.zeros(())
        self.debias = torch.zeros(())

    def update(self, x: torch.Tensor) -> None:
        b = self.beta
        self.mean = b * self.mean + (1 - b) * x.mean()
        self.mean_sq = b * self.mean_sq + (1 - b) * (x * x).mean()
        self.debias = b * self.debias + (1 - b)

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp(min=1e-5)
        mean, mean_sq = self.mean / d, self.mean_sq / d
        return mean, (mean_sq - mean * mean).clamp(min=1e-4).sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return (x - m) / s

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return x * s + m

    def state_dict(self) -> dict:
        return {"mean": self.mean, "mean_sq": self.mean_sq, "debias": self.debias}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.mean_sq, self.debias = d["mean"], d["mean_sq"], d["debias"]
