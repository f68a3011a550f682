"""Calibration of every estimator with a covariance: the fraction outside its own 99 % ellipse
and the observed coverage of its ellipses at nominal levels."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from gravfg import config
from gravfg.analysis import metrics
from gravfg.maps import default_database
from gravfg.runs import montecarlo, outputs

N = 100_000
LEVELS = metrics.COVERAGE_LEVELS


def _errors(rng, cov, n=N):
    """``n`` 2-D Gaussian errors with covariance ``cov``."""
    return rng.multivariate_normal(np.zeros(2), cov, size=n)


def _tolerance(p, n=N, k=5.0):
    """``k`` binomial standard errors of an observed fraction with probability ``p``."""
    return k * np.sqrt(p * (1 - p) / n)


def test_consistent_gaussian_errors_cover_the_nominal_levels():
    """Errors drawn from the covariance they are judged against: each observed coverage is its
    nominal level within 5 binomial standard errors (at most 0.8 % of the fraction, at 0.5)."""
    rng = np.random.default_rng(15)
    cov = np.array([[400.0, 120.0], [120.0, 90.0]])
    err = _errors(rng, cov)
    v = metrics.nees(err, np.broadcast_to(cov, (N, 2, 2)))
    c = metrics.coverage(v)
    assert list(c) == list(LEVELS)
    for level, observed in c.items():
        assert observed == pytest.approx(level, abs=_tolerance(level)), level
    # fraction_outside and coverage share one definition of inside
    for level in LEVELS:
        assert metrics.fraction_outside(v, level) == pytest.approx(1 - c[level], abs=1e-15)


def test_an_overconfident_covariance_covers_what_chi_square_predicts():
    """Errors twice the reported sigma: the NEES is 4 chi2_2, so the fraction inside the level
    ellipse (NEES <= q, q the chi2_2 quantile) is P(chi2_2 < q / 4) = 1 - (1 - level)^(1/4)."""
    rng = np.random.default_rng(16)
    cov = np.diag([250.0, 160.0])
    err = _errors(rng, 4.0 * cov)
    v = metrics.nees(err, np.broadcast_to(cov, (N, 2, 2)))
    c = metrics.coverage(v)
    for level, observed in c.items():
        expected = stats.chi2.cdf(stats.chi2.ppf(level, 2) / 4, 2)
        assert expected == pytest.approx(1 - (1 - level) ** 0.25)  # the closed form for 2 dof
        assert observed == pytest.approx(expected, abs=_tolerance(expected)), level
        assert observed < level
    outside = metrics.fraction_outside(v)
    assert outside == pytest.approx(0.01**0.25, abs=_tolerance(0.01**0.25))  # ~32 %, not 1 %


def test_coverage_ignores_nan_and_checks_its_arguments():
    v = np.array([[0.1, np.nan, 100.0], [np.nan, 1.0, 5.0]])  # 4 finite epochs
    c = metrics.coverage(v, levels=(0.5, 0.99))
    q50 = stats.chi2.ppf(0.5, 2)  # 1.386
    assert c == {0.5: pytest.approx(np.mean(np.array([0.1, 100.0, 1.0, 5.0]) <= q50)), 0.99: 0.75}
    assert all(np.isnan(x) for x in metrics.coverage(np.full(3, np.nan)).values())
    with pytest.raises(ValueError, match="level"):
        metrics.coverage(v, levels=(0.5, 1.0))
    with pytest.raises(ValueError, match="dof"):
        metrics.coverage(v, dof=0)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 120 s route, estimators ins and pf (50 particles), 2 flights, with its outputs."""
    scen = config.load("liverpool_toulouse", {"route.duration_s": 120, "pf.particles": 50})
    est = ["ins", "pf"]
    out = tmp_path_factory.mktemp("calibration") / "run"
    res = montecarlo.run(scen, 2, est, out, workers=1, progress=False)
    summary, report = outputs.write_outputs(out, res, scen, est, default_database())
    return res, summary, report, out


def test_summary_entries_carry_the_calibration(tiny_run):
    """The PF (a covariance) gains fraction_outside_99 and coverage, the same values the
    metrics give on its pooled NEES; the INS (none) gains nothing; the summary is JSON."""
    res, summary, _, _ = tiny_run
    pf, ins = summary["estimators"]["pf"], summary["estimators"]["ins"]
    assert "nees_mean" in pf and "nees_mean" not in ins
    assert "fraction_outside_99" not in ins and "coverage" not in ins
    n = res["pf_nees"].values
    assert pf["fraction_outside_99"] == metrics.fraction_outside(n, 0.99, 2)
    assert 0.0 <= pf["fraction_outside_99"] <= 1.0
    assert list(pf["coverage"]) == ["0.5", "0.68", "0.9", "0.95", "0.99", "0.999"]
    want = metrics.coverage(n)
    assert [pf["coverage"][f"{k:g}"] for k in want] == list(want.values())
    assert pf["coverage"]["0.99"] == pytest.approx(1 - pf["fraction_outside_99"])
    assert np.all(np.diff(list(pf["coverage"].values())) >= 0)  # nested ellipses
    assert json.loads(json.dumps(summary)) == summary


def test_report_names_the_column_and_the_figure(tiny_run):
    _, _, report, out = tiny_run
    text = report.read_text()
    assert "outside 99 % (expected 1 %)" in text
    assert "## Calibration of the covariances" in text
    assert "figures/calibration.png" in text
    assert (out / "figures" / "calibration.png").stat().st_size > 10_000
    # the estimators table: one more column; the INS row blank there, the PF's a percentage
    header = next(x for x in text.splitlines() if x.startswith("| estimator | mean (m)"))
    pf_row = next(x for x in text.splitlines() if x.startswith("| particle filter (paper) |"))
    ins_row = next(x for x in text.splitlines() if x.startswith("| unaided INS |"))
    assert header.count("|") == pf_row.count("|") == ins_row.count("|") == 11
    assert pf_row.split("|")[9].strip().endswith("%") and ins_row.split("|")[9].strip() == ""
