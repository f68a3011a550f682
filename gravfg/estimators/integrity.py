"""Integrity monitor: a windowed chi-square test on whitened measurement residuals (issue 15).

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
