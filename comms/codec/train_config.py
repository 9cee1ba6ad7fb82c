"""What a codec training run is: :class:`TrainConfig` (the hyper-parameters, defaults = the
shipped PPO run), :class:`RunConfig` (codec shape + training, what a config file holds) and
:func:`load_run_config`, which reads one and fails loudly on unknown keys.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ..dataclass_config import dataclass_from_mapping
from .semantic import CodecConfig

__all__ = ["ALGOS", "TrainConfig", "RunConfig", "load_run_config"]

ALGOS = ("ppo", "mse")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters. Defaults are the shipped PPO run (comms/configs/codec_ppo.json)."""

    algo: str = "ppo"
    """'ppo' (alternating: decoders supervised, encoder by PPO) or 'mse' (end to end)."""
    seed: int = 1
    """Seeds the torch generator (init, sampling, channel) and the data chunks."""
    init_from: str = "models/codec_mse.pt"
    """A codec file (same codec config) whose encoder and decoders start the run; "" starts
    from random init. The shipped PPO codec starts from the MSE codec, because PPO from
    scratch barely moved the encoder in our CPU budget (see docs/codec.md)."""
    rounds: int = 400
    """Training rounds (PPO: L decoder updates + one PPO update each; MSE: one step each)."""
    batch_size: int = 32
    """Images per decoder update, per PPO rollout and per MSE step."""
    decoder_lr: float = 1e-3
    encoder_lr: float = 3e-5
    """PPO: Adam step for the encoder policy, small because one step's KL grows as
    D * delta^2 / std^2 over the D = 2k = 1024 action values (3e-4 gave KL ~ 2 per step);
    MSE: the encoder's step in the joint update (its config sets 1e-3)."""
    value_lr: float = 1e-3
    local_updates: int = 2
    """L: supervised decoder updates per round before each encoder update (PPO only)."""
    ppo_epochs: int = 4
    """Passes of the clipped-surrogate update over one rollout (one mini-batch, as MAPPO)."""
    samples_per_image: int = 8
    """Actions drawn per image in a rollout; more samples cut the policy-gradient variance."""
    antithetic: bool = True
    """Draw the exploration noise in mirrored pairs (+eps, -eps) and let each pair meet the
    same channel realisation (common random numbers): the pair's reward difference then
    comes from the action alone, which cuts the policy-gradient variance several-fold
    without biasing it (each sample is still a draw from the policy)."""
    clip_coef: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    """Entropy bonus on the mean per-value entropy; 0 lets the learned std shrink (CleanRL's
    continuous-action default)."""
    max_grad_norm: float = 0.5
    target_kl: float = 0.15
    """Stop a round's PPO epochs once the approximate KL exceeds this (CleanRL's target_kl);
    0 disables."""
    finetune_updates: int = 200
    """PPO only: decoder steps on the deterministic mean after the last round."""
    pool_size: int = 2048
    """Ring buffer of rendered training views."""
    pool_refresh: int = 16
    """Fresh views rendered into the buffer each round."""
    scenario_names: tuple[str, ...] = ("sparse", "dense", "corridor", "empty")
    eval_every: int = 100
    eval_images: int = 32
    eval_snrs_db: tuple[float, ...] = (-5.0, 0.0, 5.0, 10.0, 20.0)
    ckpt_every: int = 100
    run_dir: str = "runs/codec_ppo"
    """Checkpoints, the run's config file and metrics.jsonl go here (git-ignored)."""
    out: str = "models/codec_ppo.pt"
    """The shipped weights file (plus its .manifest.json)."""
    storage_dtype: str = "float16"
    """Halves the shipped file; the quality test checks that quality holds."""
    floor_margin_db: float = 0.5
    """The manifest's quality floor = final eval PSNR minus this margin."""
    link: str = "ideal"
    """'ideal': float symbols through the differentiable channel (issue 3); 'radio': the link
    as the radio sends it (``comms.codec.link``: leader and shim quantisers, straight-through
    for MSE, and fragment erasures), issue 29."""
    fragment_loss_max: float = 0.0
    """'radio' link: each training image's fragment-loss probability is drawn U[0, this]."""
    lr_decay: str = "none"
    """'none' or 'cosine' (every learning rate decays to 10 % of its value over the rounds)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        object.__setattr__(self, "scenario_names", tuple(self.scenario_names))
        object.__setattr__(self, "eval_snrs_db", tuple(float(s) for s in self.eval_snrs_db))
        for name in ("rounds", "batch_size", "local_updates", "ppo_epochs", "samples_per_image",
                     "pool_size", "pool_refresh", "eval_every", "eval_images", "ckpt_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        from .link import LINKS

        if self.link not in LINKS:
            raise ValueError(f"link must be one of {LINKS}, got {self.link!r}")
        if not 0.0 <= self.fragment_loss_max < 1.0:
            raise ValueError(f"fragment_loss_max must be in [0, 1), got {self.fragment_loss_max}")
        if self.fragment_loss_max > 0 and self.link != "radio":
            raise ValueError("fragment_loss_max needs link = 'radio'")
        if self.lr_decay not in ("none", "cosine"):
            raise ValueError(f"lr_decay must be 'none' or 'cosine', got {self.lr_decay!r}")
        if self.target_kl < 0:
            raise ValueError("target_kl must be >= 0 (0 disables)")
        if self.finetune_updates < 0:
            raise ValueError("finetune_updates must be >= 0")
        if self.antithetic and self.samples_per_image % 2:
            raise ValueError("antithetic sampling needs an even samples_per_image")
        if self.pool_refresh > self.pool_size:
            raise ValueError("pool_refresh must not exceed pool_size")
        for name in ("decoder_lr", "encoder_lr", "value_lr", "clip_coef", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class RunConfig:
    """One run = a codec shape + how to train it; this is what a config file holds."""

    codec: CodecConfig = dataclasses.field(default_factory=CodecConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        t = dataclasses.asdict(self.train)
        t = {k: list(v) if isinstance(v, tuple) else v for k, v in t.items()}
        return {"codec": self.codec.to_dict(), "train": t}


def load_run_config(data: Mapping[str, Any] | str | Path) -> RunConfig:
    """A JSON config file (or its dict) -> RunConfig; unknown keys anywhere fail loudly."""
    where = "run config"
    if not isinstance(data, Mapping):
        path = Path(data)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read run config {path}: {e}") from None
        where = f"run config {path}"
    return dataclass_from_mapping(RunConfig, data, where)
