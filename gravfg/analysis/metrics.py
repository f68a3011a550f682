"""Error metrics: pooled radial error, NEES and its band, calibration, convergence.

Convergence from a cold start: converged flights, time to converge, wrong-mode epochs.

Only this module (and the runner that calls it) compares estimates with the truth.
"""

from __future__ import annotations

import numpy as np
from scipy import stats


def pooled_stats(err: np.ndarray) -> dict[str, float]:
    """The summary.json statistics of radial error (docs/architecture.md) over flights x epochs.

    Parameters
    ----------
    err : ndarray, shape (flights, epochs)
        Radial error, m (NaN epochs are ignored).

    Returns
    -------
    dict
        ``mean``, ``rms``, ``median``, ``p95``, ``max`` pooled over every epoch of every flight
        (the paper's "averaged along route") and ``final_mean``, the mean over flights of the
        last epoch.
    """
    e = np.asarray(err, float)
    flat = e[np.isfinite(e)]
    if flat.size == 0:
        return {k: float("nan") for k in ("mean", "rms", "median", "p95", "max", "final_mean")}
    return {
        "mean": float(flat.mean()),
        "rms": float(np.sqrt(np.mean(flat**2))),
        "median": float(np.median(flat)),
        "p95": float(np.percentile(flat, 95)),
        "max": float(flat.max()),
        "final_mean": float(np.nanmean(e[:, -1])),
    }


#: Relative determinant ``(P_nn P_ee - P_ne^2) / (P_nn P_ee)`` at or below which a 2 x 2
#: covariance is singular to rounding: a cloud of particles on one line (a few distinct ones
#: after resampling) has it near 1e-16, positive or negative, and numpy's solve may raise on
#: it; a genuine ellipse at 45 deg with sigmas 1e6 times apart still has 4e-12.
SINGULAR_DET = 1e-12


def nees(err_ne: np.ndarray, cov_ne: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared of the horizontal position.

    Parameters
    ----------
    err_ne : ndarray, shape (..., 2)
        North/east error, m.
    cov_ne : ndarray, shape (..., 2, 2)
        Reported covariance, m^2.

    Returns
    -------
    ndarray, shape (...,)
        e^T P^-1 e; chi-square with 2 degrees of freedom for a consistent estimator. ``inf``
        where the covariance is not positive definite to rounding, its determinant at most
        :data:`SINGULAR_DET` of ``P_nn P_ee`` (a particle cloud collapsed onto one point, or
        a line, claims certainty: its solve would return rounding noise of either sign, or
        raise); NaN where the inputs are.
    """
    cov_ne = np.asarray(cov_ne, float)
    err_ne = np.asarray(err_ne, float)
    a, b, c = cov_ne[..., 0, 0], cov_ne[..., 0, 1], cov_ne[..., 1, 1]
    with np.errstate(invalid="ignore"):
        singular = np.all(np.isfinite(cov_ne), axis=(-2, -1)) & ~(
            (a > 0) & (a * c - b * b > SINGULAR_DET * a * c)
        )
    if singular.any():  # solve the rest only (an exactly singular one would raise)
        cov_ne = np.where(singular[..., None, None], np.eye(2), cov_ne)
    sol = np.linalg.solve(cov_ne, err_ne[..., None])[..., 0]
    out = np.einsum("...i,...i->...", err_ne, sol)
    return np.where(singular & np.all(np.isfinite(err_ne), axis=-1), np.inf, out)


def nees_band(dof: int, n_runs: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square band of the NEES averaged over ``n_runs`` runs (per epoch)."""
    lo = stats.chi2.ppf((1 - level) / 2, dof * n_runs) / n_runs
    hi = stats.chi2.ppf(1 - (1 - level) / 2, dof * n_runs) / n_runs
    return float(lo), float(hi)


def mean_std(x: np.ndarray) -> dict[str, float]:
    """Mean and standard deviation of the finite values of ``x``."""
    v = np.asarray(x, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std())}


#: Nominal probability contents of the ellipses a calibration curve checks.
COVERAGE_LEVELS: tuple[float, ...] = (0.5, 0.68, 0.9, 0.95, 0.99, 0.999)


def _finite_nees(nees_values: np.ndarray, dof: int) -> np.ndarray:
    """The finite NEES values (NaN epochs have no covariance); checks ``dof``."""
    if dof < 1:
        raise ValueError(f"dof {dof!r}: expected a positive integer")
    v = np.asarray(nees_values, float)
    return v[np.isfinite(v)]


