"""MAPPO: GAE and the PPO losses against plain-loop oracles, value normalisation, the CLI
with a tiny budget (all three stages, resume, corrupt checkpoint), the policy loader."""

import json
import math

import numpy as np
import pytest
import torch

from autonomy.policy.mappo import main
from autonomy.policy.mappo_checkpoint import CheckpointError
from autonomy.policy.ppo import ValueNorm, gae, policy_loss, value_loss
from autonomy.policy.observation import ObservationError
from autonomy.policy.model import FormationPolicy, SwarmSizeError
from comms.codec.weights import WeightsError


def _gae_oracle(r, v, d, nv, gamma, lam):
    t_len, e = len(r), len(r[0])
    adv = [[0.0] * e for _ in range(t_len)]
    for j in range(e):
        acc = 0.0
        for t in reversed(range(t_len)):
            nxt = nv[j] if t == t_len - 1 else v[t + 1][j]
            nonterm = 1.0 - d[t][j]
            delta = r[t][j] + gamma * nxt * nonterm - v[t][j]
            acc = delta + gamma * lam * nonterm * acc
            adv[t][j] = acc
    return adv


def test_gae_matches_plain_loop():
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(9, 4, generator=g), torch.randn(9, 4, generator=g)
    d = (torch.rand(9, 4, generator=g) < 0.25).float()
    nv = torch.randn(4, generator=g)
    adv, ret = gae(r, v, d, nv, 0.9, 0.95)
    ref = torch.tensor(_gae_oracle(r.tolist(), v.tolist(), d.tolist(), nv.tolist(), 0.9, 0.95))
    torch.testing.assert_close(adv, ref)
    torch.testing.assert_close(ret, ref + v)


def test_gae_lambda_one_is_discounted_return_minus_value():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.2], [0.1]])
    adv, _ = gae(r, v, torch.zeros(3, 1), torch.tensor([4.0]), 0.5, 1.0)
    assert adv[0, 0].item() == pytest.approx(1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4 - 0.5)


def test_policy_loss_matches_plain_loop():
    g = torch.Generator().manual_seed(1)
    new, old, adv = torch.randn(50, generator=g) * 0.3, torch.randn(50, generator=g) * 0.3, torch.randn(50, generator=g)
    ref = 0.0
    for n_, o_, a_ in zip(new.tolist(), old.tolist(), adv.tolist()):
        ratio = math.exp(n_ - o_)
        ref += -min(ratio * a_, min(max(ratio, 0.8), 1.2) * a_)
    assert policy_loss(new, old, adv, 0.2).item() == pytest.approx(ref / 50, rel=1e-5)


def test_value_loss_matches_plain_loop():
    g = torch.Generator().manual_seed(2)
    new, old, tgt = torch.randn(40, generator=g) * 5, torch.randn(40, generator=g) * 5, torch.randn(40, generator=g) * 20

    def huber(x, d):
        return 0.5 * x * x if abs(x) <= d else d * (abs(x) - 0.5 * d)
    ref = 0.0
    for n_, o_, t_ in zip(new.tolist(), old.tolist(), tgt.tolist()):
        c = o_ + min(max(n_ - o_, -0.2), 0.2)
        ref += max(huber(n_ - t_, 10.0), huber(c - t_, 10.0))
    assert value_loss(new, old, tgt, 0.2, 10.0).item() == pytest.approx(ref / 40, rel=1e-5)


def test_value_norm_tracks_mean_and_std():
    vn = ValueNorm(beta=0.9)
    g = torch.Generator().manual_seed(3)
    for _ in range(200):
        vn.update(torch.randn(1000, generator=g) * 3 + 7)
    m, s = vn.stats()
    assert m.item() == pytest.approx(7, abs=0.2) and s.item() == pytest.approx(3, abs=0.2)
    x = torch.tensor([1.0, 5.0])
    torch.testing.assert_close(vn.denormalize(vn.normalize(x)), x)


