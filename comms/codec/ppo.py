"""The small pure pieces of codec training: PPO's clipped-surrogate loss, the PSNR reward, the
value baseline V(image), the antithetic exploration noise and the rollout reward measured
through each receiver's channel (``_channel``, the per-image SNR draw the MSE path uses too).
"""

from __future__ import annotations

import torch
from torch import nn

from ..channel import apply_channel_torch
from .semantic import CodecConfig

__all__ = ["ppo_loss", "psnr_reward_db", "ValueNet"]


def ppo_loss(new_logprob: torch.Tensor, old_logprob: torch.Tensor, advantages: torch.Tensor,
             new_value: torch.Tensor, returns: torch.Tensor, entropy: torch.Tensor, *,
             clip_coef: float, vf_coef: float, ent_coef: float) -> tuple[torch.Tensor, dict]:
    """PPO's clipped surrogate + value loss - entropy bonus, all per-sample vectors [N].

    Returns the scalar loss and detached stats (policy loss, value loss, entropy, clip
    fraction, approximate KL).

    Why not MAPPO's core (autonomy.policy.ppo: gae, policy_loss, value_loss, ValueNorm): the
    codec's episode is one step (encode one image, get its PSNR), so its return is the reward
    itself: no GAE, no bootstrapped or normalised value targets, and a plain squared-error
    baseline V(image) instead of MAPPO's clipped Huber loss on normalised returns. What the two
    share is the clipped surrogate's three lines; sharing them would make comms import autonomy
    (the package rule is the other way) or add a package for them.
    """
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    pg1 = -advantages * ratio
    pg2 = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    pg_loss = torch.max(pg1, pg2).mean()
    v_loss = 0.5 * (new_value - returns).pow(2).mean()
    ent = entropy.mean()
    loss = pg_loss - ent_coef * ent + vf_coef * v_loss
    with torch.no_grad():
        stats = {"pg_loss": pg_loss.item(), "v_loss": v_loss.item(), "entropy": ent.item(),
                 "clipfrac": ((ratio - 1.0).abs() > clip_coef).float().mean().item(),
                 "approx_kl": ((ratio - 1.0) - log_ratio).mean().item()}
    return loss, stats


def psnr_reward_db(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR in dB of images in [0, 1] ([B,3,H,W] -> [B]); the receivers' reward.

    PSNR rather than -MSE: it is the evaluation metric, and being logarithmic it weighs a
    relative improvement on a plain frame and on a busy one alike, so one value baseline
    fits both.
    """
    mse = (recon - target).pow(2).flatten(1).mean(1)
    return -10.0 * torch.log10(mse.clamp_min(1e-10))


class ValueNet(nn.Module):
    """V(image): expected reward (dB) of the current policy; the PPO baseline."""

    def __init__(self, cfg: CodecConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=4, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 5, stride=4, padding=2), nn.ReLU(),
            nn.Flatten(), nn.LazyLinear(64), nn.ReLU(), nn.Linear(64, 1),
        )
        self.net(torch.zeros(1, 3, cfg.image_height_px, cfg.image_width_px))  # materialise lazy layer
        # Start near typical rewards so early advantages are not dominated by the offset.
        nn.init.constant_(self.net[-1].bias, 15.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x - 0.5).squeeze(-1)


def _channel(tx: torch.Tensor, recv, gen: torch.Generator) -> torch.Tensor:
    """One receiver's channel, with per-image SNR uniform in its range."""
    u = torch.rand(tx.shape[0], generator=gen)
    snr = recv.snr_min_db + (recv.snr_max_db - recv.snr_min_db) * u
    return apply_channel_torch(tx, kind=recv.channel, snr_db=snr, generator=gen, csi=recv.csi)


def _link(tx: torch.Tensor, recv, gen: torch.Generator, cc: CodecConfig | None = None, link: str = "ideal",
          fragment_loss_max: float = 0.0, ste: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One receiver's link: 'ideal' is ``_channel`` (no mask); 'radio' draws the per-image SNR,
    then the per-image fragment-loss rate U[0, fragment_loss_max], then runs
    ``comms.codec.link.radio_link_torch``. Returns (received values, erasure mask or None)."""
    if link == "ideal":
        return _channel(tx, recv, gen), None
    from .link import radio_link_torch

    u = torch.rand(tx.shape[0], generator=gen)
    snr = recv.snr_min_db + (recv.snr_max_db - recv.snr_min_db) * u
    loss = fragment_loss_max * torch.rand(tx.shape[0], generator=gen)
    return radio_link_torch(tx, kind=recv.channel, snr_db=snr, csi=recv.csi, bits=cc.bits_per_value,
                            scale=cc.quant_scale, fragment_loss=loss, gen=gen, ste=ste)


def _exploration_noise(shape: torch.Size, antithetic: bool, gen: torch.Generator) -> torch.Tensor:
    """Standard normal noise [S*B, D]; antithetic: the second half mirrors the first."""
    if not antithetic:
        return torch.randn(shape, generator=gen)
    half = torch.randn((shape[0] // 2, *shape[1:]), generator=gen)
    return torch.cat([half, -half])


def _rollout_reward(tx: torch.Tensor, x: torch.Tensor, cc: CodecConfig, decs, antithetic: bool,
                    gen: torch.Generator, link: str = "ideal", fragment_loss_max: float = 0.0) -> torch.Tensor:
    """Mean PSNR reward over the receivers [S*B]; with antithetic pairs both halves see the
    same SNR draw, fade, noise and fragment losses (the generator is rewound between halves).
    The link is run exactly (no gradient: the reward is all PPO gets)."""
    rewards = []

    def send(t):
        return _link(t, r, gen, cc, link, fragment_loss_max, ste=False)

    for r, d in zip(cc.receivers, decs):
        if antithetic:
            h = tx.shape[0] // 2
            state = gen.get_state()
            y1, m1 = send(tx[:h])
            gen.set_state(state)
            y2, m2 = send(tx[h:])
            y = torch.cat([y1, y2])
            m = None if m1 is None else torch.cat([m1, m2])
        else:
            y, m = send(tx)
        rewards.append(psnr_reward_db(d(y, m), x))
    return torch.stack(rewards).mean(0)