def _inside(v: np.ndarray, level: float, dof: int) -> np.ndarray:
    """The one definition of "inside the estimator's own ``level`` ellipse".

    An epoch is inside when its NEES does not exceed the chi-square(``dof``) ``level``
    quantile (9.21 for the 2-D horizontal error at 99 %).
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level {level!r}: expected a probability in (0, 1)")
    return v <= stats.chi2.ppf(level, dof)


def fraction_outside(nees_values: np.ndarray, level: float = 0.99, dof: int = 2) -> float:
    """Fraction of epochs whose error lies outside the estimator's own ``level`` ellipse.

    An epoch is outside when its NEES exceeds the chi-square(``dof``) ``level`` quantile
    (9.21 for the 2-D horizontal error at 99 %): a consistent estimator has ``1 - level`` of
    its epochs outside. It is ``1 - coverage(nees_values, (level,), dof)[level]``.

    Parameters
    ----------
    nees_values : ndarray
        NEES of every epoch (any shape, e.g. flights x epochs); NaN epochs (no covariance) are
        ignored.
    level : float
        Probability content of the ellipse, in (0, 1).
    dof : int
        Degrees of freedom of the NEES (2 for the horizontal position).

    Returns
    -------
    float
        The fraction in [0, 1]; NaN when no epoch has a finite NEES.
    """
    v = _finite_nees(nees_values, dof)
    inside = _inside(v, level, dof)
    if v.size == 0:
        return float("nan")
    return float(np.mean(~inside))


def coverage(
    nees_values: np.ndarray, levels: tuple[float, ...] = COVERAGE_LEVELS, dof: int = 2
) -> dict[float, float]:
    """Calibration curve: observed fraction of epochs inside the estimator's own ellipses.

    For each nominal ``level`` the fraction of epochs whose NEES is at most the
    chi-square(``dof``) ``level`` quantile; a consistent estimator's observed coverage equals
    the nominal level (within sampling error), an overconfident one's lies below it.

    Parameters
    ----------
    nees_values : ndarray
        NEES of every epoch (any shape, e.g. flights x epochs); NaN epochs (no covariance) are
        ignored.
    levels : tuple of float
        Nominal probability contents of the ellipses, each in (0, 1).
    dof : int
        Degrees of freedom of the NEES (2 for the horizontal position).

    Returns
    -------
    dict
        ``{level: observed fraction in [0, 1]}`` in the order of ``levels``; NaN fractions when
        no epoch has a finite NEES.
    """
    v = _finite_nees(nees_values, dof)
    out: dict[float, float] = {}
    for level in levels:
        inside = _inside(v, float(level), dof)
        out[float(level)] = float(np.mean(inside)) if v.size else float("nan")
    return out


def windowed_rms(
    err: np.ndarray, t: np.ndarray, window_s: float = 600.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RMS error over flights in consecutive time windows, with its Monte Carlo standard error.

    The windows are ``[t[0] + k window_s, t[0] + (k + 1) window_s)``, the first starting at the
    first epoch and the last possibly shorter (every epoch is in one window). Within a window,
    each flight's mean square ``m_i`` (over its finite epochs there) gives the RMS
    ``sqrt(mean_i m_i)``: the RMS over flights and epochs (flights equally weighted), and its
    standard error over flights by the delta method,
    ``se = std(m_i, ddof=1) / sqrt(F) / (2 RMS)`` (``F`` the flights with a finite ``m_i``).

    Parameters
    ----------
    err : ndarray, shape (flights, epochs)
        Radial error, m (NaN epochs are ignored).
    t : ndarray, shape (epochs,)
        Epoch times, s, increasing.
    window_s : float
        Window length, s (> 0).

    Returns
    -------
    t_start : ndarray, shape (windows,)
        Start of each window, s.
    rms : ndarray, shape (windows,)
        RMS error, m; NaN where no flight has a finite epoch in the window.
    se : ndarray, shape (windows,)
        Its standard error, m; NaN with fewer than two such flights (0 when the RMS is 0).

    Raises
    ------
    ValueError
        ``err`` not 2-D, ``t`` not finite, increasing and of ``err``'s epochs, ``window_s`` not
        a positive length.
    """
    e = np.asarray(err, dtype=float)
    tt = np.asarray(t, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"err: expected shape (flights, epochs), got {e.shape}")
    if tt.shape != (e.shape[1],):
        raise ValueError(f"t: expected shape ({e.shape[1]},) (err's epochs), got {tt.shape}")
    if tt.size and not (np.all(np.isfinite(tt)) and np.all(np.diff(tt) > 0)):
        raise ValueError("t: expected finite, strictly increasing epoch times, s")
    window_s = float(window_s)
    if not (np.isfinite(window_s) and window_s > 0.0):
        raise ValueError(f"window_s: expected a positive finite length, s; got {window_s!r}")
    if tt.size == 0:
        return np.empty(0), np.empty(0), np.empty(0)
    k = np.floor((tt - tt[0]) / window_s).astype(np.int64)
    n_win = int(k[-1]) + 1
    t_start = tt[0] + window_s * np.arange(n_win)
    rms, se = np.full(n_win, np.nan), np.full(n_win, np.nan)
    for j in range(n_win):  # a few windows a flight; each reduction is vectorised
        sq = e[:, k == j] ** 2
        if sq.shape[1] == 0:
            continue
        ok = np.isfinite(sq)
        n = ok.sum(axis=1)
        m = np.where(ok, sq, 0.0).sum(axis=1)[n > 0] / n[n > 0]  # per-flight mean squares
        if m.size == 0:
            continue
        rms[j] = np.sqrt(m.mean())
        if m.size >= 2:
            sd = np.std(m, ddof=1)
            se[j] = 0.0 if rms[j] == 0.0 else sd / np.sqrt(m.size) / (2.0 * rms[j])
    return t_start, rms, se


