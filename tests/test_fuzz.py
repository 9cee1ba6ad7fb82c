"""Fuzzing each UDP server (sitl, comms-shim) with >= 100 k mutated datagrams from 64 source
ports while a genuine signed client flies through it (harness: tests/fuzzgen.py; the
>= 1 M-frame version is bench/fuzz.py). Asserted: the server neither crashed nor hung, the
genuine client's control and telemetry were never interrupted (in simulated time), and
nothing was acted on that the genuine client did not send whole."""

import pytest

from tests.fuzzgen import fuzz_shim, fuzz_sitl

N = 100_000


@pytest.mark.slow
def test_sitl_under_100k_mutated_datagrams_obeys_only_the_genuine_station(tmp_path):
    r = fuzz_sitl(N, tmp_path)
    assert r["exit_code"] == 0 and r["fuzz_datagrams"] >= N, r
    # nothing the station did not send whole was acted on: every frame the vehicle handled
    # is one of the station's (a forged, replayed or assembled frame would add to the count)
    assert r["vehicle_messages_in"] <= r["genuine_frames_sent"], r
    assert r["genuine_frames_sent"] - r["vehicle_messages_in"] <= 2, r  # none of the station's lost
    assert r["refused"].get("unsigned", 0) > 0.1 * N and r["refused"].get("bad_signature", 0) > 0.1 * N, r
    assert r["refused"].get("replayed", 0) > 0.05 * N, r
    assert r["handler_errors"] == 0, r
    # control: armed in GUIDED throughout, no failsafe, flew the commanded 0.2 m/s north
    assert r["always_armed"] and r["modes"] == [4] and r["final_mode"] == "GUIDED", r
    assert r["failsafe_brake"] == 0 and r["failsafe_land"] == 0, r
    assert r["moved_north_m"] == pytest.approx(0.2 * r["flown_s"], rel=0.15, abs=0.3), r
    # telemetry: every 100 ms of simulated time arrived (time_boot_ms is truncated to the ms)
    assert r["telemetry_max_gap_ms"] <= 101 and r["telemetry_received"] >= r["telemetry_expected"] - 1, r


@pytest.mark.slow
def test_shim_under_100k_mutated_datagrams_carries_only_the_genuine_swarm(tmp_path):
    r = fuzz_shim(N, tmp_path)
    assert r["shim_alive_at_end"] and r["shim_exit_code"] == 0 and r["fuzz_datagrams"] >= N, r
    assert r["states_received"] >= r["states_sent"] - 1, r          # every state (the last may be in flight)
    assert r["payloads_complete"] >= r["payloads_sent"] - 1, r      # every image, whole
    assert r["follower_refused"] == {} and r["follower_bad_frames"] == 0, r  # nothing forged reached it
