"""Link models against their configured statistics, config loading, and the link budget."""

import math

import numpy as np
import pytest

from comms.radio.linkmodel import (BandwidthConfig, LatencyConfig, LatencyModel, LossConfig,
                             LossModel, SnrConfig, TxQueue, config_from_mapping,
                             path_loss_snr_db)
from comms.radio.client import RadioConfig, RadioProtocol, UavState, link_budget, state_rate_for
from comms.radio.shim_config import ShimConfig, load_config


def _draws(config, n=60000, seed=0):
    m = LossModel(config, np.random.default_rng(seed))
    return np.array([m.lost() for _ in range(n)])


def _bursts(lost):
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0]))
    return edges[1::2] - edges[::2]


def test_bernoulli_loss_rate_and_no_memory():
    lost = _draws(LossConfig(kind="bernoulli", loss_rate=0.2))
    assert lost.mean() == pytest.approx(0.2, abs=0.01)
    assert _bursts(lost).mean() == pytest.approx(1 / 0.8, rel=0.05)  # geometric bursts


def test_gilbert_elliott_rate_and_burst_length():
    lost = _draws(LossConfig(kind="gilbert_elliott", loss_rate=0.1, mean_burst_len=5.0))
    assert lost.mean() == pytest.approx(0.1, abs=0.015)
    assert _bursts(lost).mean() == pytest.approx(5.0, rel=0.1)


def test_loss_is_reproducible_from_the_seed():
    cfg = LossConfig(kind="bernoulli", loss_rate=0.3)
    assert np.array_equal(_draws(cfg, 2000, seed=4), _draws(cfg, 2000, seed=4))
    assert not np.array_equal(_draws(cfg, 2000, seed=4), _draws(cfg, 2000, seed=5))
    assert not _draws(LossConfig(kind="none", loss_rate=0.0), 1000).any()


def test_latency_and_jitter_keep_fifo_order():
    m = LatencyModel(LatencyConfig(latency_s=0.05, jitter_s=0.02), np.random.default_rng(1))
    sent = np.arange(2000) * 0.001
    got = np.array([m.delivery_s(t) for t in sent])
    delay = got - sent
    assert delay.min() >= 0.05 and np.all(np.diff(got) >= 0)
    free = LatencyModel(LatencyConfig(latency_s=0.05, jitter_s=0.02, preserve_order=False),
                        np.random.default_rng(1))
    d = np.array([free.delivery_s(0.0) for _ in range(5000)])
    assert d.min() >= 0.05 and d.max() < 0.07 and d.mean() == pytest.approx(0.06, abs=0.001)


def test_tx_queue_serialises_at_the_rate_and_tail_drops():
    q = TxQueue(BandwidthConfig(rate_bps=8000.0, queue_limit_bytes=1000))
    departures = [q.admit(0.0, 100) for _ in range(12)]
    kept = [d for d in departures if d is not None]
    assert len(kept) == 10 and q.dropped_packets == 2  # 1000 B fit, then the buffer is full
    assert kept == pytest.approx([0.1 * (i + 1) for i in range(10)])
    assert q.admit(0.55, 100) == pytest.approx(1.1)  # room again once 0.5 s have drained
    assert TxQueue(BandwidthConfig(rate_bps=0)).admit(3.0, 10**6) == 3.0


def test_snr_models():
    fixed = SnrConfig(snr_db=7.0)
    assert fixed.link_snr_db(receiver_sysid=3, distance_m=None) == (7.0, True)
    per = SnrConfig(kind="per_receiver", snr_db=1.0, per_receiver_db={"2": 12.5})
    assert per.link_snr_db(receiver_sysid=2, distance_m=None) == (12.5, True)
    assert per.link_snr_db(receiver_sysid=3, distance_m=None) == (1.0, False)
    pl = SnrConfig(kind="path_loss", ref_snr_db=30.0, ref_distance_m=1.0, path_loss_exponent=2.0)
    assert pl.link_snr_db(receiver_sysid=2, distance_m=10.0) == (pytest.approx(10.0), True)
    assert pl.link_snr_db(receiver_sysid=2, distance_m=None) == (10.0, False)
    assert path_loss_snr_db(20.0, ref_snr_db=30, ref_distance_m=1, exponent=2,
                            min_distance_m=0.1) == pytest.approx(30 - 20 * math.log10(20))
    assert path_loss_snr_db(0.0, ref_snr_db=30, ref_distance_m=1, exponent=2,
                            min_distance_m=0.1) == pytest.approx(50.0)