#: Convergence radius of a cold start: a flight has converged when its radial error
#: falls below this and stays below it to the end, m.
CONVERGED_M = 1000.0
#: Bound sigmas of the bound-relative convergence radius (:func:`bound_threshold`).
CONVERGED_K = 3.0
#: The wrong-mode fraction counts the epochs from this long after the first epoch on, s: the
#: time a cold start is given to settle into a mode.
WRONG_MODE_AFTER_S = 600.0
#: An estimate is in a wrong mode when its radial error exceeds this many bound sigmas.
WRONG_MODE_K = 3.0
#: The wrong-mode threshold without a per-epoch bound (no map), m.
WRONG_MODE_FIXED_M = 3000.0


def _check_times(t: np.ndarray, epochs: int) -> np.ndarray:
    """``t`` as float, checked: shape (epochs,), finite, strictly increasing."""
    tt = np.asarray(t, dtype=float)
    if tt.shape != (epochs,):
        raise ValueError(f"t: expected shape ({epochs},) (err's epochs), got {tt.shape}")
    if tt.size and not (np.all(np.isfinite(tt)) and np.all(np.diff(tt) > 0)):
        raise ValueError("t: expected finite, strictly increasing epoch times, s")
    return tt


def _check_threshold(threshold: float, name: str = "threshold") -> float:
    value = float(threshold)
    if not (np.isfinite(value) and value > 0.0):
        raise ValueError(f"{name}: expected a positive finite distance, m; got {threshold!r}")
    return value


def _check_thresholds(threshold, epochs: int) -> float | np.ndarray:
    """One distance, or one per epoch (shape (epochs,)), each positive and finite, m."""
    if np.ndim(threshold) == 0:
        return _check_threshold(threshold)
    th = np.asarray(threshold, dtype=float)
    if th.shape != (epochs,):
        raise ValueError(
            f"threshold: expected one distance or one per epoch, shape ({epochs},); got {th.shape}"
        )
    if not (np.all(np.isfinite(th)) and np.all(th > 0.0)):
        raise ValueError("threshold: expected positive finite distances, m, at every epoch")
    return th


def bound_threshold(
    t: np.ndarray,
    t_bound: np.ndarray,
    sigma_bound_m: np.ndarray,
    k: float = CONVERGED_K,
    floor_m: float = CONVERGED_M,
) -> np.ndarray:
    """The bound-relative convergence radius at each epoch: ``max(k sigma(t), floor_m)``.

    ``sigma`` is the bound's radial RMS (the square root of the trace of its horizontal
    covariance, :func:`gravfg.analysis.bound.route_bound`'s ``*_sigma_m``), interpolated onto
    ``t``; outside the bound's epochs (or where it is not finite) the radius is ``floor_m``.
    So a flight is asked to be within ``k`` bound sigmas where the map leaves the bound wide,
    and within ``floor_m`` where the bound is tighter than ``floor_m / k``.

    Parameters
    ----------
    t : ndarray, shape (epochs,)
        Epoch times, s.
    t_bound, sigma_bound_m : ndarray, shape (n,)
        The bound's epochs (s, increasing) and its radial sigma there, m.
    k : float
        Bound sigmas (> 0).
    floor_m : float
        The smallest radius, m (> 0).

    Returns
    -------
    ndarray, shape (epochs,)
        The radius at each epoch, m.
    """
    tb = np.asarray(t_bound, dtype=float)
    sb = np.asarray(sigma_bound_m, dtype=float)
    if tb.ndim != 1 or sb.shape != tb.shape:
        raise ValueError(
            f"t_bound {tb.shape}, sigma_bound_m {sb.shape}: expected two arrays of one length"
        )
    k = _check_threshold(k, "k")
    floor_m = _check_threshold(floor_m, "floor_m")
    sigma = np.interp(np.asarray(t, dtype=float), tb, sb, left=np.nan, right=np.nan)
    radius = k * sigma
    return np.where(np.isfinite(radius) & (radius > floor_m), radius, floor_m)


