"""Radio profiles: published figures, their sources, the shim keys they set, the budget on each and
the launcher's automatic choice."""

import pytest

from comms.radio.client import RadioConfig, link_budget, state_rate_for
from comms.radio.linkmodel import BandwidthConfig, TxQueue
from comms.radio.profiles import (ESPNOW, PROFILES, SIK, WIFI_MESH, choose_profile, get_profile, profile_budget,
                                  profile_state_rate, shim_overrides)
from comms.radio.shim_config import load_config


def test_each_profile_names_its_source_and_loads_into_the_shim():
    for p in PROFILES.values():
        doc = type(p).__doc__
        assert "Source" in doc and p.source
        cfg = load_config(None, shim_overrides(p))
        assert cfg.bandwidth.rate_bps == pytest.approx(p.usable_bps, rel=1e-6)
        assert cfg.space.range_m == p.range_m
    assert SIK.air_rate_bps == 64_000 and SIK.usable_bps == pytest.approx(0.9 * 64_000) and SIK.max_frame_bytes == 252
    assert ESPNOW.air_rate_bps == 1_000_000 and ESPNOW.max_frame_bytes == 250
    assert "214 kbit/s measured" in type(ESPNOW).__doc__ and "estimate" in type(WIFI_MESH).__doc__
    with pytest.raises(ValueError, match="espnow"):
        get_profile("lora")


def test_sik_is_the_historic_default_radio():
    sik = load_config(None, shim_overrides(SIK))
    default = load_config(None, {})
    assert (sik.bandwidth, sik.latency, sik.loss, sik.space) == (default.bandwidth, default.latency, default.loss,
                                                                 default.space)
    for n in (4, 8, 16):
        rate = state_rate_for(n)
        assert profile_state_rate(SIK, n)[0] == rate
        assert profile_budget(SIK, n, state_rate_hz=rate).total_bytes_per_s == \
            link_budget(n_uavs=n, config=RadioConfig(state_rate_hz=rate)).total_bytes_per_s


def test_espnow_full_frames_cross_at_the_measured_rate_and_long_frames_split():
    cfg = load_config(None, shim_overrides(ESPNOW)).bandwidth
    assert cfg.air_bytes(250) == 293 and cfg.air_bytes(266) == 266 + 2 * 43 and cfg.air_bytes(40) == 83
    q = TxQueue(BandwidthConfig(rate_bps=cfg.rate_bps, frame_overhead_bytes=43, max_frame_bytes=250,
                                queue_limit_bytes=1 << 20))
    end = [q.admit(0.0, 250) for _ in range(100)][-1]
    assert 100 * 250 * 8 / end == pytest.approx(214_000, rel=1e-3)


def test_the_smallest_profile_that_carries_the_swarm_is_chosen_and_said():
    for n in (4, 8, 16):
        p, why = choose_profile(n)
        assert p is SIK and "sik" in why and "within 70 %" in why
    p, why = choose_profile(64)
    assert p is ESPNOW and "sik would need 127 % at 2 Hz" in why  # the figure
    assert profile_budget(ESPNOW, 64, state_rate_hz=profile_state_rate(ESPNOW, 64)[0]).utilisation <= 0.7
    assert choose_profile(128)[0] is WIFI_MESH


def test_launch_config_takes_a_known_profile_only():
    from autonomy.flight.launcher import LaunchConfig

    assert LaunchConfig(radio_profile="espnow").radio_profile == "espnow"
    assert LaunchConfig().radio_profile == ""
    with pytest.raises(ValueError, match="not known"):
        LaunchConfig(radio_profile="lora")
