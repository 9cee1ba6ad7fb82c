"""Training of the semantic broadcast codec: PPO (the paper's method) and end-to-end MSE.

Read top to bottom, CleanRL-style: the config, the data, the small pure pieces (the PPO loss,
the reward), then one training loop per algorithm, then ``main``.

PPO (``algo = "ppo"``), alternating per round:

1. *Decoders, locally*: each receiver ``m`` (its own channel kind and SNR range) takes
   ``local_updates`` supervised MSE steps on symbols sampled from the current encoder policy
   (detached: nothing flows back to the encoder) and passed through its channel.
2. *Shared encoder, by PPO*: a one-step bandit. State = image, action = the real symbol
   vector ``a ~ N(mu(image), std^2)``, reward = the PSNR (dB) of the reconstructions measured
   at the receivers (mean over them). Advantage = reward - V(image) (a small value network),
   clipped surrogate, value loss, entropy term, ``ppo_epochs`` passes over the rollout.
   The channel is never differentiated.
3. After the last round, the decoders take ``finetune_updates`` more supervised steps on
   the encoder's deterministic mean (what the leader sends at inference), encoder frozen.

MSE (``algo = "mse"``, the paper's "w/t MSE"): the same networks trained end to end through
the differentiable channel (``comms.channel.apply_channel_torch``) with MSE summed over the
receivers.

Data: leader views rendered on the fly by the ``views`` the caller hands in (the CLI's:
``sitl.camera.sample_training_views`` from random seeded scenarios, through
``sitl.codec_views.render_views``; comms imports no simulator) into a ring buffer
(``pool_size`` images, ``pool_refresh`` new ones per round, each chunk seeded by
``(seed, round)``, so a resumed run rebuilds the exact buffer). Nothing is downloaded.

Run: ``codec-train --config comms/configs/codec_ppo.json`` (the shipped PPO codec) or
``codec-train --config comms/configs/codec_mse.json``; ``--resume`` continues from the run
directory's checkpoint; ``--rounds`` / ``--out`` override for smoke runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..channel import apply_channel_torch, normalize_power_torch
from .semantic import CodecConfig, Decoder, Encoder, SemanticCodec
from .evaluate import EVAL_SEED, ViewSource, evaluate_semantic, render_eval_images
from .weights import save_weights

__all__ = [
    "TrainConfig",
    "RunConfig",
    "load_run_config",
    "ppo_loss",
    "psnr_reward_db",
    "ValueNet",
    "ImagePool",
    "train",
    "main",
]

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

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        object.__setattr__(self, "scenario_names", tuple(self.scenario_names))
        object.__setattr__(self, "eval_snrs_db", tuple(float(s) for s in self.eval_snrs_db))
        for name in ("rounds", "batch_size", "local_updates", "ppo_epochs", "samples_per_image",
                     "pool_size", "pool_refresh", "eval_every", "eval_images", "ckpt_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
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
    if not isinstance(data, Mapping):
        path = Path(data)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read run config {path}: {e}") from None
    unknown = sorted(set(data) - {"codec", "train"})
    if unknown:
        raise ValueError(f"run config: unknown top-level keys {unknown}; use 'codec' and 'train'")
    tdata = dict(data.get("train", {}))
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    bad = sorted(set(tdata) - names)
    if bad:
        raise ValueError(f"train config: unknown keys {bad}; allowed keys are {sorted(names)}")
    return RunConfig(codec=CodecConfig.from_dict(data.get("codec", {})), train=TrainConfig(**tdata))


# ---------------------------------------------------------------------------------------
# Data: a ring buffer of rendered views, exactly rebuildable from (seed, round)
# ---------------------------------------------------------------------------------------
class ImagePool:
    """``pool_size`` uint8 views; round ``r`` overwrites ``pool_refresh`` slots cyclically."""

    def __init__(self, cfg: TrainConfig, codec_cfg: CodecConfig, views: ViewSource):
        self.cfg = cfg
        self.views = views
        self.width_px, self.height_px = codec_cfg.image_width_px, codec_cfg.image_height_px
        self.images = np.empty((cfg.pool_size, codec_cfg.image_height_px, codec_cfg.image_width_px, 3), np.uint8)

    def _render(self, n: int, *key: int) -> np.ndarray:
        rng = np.random.default_rng([self.cfg.seed, *key])
        return self.views(n, rng, width_px=self.width_px, height_px=self.height_px,
                          scenario_names=self.cfg.scenario_names)

    def refresh(self, round_idx: int) -> None:
        n = self.cfg.pool_refresh
        start = (round_idx * n) % self.cfg.pool_size
        idx = (start + np.arange(n)) % self.cfg.pool_size
        self.images[idx] = self._render(n, 1, round_idx)

    def rebuild(self, next_round: int) -> None:
        """The buffer as it stood before round ``next_round`` (fresh runs: next_round = 0)."""
        self.images[:] = self._render(self.cfg.pool_size, 0)
        per = math.ceil(self.cfg.pool_size / self.cfg.pool_refresh)
        for r in range(max(0, next_round - per), next_round):
            self.refresh(r)

    def batch(self, n: int, gen: torch.Generator) -> torch.Tensor:
        idx = torch.randint(0, self.cfg.pool_size, (n,), generator=gen).numpy()
        x = self.images[idx].astype(np.float32) / 255.0
        return torch.from_numpy(x.transpose(0, 3, 1, 2).copy())


# ---------------------------------------------------------------------------------------
# Small pure pieces
# ---------------------------------------------------------------------------------------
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


def _exploration_noise(shape: torch.Size, antithetic: bool, gen: torch.Generator) -> torch.Tensor:
    """Standard normal noise [S*B, D]; antithetic: the second half mirrors the first."""
    if not antithetic:
        return torch.randn(shape, generator=gen)
    half = torch.randn((shape[0] // 2, *shape[1:]), generator=gen)
    return torch.cat([half, -half])


def _rollout_reward(tx: torch.Tensor, x: torch.Tensor, cc: CodecConfig, decs, antithetic: bool,
                    gen: torch.Generator) -> torch.Tensor:
    """Mean PSNR reward over the receivers [S*B]; with antithetic pairs both halves see the
    same SNR draw, fade and noise (the generator is rewound between halves)."""
    rewards = []
    for r, d in zip(cc.receivers, decs):
        if antithetic:
            h = tx.shape[0] // 2
            state = gen.get_state()
            y1 = _channel(tx[:h], r, gen)
            gen.set_state(state)
            y = torch.cat([y1, _channel(tx[h:], r, gen)])
        else:
            y = _channel(tx, r, gen)
        rewards.append(psnr_reward_db(d(y), x))
    return torch.stack(rewards).mean(0)


# ---------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------
def _save_checkpoint(path: Path, round_idx: int, modules: dict, optims: dict, gen: torch.Generator,
                     history: list, run: RunConfig) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"round": round_idx, "config": run.to_dict(), "gen": gen.get_state(),
                "modules": {k: m.state_dict() for k, m in modules.items()},
                "optims": {k: o.state_dict() for k, o in optims.items()},
                "history": json.dumps(history)}, tmp)
    tmp.replace(path)


def _resumable(config: dict) -> dict:
    """The part of a run config a resumed run must share (rounds and paths may change)."""
    t = {k: v for k, v in config["train"].items() if k not in ("rounds", "out", "run_dir")}
    return {"codec": config["codec"], "train": t}


def train(run: RunConfig, *, views: ViewSource, resume: bool = False, command: str = "",
          progress: bool = True) -> dict:
    """Train one codec as ``run`` says on the views ``views`` renders; write ``run.train.out`` +
    manifest; return the manifest."""
    torch.set_num_threads(1)  # the machine is shared; per-image figures are single-thread
    tc, cc = run.train, run.codec
    run_dir = Path(tc.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(run.to_dict(), indent=2) + "\n")

    gen = torch.Generator().manual_seed(tc.seed)
    torch.manual_seed(tc.seed)  # only module init draws from the global generator, seeded here
    enc = Encoder(cc)
    decs = nn.ModuleList([Decoder(cc) for _ in cc.receivers])
    modules: dict[str, nn.Module] = {"encoder": enc, "decoders": decs}
    optims: dict[str, torch.optim.Optimizer] = {"decoders": torch.optim.Adam(decs.parameters(), lr=tc.decoder_lr)}
    if tc.algo == "ppo":
        value = ValueNet(cc)
        modules["value"] = value
        optims["encoder"] = torch.optim.Adam(enc.parameters(), lr=tc.encoder_lr)
        optims["value"] = torch.optim.Adam(value.parameters(), lr=tc.value_lr)
    else:
        optims["encoder"] = torch.optim.Adam(enc.parameters(), lr=tc.encoder_lr)

    init_note = "random init"
    if tc.init_from:
        from .semantic import load_codec

        start = load_codec(tc.init_from)
        if start.config != cc:
            raise ValueError(f"init_from {tc.init_from} has a different codec config; use a codec of the same shape")
        enc.load_state_dict(start.encoder.state_dict())
        for d, d0 in zip(decs, start.decoders):
            d.load_state_dict(d0.state_dict())
        init_note = f"initialised from {tc.init_from} (sha256 {start.manifest['sha256'][:16]})"
    start_round, history = 0, []
    ckpt_path = run_dir / "checkpoint.pt"
    if resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if _resumable(ck["config"]) != _resumable(run.to_dict()):
            raise ValueError(f"{ckpt_path} was made with a different config; start a new run_dir "
                             "or drop --resume")
        for k, m in modules.items():
            m.load_state_dict(ck["modules"][k])
        for k, o in optims.items():
            o.load_state_dict(ck["optims"][k])
        gen.set_state(ck["gen"])
        start_round, history = int(ck["round"]), json.loads(ck["history"])
    pool = ImagePool(tc, cc, views)
    pool.rebuild(start_round)
    eval_images = render_eval_images(cc, tc.eval_images, views=views, scenario_names=tc.scenario_names)

    def evaluate(step: int) -> dict:
        codec = SemanticCodec(cc, enc, list(decs))
        rows = evaluate_semantic(codec, eval_images, snrs_db=tc.eval_snrs_db, seed=EVAL_SEED)
        enc.train(), [d.train() for d in decs]
        entry = {"round": step, "psnr_db": {f"{r['receiver']}@{r['snr_db']:g}": round(r["psnr_db"], 3) for r in rows},
                 "std": float(enc.log_std.detach().exp())}
        history.append(entry)
        with open(run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        return entry

    t0 = time.time()
    bar = tqdm(range(start_round, tc.rounds), initial=start_round, total=tc.rounds, disable=not progress,
               desc=f"codec {tc.algo}", dynamic_ncols=True)
    stats: dict = {}
    for rnd in bar:
        pool.refresh(rnd)
        if tc.algo == "ppo":
            # 1. decoders: local supervised updates on detached policy samples
            for _ in range(tc.local_updates):
                x = pool.batch(tc.batch_size, gen)
                with torch.no_grad():
                    dist = enc.distribution(x)
                    tx = normalize_power_torch(dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=gen))
                loss = sum(nn.functional.mse_loss(d(_channel(tx, r, gen)), x) for r, d in zip(cc.receivers, decs))
                optims["decoders"].zero_grad()
                loss.backward()
                optims["decoders"].step()
            stats["dec_mse"] = loss.item() / len(decs)
            # 2. encoder: PPO on a one-step bandit, reward measured at the receivers
            # S samples of each of B images, sample-major: row s*B + i is image i. The nets run
            # on the B images once and are repeated, since every sample of an image shares them.
            s_rep = tc.samples_per_image
            x = pool.batch(tc.batch_size, gen)
            x_rep = x.repeat(s_rep, 1, 1, 1)
            with torch.no_grad():
                dist = enc.distribution(x)
                mean, std = dist.mean.repeat(s_rep, 1), dist.stddev.repeat(s_rep, 1)
                action = mean + std * _exploration_noise(mean.shape, tc.antithetic, gen)
                old_logprob = torch.distributions.Normal(mean, std).log_prob(action).sum(-1)
                reward = _rollout_reward(normalize_power_torch(action), x_rep, cc, decs, tc.antithetic, gen)
                adv = reward - modules["value"](x).repeat(s_rep)
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            for _ in range(tc.ppo_epochs):
                dist = enc.distribution(x)
                dist = torch.distributions.Normal(dist.mean.repeat(s_rep, 1), dist.stddev.repeat(s_rep, 1))
                loss, st = ppo_loss(dist.log_prob(action).sum(-1), old_logprob, adv, modules["value"](x).repeat(s_rep),
                                    reward, dist.entropy().mean(-1), clip_coef=tc.clip_coef, vf_coef=tc.vf_coef,
                                    ent_coef=tc.ent_coef)
                if tc.target_kl and st["approx_kl"] > tc.target_kl:
                    break  # the policy left the trust region: stop before stepping further
                optims["encoder"].zero_grad(), optims["value"].zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(enc.parameters(), tc.max_grad_norm)
                optims["encoder"].step(), optims["value"].step()
            stats.update(reward_db=reward.mean().item(), kl=st["approx_kl"], clip=st["clipfrac"])
        else:
            # end to end through the differentiable channel
            x = pool.batch(tc.batch_size, gen)
            tx = enc(x)
            loss = sum(nn.functional.mse_loss(d(_channel(tx, r, gen)), x) for r, d in zip(cc.receivers, decs))
            optims["encoder"].zero_grad(), optims["decoders"].zero_grad()
            loss.backward()
            optims["encoder"].step(), optims["decoders"].step()
            stats["mse"] = loss.item() / len(decs)
        done = rnd + 1
        if done % tc.eval_every == 0 or done == tc.rounds:
            e = evaluate(done)
            stats["eval@10dB"] = round(float(np.mean([v for k, v in e["psnr_db"].items() if k.endswith("@10")])), 2)
        bar.set_postfix({k: (round(v, 4) if isinstance(v, float) else v) for k, v in stats.items()})
        if done % tc.ckpt_every == 0 or done == tc.rounds:
            _save_checkpoint(ckpt_path, done, modules, optims, gen, history, run)
    bar.close()

    if tc.algo == "ppo" and tc.finetune_updates:
        # 3. decoders fit the deterministic mean the leader sends at inference
        for _ in tqdm(range(tc.finetune_updates), desc="decoder finetune", disable=not progress):
            x = pool.batch(tc.batch_size, gen)
            with torch.no_grad():
                tx = enc(x)
            loss = sum(nn.functional.mse_loss(d(_channel(tx, r, gen)), x) for r, d in zip(cc.receivers, decs))
            optims["decoders"].zero_grad()
            loss.backward()
            optims["decoders"].step()
    train_s = time.time() - t0

    if tc.storage_dtype != "float32":
        # evaluate the weights as they will be stored, so the manifest's floor is honest
        dt = {"float16": torch.float16, "bfloat16": torch.bfloat16}[tc.storage_dtype]
        with torch.no_grad():
            for m in (enc, *decs):
                for prm in m.parameters():
                    prm.copy_(prm.to(dt).float())
    codec = SemanticCodec(cc, enc, list(decs))
    rows = evaluate_semantic(codec, eval_images, snrs_db=tc.eval_snrs_db, seed=EVAL_SEED)
    metrics = {
        "eval": rows,
        "quality_floor_psnr_db": {f"{r['receiver']}@{r['snr_db']:g}": round(r["psnr_db"] - tc.floor_margin_db, 2)
                                  for r in rows},
        "train_wall_s": round(train_s, 1),
        "final_policy_std": float(enc.log_std.detach().exp()),
    }
    extra = {
        "seed": tc.seed,
        "command": command or f"codec-train --config <run config> (algo={tc.algo})",
        "data_recipe": (f"{getattr(views, '__module__', '?')}.{getattr(views, '__qualname__', repr(views))}("
                        f"width_px={cc.image_width_px}, height_px={cc.image_height_px}, "
                        f"scenario_names={list(tc.scenario_names)}), ring buffer of {tc.pool_size} views, "
                        f"{tc.pool_refresh} fresh per round, chunk r seeded np.random.default_rng([seed, 1, r]), "
                        f"initial fill default_rng([seed, 0]); nothing downloaded; {init_note}"),
        "eval_recipe": (f"{tc.eval_images} views from render_eval_images (seed {EVAL_SEED}), symbols quantised to "
                        f"{cc.bits_per_value} bits, channel seed {EVAL_SEED}, deterministic encoder mean"),
        "n_parameters": codec.n_parameters,
        "payload_bytes": cc.payload_bytes,
        "channel_uses": cc.channel_uses,
        "history": history,
    }
    kind = f"codec_{tc.algo}"
    return save_weights(tc.out, kind=kind, config=run.to_dict(), state_dicts=codec.state_dicts(),
                        metrics=metrics, extra_manifest=extra, storage_dtype=tc.storage_dtype)


def main(argv: list[str] | None = None, *, views: ViewSource) -> int:
    p = argparse.ArgumentParser(prog="codec-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="run config JSON (comms/configs/codec_ppo.json, codec_mse.json)")
    p.add_argument("--resume", action="store_true", help="continue from <run_dir>/checkpoint.pt")
    p.add_argument("--rounds", type=int, help="override train.rounds (smoke runs)")
    p.add_argument("--out", help="override train.out")
    p.add_argument("--run-dir", help="override train.run_dir")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        run = load_run_config(args.config)
        over = {k: v for k, v in (("rounds", args.rounds), ("out", args.out), ("run_dir", args.run_dir)) if v is not None}
        if over:
            run = dataclasses.replace(run, train=dataclasses.replace(run.train, **over))
    except ValueError as e:
        print(f"codec-train: {e}", file=sys.stderr)
        return 2
    # the manifest's command rebuilds the file from the repository alone: --resume continues
    # the same seeded schedule, so the command recorded is the from-scratch one
    command = "codec-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
                                        if a != "--resume")
    man = train(run, views=views, resume=args.resume, command=command, progress=not args.no_progress)
    print(json.dumps({"out": run.train.out, "sha256": man["sha256"], "size_bytes": man["size_bytes"],
                      "quality_floor_psnr_db": man["metrics"]["quality_floor_psnr_db"]}, indent=2))
    return 0