def convergence_radius(t: np.ndarray, bound: dict | None) -> tuple[float | np.ndarray, str]:
    """The radius a run's convergence is judged by at epochs ``t``, and its name.

    With a per-epoch bound (``t`` and ``filter_sigma_m`` of
    :func:`gravfg.analysis.bound.route_bound`): :func:`bound_threshold` at each epoch;
    without: :data:`CONVERGED_M`.
    """
    if bound is not None and "t" in bound and "filter_sigma_m" in bound:
        radius = bound_threshold(t, bound["t"], bound["filter_sigma_m"])
        return radius, (
            f"max({CONVERGED_K:g} sigma of the filtering bound, {CONVERGED_M / 1e3:g} km)"
        )
    return CONVERGED_M, f"{CONVERGED_M / 1e3:g} km (no bound)"


def converged(
    t: np.ndarray, err: np.ndarray, threshold: float | np.ndarray = CONVERGED_M
) -> tuple[bool, float | None]:
    """Whether one flight converged, and when: its error falls below ``threshold`` for good.

    Only finite epochs count (a NaN epoch, without an estimate, neither breaks nor makes
    convergence). The flight has converged when its last finite error is below ``threshold``;
    it converged at the first finite epoch after the last one at or above ``threshold`` (the
    first finite epoch when there is none), i.e. the first epoch from which the error stays
    below ``threshold`` to the end of the flight.

    Parameters
    ----------
    t : ndarray, shape (epochs,)
        Epoch times, s, finite and strictly increasing.
    err : ndarray, shape (epochs,)
        Radial error, m (NaN: no estimate at that epoch).
    threshold : float or ndarray, shape (epochs,)
        Convergence radius, m (> 0): one for the flight, or one per epoch
        (:func:`bound_threshold`).

    Returns
    -------
    converged : bool
        False too when no epoch has a finite error.
    t_converge : float or None
        The time of the epoch it converged at (on ``t``'s clock), s; None when not converged.

    Raises
    ------
    ValueError
        ``err`` not 1-D, ``t`` not finite, increasing and of ``err``'s length, ``threshold``
        not a positive distance.
    """
    e = np.asarray(err, dtype=float)
    if e.ndim != 1:
        raise ValueError(f"err: expected shape (epochs,), got {e.shape}")
    tt = _check_times(t, e.size)
    th = np.broadcast_to(_check_thresholds(threshold, e.size), e.shape)
    finite = np.flatnonzero(np.isfinite(e))
    if finite.size == 0 or not e[finite[-1]] < th[finite[-1]]:
        return False, None
    above = finite[e[finite] >= th[finite]]
    # the first finite epoch after the last one outside (the first finite epoch if none is)
    k = finite[0] if above.size == 0 else finite[finite > above[-1]][0]
    return True, float(tt[k])


def convergence(
    t: np.ndarray, err: np.ndarray, threshold: float | np.ndarray = CONVERGED_M
) -> dict[str, float | None]:
    """Convergence over a fleet: the fraction of flights that converged and how long it took.

    Each flight as :func:`converged`; its time to converge is measured from the first epoch
    ``t[0]`` (the departure), so a flight inside ``threshold`` from its first finite epoch to
    the end took 0 s (when that epoch is the first).

    Parameters
    ----------
    t : ndarray, shape (epochs,)
        Epoch times, s, finite and strictly increasing.
    err : ndarray, shape (flights, epochs)
        Radial error, m (NaN epochs are ignored; a flight with none finite did not converge).
    threshold : float or ndarray, shape (epochs,)
        Convergence radius, m (> 0), one or one per epoch (the same for every flight).

    Returns
    -------
    dict
        ``converged_fraction`` (of all the flights, in [0, 1]), ``time_to_converge_s`` (the
        median over the converged flights, s) and ``time_to_converge_p90_s`` (their 90th
        percentile, linear interpolation), both None when no flight converged; with no flight
        at all every value is None.

    Raises
    ------
    ValueError
        ``err`` not 2-D, ``t`` or ``threshold`` as in :func:`converged`.
    """
    e = np.asarray(err, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"err: expected shape (flights, epochs), got {e.shape}")
    tt = _check_times(t, e.shape[1])
    threshold = _check_thresholds(threshold, e.shape[1])
    none: dict[str, float | None] = {
        "converged_fraction": None,
        "time_to_converge_s": None,
        "time_to_converge_p90_s": None,
    }
    if e.shape[0] == 0:
        return none
    times = [tc for ok, tc in (converged(tt, row, threshold) for row in e) if ok]
    out = {**none, "converged_fraction": len(times) / e.shape[0]}
    if times:
        since = np.asarray(times) - tt[0]
        out["time_to_converge_s"] = float(np.median(since))
        out["time_to_converge_p90_s"] = float(np.percentile(since, 90))
    return out


