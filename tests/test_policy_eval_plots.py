"""policy-eval's plots draw every row it measured, including a perfect one."""

from autonomy.policy.evaluate import _snr_plot


def _row(scheme, ch, snr, rate, ci, sweep=True, source="footprint"):
    return {"scenario": "wall", "n_uavs": 8, "channel": ch, "perception_scheme": scheme, "snr_db": snr,
            "success_rate": rate, "success_ci95": ci, "sweep": sweep, "obstacle_source": source, "policy": "p"}


def test_snr_plot_draws_a_row_at_100_percent_whose_interval_rounds_below_it(tmp_path):
    # a Wilson upper end one ulp under 1.0 made matplotlib refuse a negative error bar, and
    # policy-eval --sweep died after its tables, before any plot
    rows = [_row("codec_ppo", ch, snr, 1.0, [0.96, 1.0 - 1e-16]) for ch in ("awgn", "rayleigh") for snr in (-5.0, 10.0)]
    rows.append(_row(None, None, None, 0.44, [0.35, 0.54], sweep=False, source="local"))
    out = tmp_path / "snr.png"
    _snr_plot(rows, out)
    assert out.stat().st_size > 1000
