"""Integrity monitor: a windowed chi-square test on whitened measurement residuals.

An estimator that has lost its solution (a wrong PF mode, a map error, a faulty instrument) keeps
reporting a covariance that no longer describes its error; its measurement residuals show it
first. Each residual divided by its modelled standard deviation is N(0, 1) under the model, so
the sum of squares of those in a trailing window is chi-square with as many degrees of freedom
as residuals; an epoch is flagged when it exceeds the ``1 - alpha`` quantile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class IntegrityResult:
    """The test at each output epoch.

    Attributes
    ----------
    flag : ndarray, shape (epochs,)
        1.0 where the statistic exceeds the threshold, else 0.0 (float, so it can go into
        :attr:`gravfg.types.Estimate.extra`); 0.0 where the window holds no residual.
    statistic : ndarray, shape (epochs,)
        Sum of squares of the whitened residuals in the window (0 when none).
    dof : ndarray of int, shape (epochs,)
        Number of residuals in the window.
    threshold : ndarray, shape (epochs,)
        The chi-square(``dof``) ``1 - alpha`` quantile; NaN where ``dof`` is 0.
    """

    flag: np.ndarray
    statistic: np.ndarray
    dof: np.ndarray
    threshold: np.ndarray


def _vector(x, name: str) -> np.ndarray:
    """``x`` as a finite 1-D float array, or a ValueError naming ``name``."""
    v = np.asarray(x, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {v.shape}")
    bad = ~np.isfinite(v)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: expected finite values, got {v[i]!r} at index {i}")
    return v


def integrity_test(
    t_epochs: np.ndarray,
    t_meas: np.ndarray,
    whitened: np.ndarray,
    *,
    window_s: float = 60.0,
    alpha: float = 1e-3,
) -> IntegrityResult:
    """Chi-square test of the whitened residuals in a trailing window at each epoch.

    At each epoch ``t`` the statistic is the sum of ``whitened**2`` over the residuals with
    ``t - window_s < t_meas <= t`` and ``dof`` their count; the epoch is flagged when the
    statistic exceeds ``scipy.stats.chi2.ppf(1 - alpha, dof)`` (never when ``dof`` is 0).
    Vectorised: cumulative sums of the sorted squares and two ``searchsorted`` per epoch.

    Parameters
    ----------
    t_epochs : ndarray, shape (epochs,)
        Output epochs, s (the 1 Hz epochs of the estimate; any order).
    t_meas : ndarray, shape (n,)
        Times of the residuals, s (any order; several may share a time).
    whitened : ndarray, shape (n,)
        Residuals divided by their modelled standard deviation: N(0, 1) under the model.
        Failed or rejected measurements must be left out by the caller (values must be finite).
    window_s : float
        Length of the trailing window, s (> 0).
    alpha : float
        False-alarm probability of one epoch's test, in (0, 0.5).

    Returns
    -------
    IntegrityResult
        ``flag``, ``statistic``, ``dof`` and ``threshold`` per epoch.

    Raises
    ------
    ValueError
        Naming the argument: not 1-D, not finite, ``whitened`` not the shape of ``t_meas``,
        ``window_s`` not positive, ``alpha`` outside (0, 0.5).

    Notes
    -----
    *Post-fit residuals.* The residuals of a smoother are taken after the fit, which has
    absorbed part of them (as many degrees of freedom as the states they constrain): their sum
    of squares is, under the model, smaller than a chi-square with their count, so this test is
    conservative there (its false-alarm rate is below ``alpha``, and a fault must be larger to
    be seen). Pre-fit (innovation) residuals of a filter have the full count.

    *Correlated flags.* The false-alarm probability of each epoch is ``alpha``, but neighbouring
    epochs share most of their residuals (a 60 s window moved by 1 s keeps 59/60 of them), so
    flags come in runs: the number of independent tests over a flight is about its duration over
    ``window_s``, not its number of epochs.
    """
    te = _vector(t_epochs, "t_epochs")
    tm = _vector(t_meas, "t_meas")
    w = _vector(whitened, "whitened")
    if w.shape != tm.shape:
        raise ValueError(f"whitened: expected the shape of t_meas {tm.shape}, got {w.shape}")
    window_s = float(window_s)
    if not (np.isfinite(window_s) and window_s > 0.0):
        raise ValueError(f"window_s: expected a positive finite length, s; got {window_s!r}")
    alpha = float(alpha)
    if not 0.0 < alpha < 0.5:
        raise ValueError(f"alpha: expected a probability in (0, 0.5), got {alpha!r}")

    order = np.argsort(tm, kind="stable")
    ts = tm[order]
    csum = np.concatenate([[0.0], np.cumsum(w[order] ** 2)])
    hi = np.searchsorted(ts, te, side="right")  # residuals with t_meas <= t
    lo = np.searchsorted(ts, te - window_s, side="right")  # ... with t_meas <= t - window
    dof = (hi - lo).astype(np.int64)
    # a difference of cumulative sums may round to a tiny negative when the window is empty
    statistic = np.where(dof > 0, np.maximum(csum[hi] - csum[lo], 0.0), 0.0)
    threshold = np.full(te.shape, np.nan)
    some = dof > 0
    threshold[some] = stats.chi2.isf(alpha, dof[some])  # = ppf(1 - alpha), without 1 - alpha
    flag = np.zeros(te.shape)
    flag[some] = (statistic[some] > threshold[some]).astype(float)
    return IntegrityResult(flag=flag, statistic=statistic, dof=dof, threshold=threshold)


def markov_mean_variance_factor(duration_s: float, tau_s: float) -> float:
    """Variance of the mean of a unit first-order Gauss-Markov process over ``duration_s``.

    ``g(x) = 2 / x - 2 (1 - exp(-x)) / x^2`` with ``x = duration / tau`` (1 for a short
    window, ``2 tau / duration`` for a long one).
    """
    x = float(duration_s) / float(tau_s)
    if x < 1e-6:
        return 1.0
    return 2.0 / x - 2.0 * (1.0 - np.exp(-x)) / (x * x)


def offset_test(
    t_epochs: np.ndarray,
    t_meas: np.ndarray,
    residual: np.ndarray,
    slope: np.ndarray,
    sigma: np.ndarray,
    *,
    map_sigma: float = 0.0,
    map_tau_s: float = 1.0,
    window_s: float = 60.0,
    alpha: float = 1e-3,
) -> IntegrityResult:
    """Test for a common offset of the map in a trailing window: the fault white noise hides.

    A smoother that takes the map's correlated error as white noise over its correlation
    (``map_error = "white"``) whitens each shot by far more than that shot's own spread, so a
    chi-square of its whitened residuals cannot see a fault below ``sqrt(N_c)`` map sigmas. A
    fault common to the window is what the map error is *not* under the model: in each window
    the weighted least-squares offset ``m = sum(c r / s^2) / sum(c^2 / s^2)`` (``r`` the raw
    residual, ``c = d r / d dgz`` its slope, ``s`` the shot's own noise) has variance
    ``1 / sum(c^2 / s^2)`` (noise) plus ``map_sigma^2 g(window / tau)``
    (:func:`markov_mean_variance_factor`: the map error's own mean over the window), and the
    epoch is flagged when ``|m|`` exceeds the two-sided ``alpha`` quantile of that.

    Parameters
    ----------
    t_epochs, t_meas : ndarray
        As :func:`integrity_test`.
    residual, slope, sigma : ndarray, shape (n,)
        Each shot's raw residual, its derivative by the map value (s^2), its own noise sigma.
    map_sigma : float
        The map's stated error, s^-2 (0: an exact map).
    map_tau_s : float
        Its correlation time along the track, s.
    window_s, alpha : float
        As :func:`integrity_test`.

    Returns
    -------
    IntegrityResult
        ``statistic`` is ``z^2`` of the offset (``dof`` the shots in the window, ``threshold``
        the squared two-sided quantile).
    """
    te = _vector(t_epochs, "t_epochs")
    tm = _vector(t_meas, "t_meas")
    r, c, s = _vector(residual, "residual"), _vector(slope, "slope"), _vector(sigma, "sigma")
    if not (r.shape == c.shape == s.shape == tm.shape):
        raise ValueError("residual, slope, sigma: expected the shape of t_meas")
    if np.any(s <= 0):
        raise ValueError("sigma: expected standard deviations > 0")
    order = np.argsort(tm, kind="stable")
    ts = tm[order]
    ca = np.concatenate([[0.0], np.cumsum((c * r / s**2)[order])])
    cb = np.concatenate([[0.0], np.cumsum((c * c / s**2)[order])])
    hi = np.searchsorted(ts, te, side="right")
    lo = np.searchsorted(ts, te - float(window_s), side="right")
    dof = (hi - lo).astype(np.int64)
    a, b = ca[hi] - ca[lo], cb[hi] - cb[lo]
    some = (dof > 0) & (b > 0)
    var_map = float(map_sigma) ** 2 * markov_mean_variance_factor(window_s, map_tau_s)
    z2 = np.zeros(te.shape)
    z2[some] = (a[some] / b[some]) ** 2 / (1.0 / b[some] + var_map)
    thr = float(stats.norm.isf(0.5 * float(alpha))) ** 2
    threshold = np.where(some, thr, np.nan)
    flag = np.where(some & (z2 > thr), 1.0, 0.0)
    return IntegrityResult(flag=flag, statistic=z2, dof=dof, threshold=threshold)
