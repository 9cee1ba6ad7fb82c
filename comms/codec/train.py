"""Training of the semantic broadcast codec: PPO (the paper's method) and end-to-end MSE.

Read top to bottom, CleanRL-style: the data, then one training loop per algorithm, then
``main``. The run's config is :mod:`comms.codec.train_config`; the small pure pieces (the PPO
loss, the reward, the value baseline) are :mod:`comms.codec.ppo`.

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
``experiments.codec_views.render_views``; comms imports no simulator) into a ring buffer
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
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..channel import normalize_power_torch
from .evaluate import EVAL_SEED, ViewSource, evaluate_semantic, render_eval_images
from .ppo import ValueNet, _exploration_noise, _link, _rollout_reward, ppo_loss
from .semantic import CodecConfig, SemanticCodec, build_decoder, build_encoder, grow_state_dicts
from .train_config import RunConfig, TrainConfig, load_run_config
from .weights import save_weights

__all__ = ["ImagePool", "train", "main"]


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
    enc = build_encoder(cc)
    decs = nn.ModuleList([build_decoder(cc) for _ in cc.receivers])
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
        if start.config.arch == "plain" and cc.arch == "adaptive":
            # grown: the adaptive codec starts computing exactly what the plain one does
            grow_state_dicts(start, cc, enc, decs)
            how = "grown (comms.codec.semantic.grow_state_dicts) from"
        elif start.config != cc:
            raise ValueError(f"init_from {tc.init_from} has a different codec config; use a codec of the same shape")
        else:
            enc.load_state_dict(start.encoder.state_dict())
            for d, d0 in zip(decs, start.decoders):
                d.load_state_dict(d0.state_dict())
            how = "initialised from"
        init_note = f"{how} {tc.init_from} (sha256 {start.manifest['sha256'][:16]})"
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
    scheds = {}
    if tc.lr_decay == "cosine":
        # every learning rate decays to 10 % over the rounds (a pure function of the round, so
        # --resume continues it exactly)
        def factor(rnd: int) -> float:
            return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(rnd, tc.rounds) / tc.rounds))

        base_lr = {k: [g["lr"] for g in o.param_groups] for k, o in optims.items()}

        def set_lr(rnd: int) -> None:
            for k, o in optims.items():
                for g, lr0 in zip(o.param_groups, base_lr[k]):
                    g["lr"] = lr0 * factor(rnd)
        scheds["set"] = set_lr

    def recon_loss(out: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.mse_loss(out, x)

    def link(tx: torch.Tensor, recv, ste: bool = False):
        return _link(tx, recv, gen, cc, tc.link, tc.fragment_loss_max, ste=ste)

    pool = ImagePool(tc, cc, views)
    pool.rebuild(start_round)
    eval_images = render_eval_images(cc, tc.eval_images, views=views, scenario_names=tc.scenario_names)

    def evaluate(step: int) -> dict:
        codec = SemanticCodec(cc, enc, list(decs))
        rows = evaluate_semantic(codec, eval_images, snrs_db=tc.eval_snrs_db, seed=EVAL_SEED, link=tc.link)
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
        if scheds:
            scheds["set"](rnd)
        if tc.algo == "ppo":
            # 1. decoders: local supervised updates on detached policy samples
            for _ in range(tc.local_updates):
                x = pool.batch(tc.batch_size, gen)
                with torch.no_grad():
                    dist = enc.distribution(x)
                    tx = normalize_power_torch(dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=gen))
                loss = sum(recon_loss(d(*link(tx, r)), x) for r, d in zip(cc.receivers, decs))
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
                reward = _rollout_reward(normalize_power_torch(action), x_rep, cc, decs, tc.antithetic, gen,
                                         tc.link, tc.fragment_loss_max)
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
            # end to end through the differentiable channel (radio link: straight-through quantisers)
            x = pool.batch(tc.batch_size, gen)
            tx = enc(x)
            loss = sum(recon_loss(d(*link(tx, r, ste=True)), x) for r, d in zip(cc.receivers, decs))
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
            loss = sum(recon_loss(d(*link(tx, r)), x) for r, d in zip(cc.receivers, decs))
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
    rows = evaluate_semantic(codec, eval_images, snrs_db=tc.eval_snrs_db, seed=EVAL_SEED, link=tc.link)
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
                        f"{cc.bits_per_value} bits" + (", requantised after the channel as the shim does, no "
                                                       "fragment loss" if tc.link == "radio" else "") +
                        f", channel seed {EVAL_SEED}, deterministic encoder mean"),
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
