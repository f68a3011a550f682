"""The integrity monitor: a windowed chi-square test on whitened residuals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gravfg.estimators.integrity import IntegrityResult, integrity_test

WINDOW = 60.0


def _brute(t_epochs, t_meas, whitened, window_s, alpha):
    """The definition, one epoch at a time."""
    stat, dof, thr, flag = [], [], [], []
    for t in t_epochs:
        inside = (t - window_s < t_meas) & (t_meas <= t)
        s, k = float(np.sum(whitened[inside] ** 2)), int(inside.sum())
        q = stats.chi2.ppf(1 - alpha, k) if k else np.nan
        stat.append(s), dof.append(k), thr.append(q), flag.append(float(k > 0 and s > q))
    return np.array(stat), np.array(dof), np.array(thr), np.array(flag)


def test_the_statistic_is_the_brute_force_sum_on_a_small_case():
    """Irregular residual times (several per second, some on window edges, unsorted), epochs
    before the first residual and after the last: every output equals the loop's."""
    rng = np.random.default_rng(3)
    t_meas = np.concatenate([rng.uniform(0.0, 30.0, 40), np.arange(0.0, 30.0, 2.5)])
    rng.shuffle(t_meas)
    whitened = rng.standard_normal(t_meas.size) * 2.0
    t_epochs = np.arange(-3.0, 40.0)
    r = integrity_test(t_epochs, t_meas, whitened, window_s=5.0, alpha=0.05)
    assert isinstance(r, IntegrityResult)
    s, k, q, f = _brute(t_epochs, t_meas, whitened, 5.0, 0.05)
    np.testing.assert_array_equal(r.dof, k)
    np.testing.assert_allclose(r.statistic, s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r.threshold, q, rtol=1e-10, equal_nan=True)
    np.testing.assert_array_equal(r.flag, f)
    assert r.flag.dtype == float and set(np.unique(r.flag)) <= {0.0, 1.0}
    assert 0 < f.sum() < f.size  # the case exercises both outcomes
    assert np.all(r.flag[r.dof == 0] == 0) and np.all(np.isnan(r.threshold[r.dof == 0]))
    with pytest.raises(AttributeError):
        r.flag = r.flag  # frozen


@pytest.mark.parametrize("alpha", [1e-3, 1e-2])
def test_the_false_alarm_rate_under_the_null_is_alpha(alpha):
    """Standard normal residuals at 1 Hz, 10 independent flights of 20 000 s: the fraction of
    flagged epochs is alpha within 4 standard errors. The flags of epochs less than a window
    apart share residuals (they come in runs), so the epochs are not independent trials: the
    standard error uses the effective sample size N / window (one independent test per
    window, the worst case of flags perfectly correlated within a window),
    sqrt(alpha (1 - alpha) window / N): 0.04 % of 0.1 %, 0.12 % of 1 %."""
    rng = np.random.default_rng(15)
    t = np.arange(20_000.0)
    flights = 10
    flagged = [
        integrity_test(t, t, rng.standard_normal(t.size), window_s=WINDOW, alpha=alpha).flag
        for _ in range(flights)
    ]
    frac = float(np.mean(flagged))
    n_eff = flights * t.size / WINDOW
    se = np.sqrt(alpha * (1 - alpha) / n_eff)
    assert frac == pytest.approx(alpha, abs=4 * se)


def test_a_step_fault_is_flagged_within_one_window():
    """Residuals scaled by 3 from t = 5000 s (the model's sigma a third of the truth): the first
    flag at or after the onset comes within one window, and more than 90 % of the epochs after
    it are flagged (a full window's statistic is 9 chi2_60, mean 540 against a threshold
    of 99.6)."""
    rng = np.random.default_rng(16)
    t = np.arange(20_000.0)
    w = rng.standard_normal(t.size)
    w[t >= 5000.0] *= 3.0
    r = integrity_test(t, t, w, window_s=WINDOW, alpha=1e-3)
    after = t >= 5000.0
    first = t[after][np.flatnonzero(r.flag[after])[0]]
    assert 5000.0 <= first < 5000.0 + WINDOW
    assert r.flag[after].mean() > 0.9
    assert r.flag[t >= 5000.0 + WINDOW].mean() == 1.0
    assert r.flag[~after].mean() < 0.01


def test_an_empty_set_of_residuals_flags_nothing():
    r = integrity_test(np.arange(5.0), np.array([]), np.array([]))
    assert np.all(r.flag == 0) and np.all(r.dof == 0) and np.all(r.statistic == 0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"t_epochs": np.zeros((2, 2))}, "t_epochs"),
        ({"t_epochs": np.array([0.0, np.nan])}, "t_epochs"),
        ({"t_meas": np.array([0.0, np.inf, 2.0])}, "t_meas"),
        ({"whitened": np.array([0.0, 1.0])}, "whitened"),
        ({"whitened": np.array([0.0, np.nan, 1.0])}, "whitened"),
        ({"window_s": 0.0}, "window_s"),
        ({"window_s": np.inf}, "window_s"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 0.5}, "alpha"),
        ({"alpha": np.nan}, "alpha"),
    ],
)
def test_bad_inputs_name_the_argument(kwargs, name):
    args = {
        "t_epochs": np.arange(3.0),
        "t_meas": np.arange(3.0),
        "whitened": np.ones(3),
        "window_s": 60.0,
        "alpha": 1e-3,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        integrity_test(
            args["t_epochs"],
            args["t_meas"],
            args["whitened"],
            window_s=args["window_s"],
            alpha=args["alpha"],
        )


def test_offset_test_is_calibrated_and_sees_a_common_offset():
    """Under the model (shot noise plus a Gauss-Markov map error of the stated sigma and tau)
    the window-offset test flags about alpha of the epochs (tolerance: 5 standard errors of a
    binomial with one independent test per window); a common offset of 8 map sigmas is
    flagged at almost every epoch after its first window."""
    from gravfg.estimators.integrity import markov_mean_variance_factor, offset_test

    rng = np.random.default_rng(3)
    n, tau, sig_m, alpha, win = 40_000, 64.0, 4e-9, 1e-2, 60.0
    t = np.arange(n, dtype=float)
    phi = np.exp(-1.0 / tau)
    m = np.empty(n)
    m[0] = rng.normal(0, sig_m)
    for i in range(1, n):
        m[i] = phi * m[i - 1] + np.sqrt(1 - phi**2) * sig_m * rng.standard_normal()
    c = rng.uniform(0.5, 1.5, n) * 1e5
    s = np.full(n, 1e-3)
    r = c * m + s * rng.standard_normal(n)
    res = offset_test(t, t, r, c, s, map_sigma=sig_m, map_tau_s=tau, window_s=win, alpha=alpha)
    frac = res.flag[100:].mean()
    se = np.sqrt(alpha * (1 - alpha) * win / n)
    assert abs(frac - alpha) < 5 * se
    bad = offset_test(t, t, r + c * 8 * sig_m, c, s, map_sigma=sig_m, map_tau_s=tau,
                      window_s=win, alpha=alpha)  # fmt: skip
    assert bad.flag[100:].mean() > 0.99
    assert markov_mean_variance_factor(1e-9, tau) == 1.0
    assert markov_mean_variance_factor(1e6, 1.0) == pytest.approx(2e-6, rel=1e-3)
