"""Codec training: the PPO loss against a plain-loop oracle, the rollout pieces, configs,
smoke runs of both trainers through the CLI, and exact resume."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from comms.codec.semantic import CodecConfig, Decoder, load_codec
from comms.codec.ppo import _exploration_noise, _rollout_reward, ppo_loss, psnr_reward_db
from comms.codec.train_config import RunConfig, TrainConfig, load_run_config
from experiments.codec_views import train_main as main


def _oracle(new_lp, old_lp, adv, v, ret, ent, clip, vf, ec):
    pg = vl = 0.0
    for i in range(len(new_lp)):
        ratio = math.exp(new_lp[i] - old_lp[i])
        clipped = min(max(ratio, 1 - clip), 1 + clip)
        pg += max(-adv[i] * ratio, -adv[i] * clipped)
        vl += 0.5 * (v[i] - ret[i]) ** 2
    n = len(new_lp)
    return pg / n - ec * sum(ent) / n + vf * vl / n


def test_ppo_loss_matches_plain_loop_oracle():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        t = [torch.randn(17, generator=g, dtype=torch.float64) for _ in range(6)]
        t[0] = t[1] + 0.5 * t[0]  # ratios spread both sides of the clip range
        loss, stats = ppo_loss(*t, clip_coef=0.2, vf_coef=0.5, ent_coef=0.01)
        want = _oracle(*[x.tolist() for x in t], 0.2, 0.5, 0.01)
        assert loss.item() == pytest.approx(want, rel=1e-10)
        assert 0 <= stats["clipfrac"] <= 1


def test_ppo_loss_stops_gradient_outside_the_clip_region():
    old = torch.zeros(2, dtype=torch.float64)
    new = torch.tensor([math.log(1.5), math.log(0.5)], dtype=torch.float64, requires_grad=True)
    adv = torch.tensor([1.0, -1.0], dtype=torch.float64)  # both already pushed past the clip
    z = torch.zeros(2, dtype=torch.float64)
    loss, _ = ppo_loss(new, old, adv, z, z, z, clip_coef=0.2, vf_coef=0.0, ent_coef=0.0)
    loss.backward()
    assert torch.all(new.grad == 0)
    new2 = torch.zeros(2, dtype=torch.float64, requires_grad=True)  # inside: gradient -A/N
    ppo_loss(new2, old, adv, z, z, z, clip_coef=0.2, vf_coef=0.0, ent_coef=0.0)[0].backward()
    assert torch.allclose(new2.grad, -adv / 2)


def test_psnr_reward():
    x = torch.full((2, 3, 8, 8), 0.5)
    y = x + torch.tensor([0.1, 0.01]).view(2, 1, 1, 1)
    assert torch.allclose(psnr_reward_db(y, x), torch.tensor([20.0, 40.0]), atol=1e-3)


def test_antithetic_pairs_mirror_and_share_the_channel():
    g = torch.Generator().manual_seed(1)
    e = _exploration_noise(torch.Size([8, 6]), True, g)
    assert torch.equal(e[:4], -e[4:])
    cc = CodecConfig()
    decs = [Decoder(cc) for _ in cc.receivers]
    x = torch.rand(3, 3, 64, 64, generator=g)
    tx = torch.randn(3, cc.n_real, generator=g)
    # identical actions in both halves + the same channel draw -> identical rewards
    r = _rollout_reward(torch.cat([tx, tx]), torch.cat([x, x]), cc, decs, True, g)
    assert torch.allclose(r[:3], r[3:])
    r2 = _rollout_reward(torch.cat([tx, tx]), torch.cat([x, x]), cc, decs, False, g)
    assert not torch.allclose(r2[:3], r2[3:])


def test_shipped_configs_parse_and_the_ppo_default_is_the_shipped_run():
    assert load_run_config("comms/configs/codec_ppo.json") == RunConfig()
    for name in ("codec_mse", "codec_ppo_r12", "codec_mse_r12", "codec_ppo_scratch"):
        run = load_run_config(f"comms/configs/{name}.json")
        assert run.train.out == f"models/{name}.pt"
    with pytest.raises(ValueError, match="unknown keys .*'lr'"):
        load_run_config({"train": {"lr": 1.0}})
    with pytest.raises(ValueError, match="algo must be"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="even samples_per_image"):
        TrainConfig(samples_per_image=3)


def _tiny(tmp_path, algo, rounds=2, **over):
    train = {"algo": algo, "rounds": rounds, "batch_size": 4, "pool_size": 16, "pool_refresh": 4,
             "eval_images": 2, "eval_snrs_db": [0.0, 10.0], "eval_every": 1, "ckpt_every": 1,
             "finetune_updates": 1, "samples_per_image": 2, "local_updates": 1, "ppo_epochs": 2, "init_from": "",
             "run_dir": str(tmp_path / f"run_{algo}"), "out": str(tmp_path / f"codec_{algo}.pt"), **over}
    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / f"{algo}.json"
    p.write_text(json.dumps({"codec": {"conv_channels": [8, 8, 8]}, "train": train}))
    return p


@pytest.mark.parametrize("algo", ["ppo", "mse"])
def test_cli_smoke_writes_a_loadable_codec(tmp_path, algo):
    cfg = _tiny(tmp_path, algo)
    assert main(["--config", str(cfg), "--no-progress"]) == 0
    codec = load_codec(tmp_path / f"codec_{algo}.pt", kind=f"codec_{algo}")
    m = codec.manifest
    assert m["command"].startswith("codec-train --config") and m["seed"] == 1
    assert set(m["metrics"]["quality_floor_psnr_db"]) == {"awgn@0", "awgn@10", "rayleigh@0", "rayleigh@10"}
    assert (tmp_path / f"run_{algo}" / "config.json").exists()
    assert len((tmp_path / f"run_{algo}" / "metrics.jsonl").read_text().splitlines()) == 2


def test_cli_reports_bad_config(tmp_path, capsys):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"train": {"rouns": 3}}))
    assert main(["--config", str(p)]) == 2
    assert "unknown keys" in capsys.readouterr().err


def test_resume_continues_exactly(tmp_path):
    straight = _tiny(tmp_path / "a", "ppo", rounds=3, finetune_updates=0)
    main(["--config", str(straight), "--no-progress"])
    split = _tiny(tmp_path / "b", "ppo", rounds=3, finetune_updates=0)
    main(["--config", str(split), "--no-progress", "--rounds", "1"])
    main(["--config", str(split), "--no-progress", "--resume"])
    a = load_codec(tmp_path / "a" / "codec_ppo.pt").state_dicts()
    b = load_codec(tmp_path / "b" / "codec_ppo.pt").state_dicts()
    for net in a:
        for k in a[net]:
            assert torch.equal(a[net][k], b[net][k]), (net, k)


def test_init_from_starts_from_a_codec_of_the_same_shape(tmp_path):
    mse = _tiny(tmp_path / "m", "mse", rounds=1)
    main(["--config", str(mse), "--no-progress"])
    src = tmp_path / "m" / "codec_mse.pt"
    ppo = _tiny(tmp_path / "p", "ppo", rounds=1, init_from=str(src))
    main(["--config", str(ppo), "--no-progress"])
    man = load_codec(tmp_path / "p" / "codec_ppo.pt").manifest
    assert "initialised from" in man["data_recipe"]
    other = json.loads(ppo.read_text())
    other["codec"]["conv_channels"] = [8, 8, 16]
    ppo.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="different codec config"):
        main(["--config", str(ppo), "--no-progress"])