TINY = ["--iters-a", "2", "--iters-b", "2", "--iters-c", "2", "--num-envs", "4", "--num-steps", "8",
        "--eval-every", "2", "--eval-episodes", "2", "--checkpoint-every", "1", "--n-uavs-min", "4",
        "--n-uavs-max", "8", "--epochs", "1", "--minibatches", "2", "--final-eval-episodes", "2", "--no-progress"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("mappo")
    out = d / "p.pt"
    assert main(TINY + ["--run-dir", str(d / "run"), "--out", str(out), "--seed", "4"]) == 0
    return d, out


def test_cli_three_stages_write_checkpoints_and_weights(tiny_run):
    d, out = tiny_run
    for s in "abc":
        assert (d / "run" / f"stage_{s}.ckpt").exists()
    man = json.loads(out.with_name("p.manifest.json").read_text())
    assert man["kind"] == "formation_policy" and man["seed"] == 4 and set(man["stage_seconds"]) == set("abc")
    pol = FormationPolicy.load(out)
    obs = np.zeros((3, pol.cfg.layout.obs_dim), np.float32)
    obs[:, 5] = 5 / 16  # inside the tiny run's trained range 4..8
    a = pol.act(obs)
    f, av = pol.act_parts(obs)
    assert a.shape == (3, 2) and np.all(np.linalg.norm(a, axis=1) <= 2.0 + 1e-9)
    assert pol.cfg.action == "accel" and pol.part_units == "m/s^2"  # the trainer's default
    small = np.linalg.norm(f + av, axis=1) <= 2.0  # below the limit, act() is exactly the sum of the parts
    np.testing.assert_allclose(a[small], (f + av)[small], atol=1e-5)
    assert small.any()
    bad = obs.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ObservationError, match="NaN"):
        pol.act(bad)
    big = obs.copy()
    big[:, 5] = 20 / 16
    with pytest.raises(SwarmSizeError, match="outside the trained range"):
        pol.act(big)
    with pytest.raises(ObservationError, match="shape"):
        pol.act(obs[:, :10])


def test_stage_b_keeps_formation_part_and_a_keeps_avoidance_at_init(tiny_run):
    d, _ = tiny_run
    cka = torch.load(d / "run" / "stage_a_best.ckpt", weights_only=True)  # (b) starts from the kept (a)
    ckb = torch.load(d / "run" / "stage_b.ckpt", weights_only=True)
    for k, v in cka["actor"].items():
        if k.startswith("formation."):
            assert torch.equal(v, ckb["actor"][k]), k  # frozen in (b)
    assert any(not torch.equal(v, ckb["actor"][k]) for k, v in cka["actor"].items() if k.startswith("avoidance."))


def test_resume_continues_and_corrupt_checkpoint_is_refused(tiny_run, tmp_path):
    d, _ = tiny_run
    ck = d / "run" / "stage_c.ckpt"
    # resume a finished stage c with two more iterations
    assert main(TINY[:4] + ["--iters-c", "3"] + TINY[6:] + ["--stages", "c", "--resume", str(ck),
                                                            "--run-dir", str(tmp_path / "r")]) == 0
    assert torch.load(tmp_path / "r" / "stage_c.ckpt", weights_only=True)["iteration"] == 3
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(ck.read_bytes()[:200])
    assert main(TINY + ["--stages", "c", "--resume", str(bad), "--run-dir", str(tmp_path / "r2")]) == 2
    with pytest.raises(SystemExit):
        main(["--no-such-flag", "1"])


def test_corrupt_policy_file_is_refused(tiny_run, tmp_path):
    _, out = tiny_run
    p = tmp_path / "p.pt"
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    p.with_name("p.manifest.json").write_text(out.with_name("p.manifest.json").read_text())
    with pytest.raises(WeightsError, match="sha256"):
        FormationPolicy.load(p)


def test_checkpoint_errors_are_clear(tmp_path):
    from autonomy.policy.mappo_checkpoint import load_checkpoint
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(str(tmp_path / "none.ckpt"))
    (tmp_path / "x.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(str(tmp_path / "x.ckpt"))
