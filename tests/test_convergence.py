"""Convergence from a cold start: the metrics on arrays with known answers, their
place in summary.json, and the report's Convergence section and figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from gravfg import config
from gravfg.analysis import metrics
from gravfg.analysis.summary import convergence_statistics, summarise

T = np.arange(0.0, 1801.0)  # 1 Hz, 30 min


def _flights() -> np.ndarray:
    """Four flights over ``T``: converging at 300 s (10 km -> 100 m, with NaN epochs, some
    inside the last excursion), never converging, converging at 100 s then diverging at 1500 s
    for good, and one with no finite epoch."""
    conv = np.where(T < 300, 10_000.0 - 30.0 * T, 100.0)
    conv[250:260] = np.nan  # no estimate for a while before converging
    conv[1000:1010] = np.nan  # nor after: NaN does not break convergence
    never = np.full(T.size, 5_000.0)
    diverge = np.where(T < 100, 2_000.0, 200.0)
    diverge[T >= 1500] = 4_000.0
    empty = np.full(T.size, np.nan)
    return np.stack([conv, never, diverge, empty])


def test_converged_by_hand():
    conv, never, diverge, empty = _flights()
    assert metrics.converged(T, conv) == (True, 300.0)
    assert metrics.converged(T, never) == (False, None)
    assert metrics.converged(T, diverge) == (False, None)
    assert metrics.converged(T, empty) == (False, None)
    # a NaN right after the last epoch outside: convergence is at the next finite epoch
    e = conv.copy()
    e[300:305] = np.nan
    assert metrics.converged(T, e) == (True, 305.0)
    # inside from the first epoch; a NaN first epoch: the first finite one
    assert metrics.converged(T, np.full(T.size, 10.0)) == (True, 0.0)
    e = np.full(T.size, 10.0)
    e[:7] = np.nan
    assert metrics.converged(T, e) == (True, 7.0)
    # exactly at the threshold is not below it; the threshold is an argument
    assert metrics.converged(T, np.full(T.size, 1000.0)) == (False, None)
    assert metrics.converged(T, diverge, threshold=5_000.0) == (True, 0.0)
    assert metrics.converged(T + 50.0, conv) == (True, 350.0)  # on the caller's clock
    assert metrics.CONVERGED_M == 1000.0


def test_convergence_over_a_fleet():
    err = _flights()
    c = metrics.convergence(T, err)
    assert c == {
        "converged_fraction": 0.25,
        "time_to_converge_s": 300.0,
        "time_to_converge_p90_s": 300.0,
    }
    # three converged flights (300, 0, 100 s): median and linearly interpolated p90
    err2 = np.stack([err[0], np.full(T.size, 10.0), np.where(T < 100, 2e3, 10.0), err[1]])
    c = metrics.convergence(T, err2)
    assert c["converged_fraction"] == 0.75
    assert c["time_to_converge_s"] == 100.0
    assert c["time_to_converge_p90_s"] == pytest.approx(np.percentile([300, 0, 100], 90))
    assert c["time_to_converge_p90_s"] == pytest.approx(260.0)
    # measured from the first epoch, whatever the clock
    assert metrics.convergence(T + 1e4, err2) == c
    # none converged: the fraction is 0 and the times None; no flight: all None
    none = metrics.convergence(T, err[1:])
    assert none == {
        "converged_fraction": 0.0,
        "time_to_converge_s": None,
        "time_to_converge_p90_s": None,
    }
    assert set(metrics.convergence(T, err[:0]).values()) == {None}
    assert all(type(v) is float for v in metrics.convergence(T, err2).values())


def test_wrong_mode_fraction_by_hand():
    t = np.arange(0.0, 1000.0)  # 400 epochs at t >= 600
    err = np.full((2, t.size), 100.0)
    err[0, 700:800] = 5_000.0  # 100 epochs far off on flight 0
    err[1, 100:300] = 5_000.0  # before 600 s: not counted
    assert metrics.wrong_mode_fraction(t, err, 3_000.0) == pytest.approx(100 / 800)
    # a per-epoch threshold: 3 sigma of a bound of 2 km from 750 s on (the excursion half in)
    sigma = np.where(t < 750, 1_000.0, 2_000.0)
    assert metrics.wrong_mode_fraction(t, err, 3 * sigma) == pytest.approx(50 / 800)
    # the mode flag: known true mode is never wrong; unknown (NaN): the distance decides
    mode = np.zeros_like(err)
    mode[0, 700:740] = 1.0
    mode[0, 740:760] = np.nan
    assert metrics.wrong_mode_fraction(t, err, 3_000.0, mode) == pytest.approx(60 / 800)
    # far off but in the true mode (e.g. a wide bound's single mode): not wrong
    assert metrics.wrong_mode_fraction(t, err, 3_000.0, np.ones_like(err)) == 0.0
    # NaN errors and thresholds are left out of the count
    err[1, 600:800] = np.nan
    assert metrics.wrong_mode_fraction(t, err, 3_000.0) == pytest.approx(100 / 600)
    thr = np.full(t.size, 3_000.0)
    thr[900:] = np.nan
    assert metrics.wrong_mode_fraction(t, err, thr) == pytest.approx(100 / 400)
    # nothing after 600 s: None; after_s is an argument
    assert metrics.wrong_mode_fraction(t[:600], err[:, :600], 3_000.0) is None
    assert metrics.wrong_mode_fraction(t, err, 3_000.0, after_s=0.0) == pytest.approx(300 / 1800)
    assert metrics.WRONG_MODE_AFTER_S == 600.0


def test_the_bound_relative_radius_by_hand():
    """max(3 sigma, 1 km) at each epoch, the bound interpolated linearly; 1 km outside it."""
    tb = np.array([0.0, 100.0, 200.0])
    sb = np.array([100.0, 1_000.0, 200.0])  # 3 sigma: 300 m, 3 km, 600 m
    t = np.array([-10.0, 0.0, 50.0, 100.0, 150.0, 200.0, 210.0])
    r = metrics.bound_threshold(t, tb, sb)
    np.testing.assert_array_equal(r, [1_000.0, 1_000.0, 1_650.0, 3_000.0, 1_800.0, 1_000.0,
                                      1_000.0])  # fmt: skip
    assert metrics.CONVERGED_K == 3.0
    np.testing.assert_array_equal(metrics.bound_threshold(t, tb, sb, k=1.0, floor_m=50.0),
                                  [50.0, 100.0, 550.0, 1_000.0, 600.0, 200.0, 50.0])  # fmt: skip
    # a bound with a NaN epoch: the floor there and on the interpolation beside it
    sn = sb.copy()
    sn[2] = np.nan
    assert metrics.bound_threshold(np.array([150.0]), tb, sn)[0] == 1_000.0
    with pytest.raises(ValueError, match="t_bound"):
        metrics.bound_threshold(t, tb, sb[:2])
    with pytest.raises(ValueError, match="k"):
        metrics.bound_threshold(t, tb, sb, k=0.0)
    with pytest.raises(ValueError, match="floor_m"):
        metrics.bound_threshold(t, tb, sb, floor_m=np.inf)


def test_convergence_against_a_radius_per_epoch():
    """A flight 2 km off for good has converged against a 3 km radius (a wide bound), not
    against 1 km; a radius that narrows under a steady error ends convergence when it does."""
    e = np.full(T.size, 2_000.0)
    assert metrics.converged(T, e) == (False, None)
    assert metrics.converged(T, e, np.full(T.size, 3_000.0)) == (True, 0.0)
    narrowing = np.where(T < 900, 3_000.0, 1_500.0)  # the map's information arrives at 900 s
    assert metrics.converged(T, e, narrowing) == (False, None)
    falling = np.where(T < 600, 8_000.0, 900.0)  # converged at 600 s against 1 km
    assert metrics.converged(T, falling, narrowing) == (True, 600.0)
    assert metrics.converged(T, falling, np.where(T < 600, 9_000.0, 1_000.0)) == (True, 0.0)
    c = metrics.convergence(T, np.stack([e, falling]), np.full(T.size, 3_000.0))
    assert c["converged_fraction"] == 1.0 and c["time_to_converge_s"] == 300.0
    with pytest.raises(ValueError, match="threshold"):
        metrics.converged(T, e, np.full(T.size - 1, 3_000.0))
    with pytest.raises(ValueError, match="threshold"):
        metrics.convergence(T, np.stack([e]), np.where(T < 5, np.nan, 3_000.0))


def test_the_metrics_check_their_arguments():
    err = np.ones((2, 5))
    t = np.arange(5.0)
    with pytest.raises(ValueError, match="err"):
        metrics.converged(t, err)
    with pytest.raises(ValueError, match="t"):
        metrics.converged(np.array([0.0, 2.0, 1.0, 3.0, 4.0]), err[0])
    with pytest.raises(ValueError, match="t"):
        metrics.converged(np.arange(4.0), err[0])
    with pytest.raises(ValueError, match="threshold"):
        metrics.converged(t, err[0], threshold=-1.0)
    with pytest.raises(ValueError, match="threshold"):
        metrics.convergence(t, err, threshold=np.nan)
    with pytest.raises(ValueError, match="err"):
        metrics.convergence(t, err[0])
    with pytest.raises(ValueError, match="err"):
        metrics.wrong_mode_fraction(t, err[0], 1.0)
    with pytest.raises(ValueError, match="threshold_m"):
        metrics.wrong_mode_fraction(t, err, np.ones(4))
    with pytest.raises(ValueError, match="threshold_m"):
        metrics.wrong_mode_fraction(t, err, 0.0)
    with pytest.raises(ValueError, match="in_true_mode"):
        metrics.wrong_mode_fraction(t, err, 1.0, np.ones(5))
    with pytest.raises(ValueError, match="in_true_mode"):
        metrics.wrong_mode_fraction(t, err, 1.0, np.full((2, 5), 0.5))
    with pytest.raises(ValueError, match="after_s"):
        metrics.wrong_mode_fraction(t, err, 1.0, after_s=-1.0)


# --- summary.json -------------------------------------------------------------------------


def _results() -> xr.Dataset:
    """Four flights over ``T`` (:func:`_flights` for the PF); the INS never converges; the
    batch converges on every flight at 200 s; iSAM2 (smoothed and filtered) like the PF; the
    PF reports whether its leading mode is the true one; isam2 has a mode count."""
    err = _flights()
    flights = err.shape[0]
    ft = ("flight", "time")
    batch = np.where(T < 200, 8_000.0, 50.0) * np.ones((flights, 1))
    mode = np.where(err > 3_000.0, 0.0, 1.0)
    mode[:, :100] = np.nan
    return xr.Dataset(
        {
            "ins_radial_error_m": (ft, np.full((flights, T.size), 10_000.0)),
            "pf_radial_error_m": (ft, err),
            "pf_in_true_mode": (ft, mode),
            "batch_radial_error_m": (ft, batch),
            "isam2_radial_error_m": (ft, err),
            "isam2_filtered_radial_error_m": (ft, err),
            "isam2_n_modes": (ft, np.where(T < 300, 3.0, 1.0) * np.ones((flights, 1))),
            **{f"{e}_wall_s": ("flight", np.ones(flights)) for e in ("ins", "pf", "batch")},
            "isam2_wall_s": ("flight", np.ones(flights)),
        },
        coords={"flight": np.arange(flights), "time": T},
    )


@pytest.fixture(scope="module")
def scenario():
    return config.load("liverpool_toulouse", {"route.duration_s": float(T[-1])})


def test_the_summary_has_the_convergence_of_every_position_output(scenario):
    results = _results()
    est = ["ins", "pf", "isam2", "batch"]
    s = summarise(results, scenario, est)["estimators"]
    assert set(s) == {"ins", "pf", "isam2", "isam2_filtered", "batch"}
    assert s["ins"]["converged_fraction"] == 0.0
    assert s["ins"]["time_to_converge_s"] is None and s["ins"]["time_to_converge_p90_s"] is None
    assert "wrong_mode_fraction" not in s["ins"] and "wrong_mode_threshold" not in s["ins"]
    for e in ("pf", "isam2", "isam2_filtered"):
        assert s[e]["converged_fraction"] == 0.25
        assert s[e]["time_to_converge_s"] == 300.0 == s[e]["time_to_converge_p90_s"]
        assert s[e]["wrong_mode_threshold"] == "3 km (no bound)"
    assert s["batch"]["converged_fraction"] == 1.0
    assert s["batch"]["time_to_converge_s"] == 200.0
    assert s["batch"]["wrong_mode_fraction"] == 0.0
    # after 600 s, finite epochs: flight 0 1191 (9 NaN), never 1201 (all > 3 km), diverging
    # 1201 (301 > 3 km from 1500 s), empty 0
    finite = 1191 + 1201 + 1201
    assert s["isam2"]["wrong_mode_fraction"] == pytest.approx((1201 + 301) / finite)
    # the PF's mode flag agrees with the distance here: the same fraction
    assert s["pf"]["wrong_mode_fraction"] == pytest.approx((1201 + 301) / finite)
    # the existing keys are unchanged, and it is JSON (None, not NaN, where nothing converged)
    assert set(s["ins"]["radial_error_m"]) == {"mean", "rms", "median", "p95", "max", "final_mean"}
    summary = summarise(results.drop_vars("ins_radial_error_m"), scenario, ["pf"])
    assert json.loads(json.dumps(summary, allow_nan=False)) == summary


def test_a_flag_of_the_true_mode_keeps_a_wide_estimate_out_of_the_wrong_modes(scenario):
    results = _results()
    results["pf_in_true_mode"][:] = 1.0
    s = summarise(results, scenario, ["pf"])["estimators"]["pf"]
    assert s["wrong_mode_fraction"] == 0.0


def _bound(t, sigma_f, sigma_s, sigma_l=None):
    b = {
        "t": t,
        "filter_sigma_m": np.full(t.size, sigma_f),
        "smoother_sigma_m": np.full(t.size, sigma_s),
        "filter_rms_m": sigma_f,
        "smoother_rms_m": sigma_s,
    }
    if sigma_l is not None:
        b |= {"fixed_lag_sigma_m": np.full(t.size, sigma_l), "fixed_lag_rms_m": sigma_l}
        b["lag_s"] = 60.0
    return b


def test_the_wrong_mode_threshold_is_3_sigma_of_the_bound_of_its_kind(scenario):
    """Filtering bound 1.5 km (threshold 4.5 km: the never-converging 5 km flight is off, the
    diverging flight's 4 km is not), smoothing 0.5 km (both are off), fixed lag 2 km (neither)."""
    results = _results()
    finite = 1191 + 1201 + 1201
    bound = _bound(T, 1_500.0, 500.0, 2_000.0)
    s = summarise(results, scenario, ["pf", "isam2", "batch"], bound=bound)["estimators"]
    assert s["isam2_filtered"]["wrong_mode_threshold"] == "3 sigma of the filtering bound"
    assert s["isam2_filtered"]["wrong_mode_fraction"] == pytest.approx(1201 / finite)
    assert s["pf"]["wrong_mode_fraction"] == pytest.approx(1201 / finite)
    assert s["isam2"]["wrong_mode_threshold"] == "3 sigma of the fixed-lag bound"
    assert s["isam2"]["wrong_mode_fraction"] == 0.0
    assert s["batch"]["wrong_mode_threshold"] == "3 sigma of the smoothing bound"
    assert s["batch"]["wrong_mode_fraction"] == 0.0  # 50 m after 200 s
    direct = convergence_statistics(results, "isam2", _bound(T, 1_500.0, 500.0))
    assert direct["wrong_mode_threshold"] == "3 sigma of the filtering bound"  # no fixed lag
    # the smoothing bound's threshold on iSAM2's errors, for the record: both flights off
    r2 = results.assign(batch_radial_error_m=results["isam2_radial_error_m"])
    b2 = convergence_statistics(r2, "batch", bound)
    assert b2["wrong_mode_fraction"] == pytest.approx((1201 + 301) / finite)
    # a bound over part of the flight: the epochs outside it are left out
    half = _bound(T[:1201], 1_500.0, 500.0)
    part = convergence_statistics(results, "pf", half)
    assert part["wrong_mode_fraction"] == pytest.approx(601 / (591 + 601 + 601))
    with pytest.raises(ValueError, match="filter_sigma_m"):
        convergence_statistics(results, "pf", {"filter_rms_m": 1.0})


def test_convergence_is_judged_against_the_filtering_bound_and_at_1_km(scenario):
    """With a 1.5 km filtering bound (radius 4.5 km) the never-converging 5 km flight still
    has not converged, the one diverging to 4 km at 1500 s now has (from 0 s: 2 km < 4.5 km),
    and the PF converges on half the flights; the 1 km figures are those without a bound.
    The radius is the filtering bound's for every output, the batch's and the INS's too."""
    results = _results()
    bound = _bound(T, 1_500.0, 500.0, 2_000.0)
    est = ["ins", "pf", "isam2", "batch"]
    s = summarise(results, scenario, est, bound=bound)["estimators"]
    plain = summarise(results, scenario, est)["estimators"]
    for e in ("pf", "isam2", "isam2_filtered"):
        assert s[e]["convergence_threshold"] == "max(3 sigma of the filtering bound, 1 km)"
        assert s[e]["converged_fraction"] == 0.5
        # flight 0 converges at 300 s - (10 km - 4.5 km) / 30 m/s: the first epoch below 4.5 km
        assert s[e]["time_to_converge_s"] == pytest.approx(np.median([184.0, 0.0]))
        assert s[e]["converged_1km_fraction"] == plain[e]["converged_fraction"] == 0.25
        assert s[e]["time_to_converge_1km_s"] == plain[e]["time_to_converge_s"] == 300.0
        assert s[e]["time_to_converge_1km_p90_s"] == plain[e]["time_to_converge_p90_s"]
    assert s["batch"]["converged_fraction"] == 1.0 and s["batch"]["time_to_converge_s"] == 200.0
    assert s["ins"]["converged_fraction"] == 0.0  # 10 km: outside 4.5 km too
    for e, v in plain.items():
        assert v["convergence_threshold"] == "1 km (no bound)", e
        assert v["converged_1km_fraction"] == v["converged_fraction"], e


def test_short_flights_have_no_wrong_mode_fraction(scenario):
    results = _results().isel(time=slice(0, 600))
    s = summarise(results, scenario, ["pf"])["estimators"]["pf"]
    assert "wrong_mode_fraction" not in s and "wrong_mode_threshold" not in s
    assert s["converged_fraction"] == 0.5  # the diverging flight had not diverged yet
    assert convergence_statistics(results, "ellipse_fit") == {}


# --- the report ---------------------------------------------------------------------------

NEW_KEYS = (
    "converged_fraction",
    "time_to_converge_s",
    "time_to_converge_p90_s",
    "converged_1km_fraction",
    "time_to_converge_1km_s",
    "time_to_converge_1km_p90_s",
    "convergence_threshold",
    "wrong_mode_fraction",
    "wrong_mode_threshold",
)


def _height_px(path) -> int:
    import matplotlib.image

    return matplotlib.image.imread(path).shape[0]


def test_the_report_shows_convergence_after_a_cold_start(scenario, tmp_path):
    from gravfg.report.markdown import convergence_shown, write_report

    results = _results()
    est = ["ins", "pf", "isam2", "batch"]
    summary = summarise(results, scenario, est)
    assert convergence_shown(summary)
    text = write_report(tmp_path, results, summary, scenario, est).read_text()
    assert "## Convergence" in text and "figures/convergence.png" in text
    fig = tmp_path / "figures" / "convergence.png"
    assert fig.stat().st_size > 10_000
    assert _height_px(fig) == 744  # two panels: isam2 has a mode count
    lines = text.splitlines()
    assert any(x.startswith("| estimator | converged | time to converge") for x in lines)
    pf = next(x for x in lines if x.startswith("| particle filter (paper) | 25 %"))
    assert "| 300 | 300 | 25 % | 300 | 300 |" in pf and "| 3 km (no bound) |" in pf
    frac = summary["estimators"]["pf"]["wrong_mode_fraction"]
    assert f"| {100 * frac:.1f} % |" in pf
    ins = next(x for x in lines if x.startswith("| unaided INS | 0 %"))
    assert "| - | - |" in ins  # never converged: no times
    assert "Convergence radius here: 1 km (no bound)." in text
    # with a bound: the radius it gives, in the text and drawn in the figure
    bound = _bound(T, 1_500.0, 500.0, 2_000.0)
    sb = summarise(results, scenario, est, bound=bound)
    text = write_report(tmp_path / "b", results, sb, scenario, est, bound=bound).read_text()
    assert "Convergence radius here: max(3 sigma of the filtering bound, 1 km)." in text
    pf = next(x for x in text.splitlines() if x.startswith("| particle filter (paper) | 50 %"))
    assert "| 25 % | 300 | 300 |" in pf
    # without any mode count: one panel
    plain = results.drop_vars("isam2_n_modes")
    write_report(tmp_path / "plain", plain, summary, scenario, est)
    assert _height_px(tmp_path / "plain" / "figures" / "convergence.png") == 540


def test_the_report_leaves_convergence_out_when_nothing_had_to_converge(scenario, tmp_path):
    """Every aided estimator within 1 km from the first epoch to the end (the paper's runs):
    no section, though the INS drifts away; nor for a summary from before the figures."""
    from gravfg.report.markdown import convergence_shown, write_report

    results = _results()
    good = np.full(results["pf_radial_error_m"].shape, 300.0)
    for e in ("pf", "batch", "isam2", "isam2_filtered"):
        results[f"{e}_radial_error_m"][:] = good
    est = ["ins", "pf", "isam2", "batch"]
    summary = summarise(results, scenario, est)
    assert summary["estimators"]["ins"]["converged_fraction"] == 0.0
    assert not convergence_shown(summary)
    text = write_report(tmp_path / "warm", results, summary, scenario, est).read_text()
    assert "## Convergence" not in text
    assert not (tmp_path / "warm" / "figures" / "convergence.png").exists()
    # an old summary (written before the convergence keys) of a cold-start run
    old = summarise(_results(), scenario, est)
    for entry in old["estimators"].values():
        for k in NEW_KEYS:
            entry.pop(k, None)
    assert not convergence_shown(old)
    text = write_report(tmp_path / "old", _results(), old, scenario, est).read_text()
    assert "## Convergence" not in text and "## Do no harm" in text