def test_config_errors_say_what_to_do():
    with pytest.raises(ValueError, match=r"unknown keys \['los'\]; allowed keys are .*'loss'"):
        load_config(None, {"los.loss_rate": 0.1})
    with pytest.raises(ValueError, match="choose one of"):
        load_config(None, {"channel.kind": "rician"})
    with pytest.raises(ValueError, match="impossible"):
        LossConfig(kind="gilbert_elliott", loss_rate=0.9, mean_burst_len=1.0)
    with pytest.raises(ValueError, match="must be a table"):
        config_from_mapping(ShimConfig, {"snr": 5})
    cfg = load_config(None, {"snr.kind": "per_receiver", "snr.per_receiver_db": {"2": 3},
                             "bandwidth.rate_bps": 19200, "seed": 9})
    assert cfg.snr.per_receiver_db == {2: 3.0} and cfg.bandwidth.rate_bps == 19200.0


def test_config_file_toml_and_json(tmp_path):
    (tmp_path / "a.toml").write_text('seed = 3\n[loss]\nkind = "bernoulli"\nloss_rate = 0.05\n')
    (tmp_path / "a.json").write_text('{"latency": {"latency_s": 0.2}}')
    assert load_config(tmp_path / "a.toml").loss.loss_rate == 0.05
    assert load_config(tmp_path / "a.json", {"latency.jitter_s": 0}).latency.latency_s == 0.2


def test_default_link_budget_fits_the_telemetry_radio():
    b = link_budget()
    assert b.n_uavs == 8 and b.image_rate_hz == 2.0
    assert b.fits and b.total_bytes_per_s <= 57600 / 8
    # the figure is built from real frames: one state frame is a 28-byte LOCAL_POSITION_NED
    assert b.state_frame_bytes == 12 + 28
    assert b.total_bytes_per_s == pytest.approx(
        b.payload_bytes_per_s + b.state_bytes_per_s + b.heartbeat_bytes_per_s)
    assert not link_budget(n_uavs=16).fits  # a bigger swarm must lower its state rate
    assert link_budget(n_uavs=16, config=RadioConfig(state_rate_hz=5.0)).fits


def test_state_rate_for_keeps_every_swarm_size_inside_the_radio():
    from comms.radio.client import MAX_UTILISATION, STATE_RATES_HZ
    rates = {n: state_rate_for(n) for n in range(2, 17)}
    # 10 Hz states for 8 UAVs need 84 % of the air: it queues (0.3-0.4 s in SITL flights)
    assert rates[4] == 10.0 and rates[8] == 5.0 and rates[16] == 3.0
    for n, r in rates.items():
        assert link_budget(n_uavs=n, config=RadioConfig(state_rate_hz=r)).utilisation <= MAX_UTILISATION
        faster = [x for x in STATE_RATES_HZ if x > r]
        if faster:  # the next rate up would not have fitted
            assert link_budget(n_uavs=n, config=RadioConfig(state_rate_hz=min(faster))).utilisation > MAX_UTILISATION
    assert state_rate_for(64) == 2.0  # nothing fits: the lowest rate
    assert state_rate_for(8, image_rate_hz=6.0) < 10.0  # more images leave less room for states
    with pytest.raises(ValueError):
        state_rate_for(0)


def test_state_timer_restarts_when_the_clock_goes_back():
    # the agents' radio runs on the autopilot's boot clock, which restarts at 0 if it reboots
    proto = RadioProtocol(4, RadioConfig(state_rate_hz=10.0, heartbeat_rate_hz=0.0))
    st = UavState(0.0, (0, 0, 0), (0, 0, 0))
    before = sum(len(proto.due_frames(100.0 + 0.1 * k, st)) for k in range(10))
    after = sum(len(proto.due_frames(0.5 + 0.1 * k, st)) for k in range(10))
    assert before == 10 and after == 10


def test_budget_defaults_match_the_codec():
    import torch

    torch.set_num_threads(1)
    from comms.codec.semantic import CodecConfig

    c = CodecConfig()
    b = link_budget()
    assert (b.symbol_count, b.bits_per_symbol) == (c.n_real, c.bits_per_value)


def test_state_timer_keeps_its_rate_under_a_jittery_loop():
    proto = RadioProtocol(4, RadioConfig(state_rate_hz=10.0, heartbeat_rate_hz=1.0))
    rng = np.random.default_rng(0)
    sent = 0
    t = 0.0
    for _ in range(1000):  # a 10 Hz agent loop with +-20 ms jitter, 100 s
        t += 0.1 + rng.uniform(-0.02, 0.02)
        sent += len(proto.due_frames(t, UavState(t, (0, 0, 0), (0, 0, 0))))
    assert sent == pytest.approx(1000 + 100, rel=0.03)