def wrong_mode_fraction(
    t: np.ndarray,
    err: np.ndarray,
    threshold_m: float | np.ndarray,
    in_true_mode: np.ndarray | None = None,
    *,
    after_s: float = WRONG_MODE_AFTER_S,
) -> float | None:
    """Fraction of epochs after the first ``after_s`` with the estimate in a wrong mode.

    An epoch is in a wrong mode when its radial error exceeds ``threshold_m`` (e.g. 3 sigma of
    the bound at that epoch: farther from the truth than the estimator's own uncertainty could
    explain) and, where ``in_true_mode`` is known (finite), the estimator's leading mode is not
    the true one (``in_true_mode == 0``); where ``in_true_mode`` is NaN (unknown) the distance
    alone decides. The fraction is over the epochs at ``t >= t[0] + after_s`` with a finite
    error and a finite threshold, pooled over every flight.

    Parameters
    ----------
    t : ndarray, shape (epochs,)
        Epoch times, s, finite and strictly increasing.
    err : ndarray, shape (flights, epochs)
        Radial error, m (NaN epochs are left out).
    threshold_m : float or ndarray
        The distance beyond which an estimate is in another mode, m: a scalar, or per epoch
        (epochs,) or per flight and epoch (flights, epochs); NaN epochs are left out.
    in_true_mode : ndarray, shape (flights, epochs), optional
        1 where the estimator's leading mode holds the truth, 0 where not, NaN where unknown.
    after_s : float
        The first epochs left out, s (>= 0).

    Returns
    -------
    float or None
        The fraction in [0, 1]; None when no epoch qualifies (e.g. a flight no longer than
        ``after_s``).

    Raises
    ------
    ValueError
        ``err`` not 2-D, ``t`` not as in :func:`converged`, ``threshold_m`` or ``in_true_mode``
        of another shape or with values that are not distances / 0, 1 or NaN, ``after_s``
        negative.
    """
    e = np.asarray(err, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"err: expected shape (flights, epochs), got {e.shape}")
    tt = _check_times(t, e.shape[1])
    after_s = float(after_s)
    if not (np.isfinite(after_s) and after_s >= 0.0):
        raise ValueError(f"after_s: expected a non-negative finite time, s; got {after_s!r}")
    thr = np.asarray(threshold_m, dtype=float)
    if thr.shape not in ((), (e.shape[1],), e.shape):
        raise ValueError(
            f"threshold_m: expected a scalar or shape ({e.shape[1]},) or {e.shape}, got {thr.shape}"
        )
    if np.any(thr[np.isfinite(thr)] <= 0.0) or np.any(np.isinf(thr)):
        raise ValueError("threshold_m: expected positive finite distances, m (NaN: unknown)")
    thr = np.broadcast_to(thr, e.shape)
    if in_true_mode is not None:
        mode = np.asarray(in_true_mode, dtype=float)
        if mode.shape != e.shape:
            raise ValueError(f"in_true_mode: expected shape {e.shape}, got {mode.shape}")
        known = mode[np.isfinite(mode)]
        if not np.all((known == 0.0) | (known == 1.0)):
            raise ValueError("in_true_mode: expected 1 (true mode), 0 (another) or NaN")
    late = (tt >= tt[0] + after_s)[None, :] if tt.size else np.zeros((1, 0), bool)
    use = late & np.isfinite(e) & np.isfinite(thr)
    if not use.any():
        return None
    with np.errstate(invalid="ignore"):
        wrong = e > thr
    if in_true_mode is not None:
        wrong &= ~(mode == 1.0)  # known true mode: not wrong; 0 or unknown: the distance
    return float(wrong[use].mean())
