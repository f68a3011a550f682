"""Do no harm over the fleet: every 600 s window, each estimator's RMS radial error
over the flights at most the unaided INS's within the Monte Carlo standard error; and the
integrity monitor's flagged fraction in the summary and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from gravfg import config
from gravfg.analysis import metrics
from gravfg.analysis.summary import DO_NO_HARM_WINDOW_S, do_no_harm, summarise
from gravfg.report.markdown import write_report


def test_windowed_rms_by_hand():
    """Two flights, five epochs, 2 s windows [0, 2), [2, 4), [4, 6) (the last one short), one
    NaN epoch: per-flight mean squares, their mean, and the delta-method standard error."""
    err = np.array([[1.0, 3.0, 2.0, np.nan, 4.0], [3.0, 1.0, 0.0, 6.0, 0.0]])
    t = np.arange(5.0) + 10.0
    t0, rms, se = metrics.windowed_rms(err, t, window_s=2.0)
    np.testing.assert_array_equal(t0, [10.0, 12.0, 14.0])
    # window 0: m = (1 + 9) / 2 = 5 for both flights -> RMS sqrt(5), se 0
    # window 1: m = 4 (flight 0, its NaN ignored), (0 + 36) / 2 = 18 -> RMS sqrt(11)
    # window 2: m = 16, 0 -> RMS sqrt(8)
    np.testing.assert_allclose(rms, np.sqrt([5.0, 11.0, 8.0]))
    sd = np.array([0.0, np.std([4.0, 18.0], ddof=1), np.std([16.0, 0.0], ddof=1)])
    np.testing.assert_allclose(se, sd / np.sqrt(2) / (2 * np.sqrt([5.0, 11.0, 8.0])))
    # one flight: no standard error; a window with no finite epoch: no RMS
    _, rms1, se1 = metrics.windowed_rms(err[:1], t, window_s=2.0)
    assert np.all(np.isnan(se1)) and rms1[0] == pytest.approx(np.sqrt(5.0))
    _, rms_nan, _ = metrics.windowed_rms(np.array([[np.nan, np.nan, 1.0]]), np.arange(3.0), 2.0)
    assert np.isnan(rms_nan[0]) and rms_nan[1] == 1.0


def test_windowed_rms_checks_its_arguments():
    with pytest.raises(ValueError, match="err"):
        metrics.windowed_rms(np.ones(3), np.arange(3.0))
    with pytest.raises(ValueError, match="t"):
        metrics.windowed_rms(np.ones((2, 3)), np.arange(4.0))
    with pytest.raises(ValueError, match="t"):
        metrics.windowed_rms(np.ones((2, 3)), np.array([0.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="window_s"):
        metrics.windowed_rms(np.ones((2, 3)), np.arange(3.0), window_s=0.0)


def test_the_standard_error_matches_a_monte_carlo_of_the_estimator():
    """4000 independent fleets of 30 flights (each window of the call is one fleet): each
    flight's error is its own scale (uniform in 0.5-1.5, like flights whose INS drifts
    differently) times |N(0, 1)| over 60 epochs. The standard deviation of the RMS over the
    fleets and the delta-method standard error (root mean square over the fleets: the mean of
    se^2 estimates the variance) agree within 5 %: the Monte Carlo error of a standard
    deviation from 4000 samples is 1/sqrt(2 x 4000) = 1.1 %, and the delta method's
    first-order error at 30 flights is below 1 % here (measured over seeds)."""
    rng = np.random.default_rng(600)
    fleets, flights, epochs = 4000, 30, 60
    scale = rng.uniform(0.5, 1.5, (flights, fleets, 1))
    err = (scale * np.abs(rng.standard_normal((flights, fleets, epochs)))).reshape(flights, -1)
    t = np.arange(fleets * epochs, dtype=float)
    t0, rms, se = metrics.windowed_rms(err, t, window_s=float(epochs))
    assert t0.size == fleets and np.all(np.isfinite(se))
    assert np.sqrt(np.mean(se**2)) == pytest.approx(np.std(rms, ddof=1), rel=0.05)


def _dataset(rng, flights=4, duration=1500):
    """A synthetic combined results dataset: the INS drifts, ``pf`` stays below it, ``batch``
    does too except in the second 600 s window, where it is four times worse; ``pf`` ran the
    integrity monitor (flags on a quarter of its epochs, NaN where it had no output)."""
    t = np.arange(float(duration))
    ins = (1.0 + t / 10.0) * (1.0 + 0.1 * rng.standard_normal((flights, t.size))) ** 2
    pf = 0.2 * ins
    batch = 0.5 * ins
    batch[:, (t >= 600) & (t < 1200)] *= 8.0
    flag = (rng.random((flights, t.size)) < 0.25).astype(float)
    flag[:, :10] = np.nan
    ft = ("flight", "time")
    return xr.Dataset(
        {
            "ins_radial_error_m": (ft, ins),
            "pf_radial_error_m": (ft, pf),
            "batch_radial_error_m": (ft, batch),
            "pf_integrity_flag": (ft, flag),
            "ins_wall_s": ("flight", np.ones(flights)),
            "pf_wall_s": ("flight", np.ones(flights)),
            "batch_wall_s": ("flight", np.ones(flights)),
        },
        coords={"flight": np.arange(flights), "time": t},
    )


@pytest.fixture(scope="module")
def synthetic():
    results = _dataset(np.random.default_rng(15))
    scen = config.load("liverpool_toulouse", {"route.duration_s": 1500})
    est = ["ins", "pf", "batch"]
    return results, scen, est, summarise(results, scen, est)


def test_the_summary_gains_do_no_harm_and_the_flagged_fraction(synthetic):
    results, _, _, summary = synthetic
    s = summary["estimators"]
    assert "do_no_harm" not in s["ins"] and "do_no_harm_ok" not in s["ins"]
    assert (
        "integrity_flagged_fraction" not in s["ins"]
        and "integrity_flagged_fraction" not in s["batch"]
    )
    assert s["pf"]["integrity_flagged_fraction"] == pytest.approx(
        np.nanmean(results["pf_integrity_flag"].values)
    )
    assert 0.2 < s["pf"]["integrity_flagged_fraction"] < 0.3
    t = results["time"].values
    _, ins_rms, ins_se = metrics.windowed_rms(results["ins_radial_error_m"].values, t)
    for name in ("pf", "batch"):
        windows = s[name]["do_no_harm"]
        assert [w["t0_s"] for w in windows] == [0.0, 600.0, 1200.0]  # the first, and a short last
        assert set(windows[0]) == {"t0_s", "rms_m", "se_m", "ins_rms_m", "ins_se_m", "ok"}
        _, rms, se = metrics.windowed_rms(results[f"{name}_radial_error_m"].values, t)
        np.testing.assert_allclose([w["rms_m"] for w in windows], rms)
        np.testing.assert_allclose([w["se_m"] for w in windows], se)
        np.testing.assert_allclose([w["ins_rms_m"] for w in windows], ins_rms)
        np.testing.assert_allclose([w["ins_se_m"] for w in windows], ins_se)
    assert s["pf"]["do_no_harm_ok"] is True
    assert all(w["ok"] for w in s["pf"]["do_no_harm"])
    assert [w["ok"] for w in s["batch"]["do_no_harm"]] == [True, False, True]
    assert s["batch"]["do_no_harm_ok"] is False
    assert json.loads(json.dumps(summary)) == summary


def test_the_tolerance_is_two_combined_standard_errors():
    """An estimator equal to the INS plus 1.9 (passes) or 2.1 (fails) combined standard errors."""
    rng = np.random.default_rng(4)
    results = _dataset(rng, duration=600)
    t = results["time"].values
    ins = results["ins_radial_error_m"].values
    _, r0, s0 = metrics.windowed_rms(ins, t)
    for k, ok in ((1.9, True), (2.1, False)):
        # scaling every flight by c scales RMS and se by c:
        # solve c r0 = r0 + k sqrt((c s0)^2 + s0^2)
        c = np.linspace(1.0, 2.0, 200_001)
        gap = c * r0[0] - r0[0] - k * s0[0] * np.sqrt(c**2 + 1)
        c = c[np.argmin(np.abs(gap))]
        ds = results.assign(pf_radial_error_m=(("flight", "time"), c * ins))
        assert do_no_harm(ds, "pf")["do_no_harm_ok"] is ok, k
    assert do_no_harm(results, "ins") is None
    assert do_no_harm(results.drop_vars("ins_radial_error_m"), "pf") is None
    assert DO_NO_HARM_WINDOW_S == 600.0


def test_the_report_shows_the_table_and_the_flagged_fraction(synthetic, tmp_path):
    results, scen, est, summary = synthetic
    text = write_report(tmp_path, results, summary, scen, est).read_text()
    assert "## Do no harm" in text and "## Integrity monitor" in text
    assert "figures/do_no_harm.png" in text
    assert (tmp_path / "figures" / "do_no_harm.png").stat().st_size > 10_000
    lines = text.splitlines()
    header = next(x for x in lines if x.startswith("| window (s) |"))
    assert "unaided INS RMS (m)" in header and "batch smoother RMS (m)" in header
    rows = [x for x in lines if x.startswith("| 0-600 |") or x.startswith("| 600-1200 |")]
    assert len(rows) == 2 and "✗" not in rows[0] and rows[1].count("✗") == 1
    assert "| 1200-1499 |" in text  # the last window ends at the last epoch
    assert "batch smoother **no**" in text
    pf_row = next(x for x in lines if x.startswith("| particle filter (paper) |") and "%" in x)
    frac = summary["estimators"]["pf"]["integrity_flagged_fraction"]
    assert f"{100 * frac:.2f} %" in pf_row
    # without the INS: no do-no-harm section
    no_ins = summarise(results, scen, ["pf"])
    text = write_report(tmp_path / "no_ins", results, no_ins, scen, ["pf"]).read_text()
    assert "## Do no harm" not in text


def test_covariance_fraction_says_how_many_epochs_the_nees_rests_on():
    """An estimator whose covariance failed at three epochs in four reports NEES over the rest,
    and covariance_fraction = 0.25 says so (the online smoother's marginals failed this way)."""
    from gravfg.analysis.summary import estimator_statistics

    rng = np.random.default_rng(2)
    ds = _dataset(rng)
    nees = rng.chisquare(2, ds["batch_radial_error_m"].shape)
    nees[:, ds["time"].values % 4 != 0] = np.nan
    ds["batch_nees"] = (("flight", "time"), nees)
    e = estimator_statistics(ds, "batch")
    assert e["covariance_fraction"] == pytest.approx(0.25, abs=1e-3)
    assert e["nees_mean"] == pytest.approx(2.0, rel=0.1)
