"""The summary of a run (``summary.json``): per-estimator statistics over flights and epochs."""

from __future__ import annotations

import numpy as np
import xarray as xr

from gravfg._version import __version__
from gravfg.analysis import metrics
from gravfg.config import Scenario


def summarise(
    results: xr.Dataset,
    scenario: Scenario,
    estimators: list[str],
    *,
    bound: dict | None = None,
    uses_map: bool = False,
    requested: int | None = None,
) -> dict:
    """``summary.json`` from combined results (read one variable at a time).

    Parameters
    ----------
    results : xarray.Dataset
        Combined flights (dimensions ``flight``, ``time``).
    scenario : Scenario
    estimators : list of str
    bound : dict, optional
        :func:`gravfg.analysis.bound.route_bound` of the run: adds ``bound_m`` (route RMS of
        the filtering, smoothing and, with iSAM2, fixed-lag bound, m; ``fixed_lag_s``) and each
        estimator's ``rms_over_filtering_bound``, ``rms_over_smoothing_bound`` (iSAM2 also
        ``rms_over_fixed_lag_bound``).
    uses_map : bool
        An estimator used the map: ``bound_m`` is always present then (None when no bound
        could be computed), so every run with a map has one schema.
    requested : int, optional
        The run asked for flights ``0..requested-1``: ``missing_flights`` lists those the
        results do not hold (default: none asked beyond those held). ``flight_indices``
        always lists the flights held, so a summary says exactly what it describes.

    Returns
    -------
    dict
        Each estimator with a covariance (``<e>_nees`` in ``results``) has, beside its
        ``nees_mean``, its calibration against its own ellipses, pooled over every epoch of
        every flight: ``fraction_outside_99`` (epochs outside its 99 % ellipse; 0.01 for a
        consistent estimator) and ``coverage``, the observed fraction inside its ellipse at
        each nominal level of :data:`gravfg.analysis.metrics.COVERAGE_LEVELS`, keyed by the
        level as a string (``"0.5"``, ..., ``"0.999"``).
    """
    held = [int(i) for i in results["flight"].values]
    asked = range(requested) if requested is not None else held
    summary: dict = {
        "gravfg_version": __version__,
        "scenario": scenario.name,
        "flights": int(results.sizes["flight"]),
        "flight_indices": held,
        "missing_flights": [i for i in asked if i not in set(held)],
        "seed": scenario.seed,
        "duration_s": float(results["time"].values[-1]),
        "estimators": {},
    }
    grad: dict = {}
    # the online smoother's causal estimate appears as "<name>_filtered" (same wall time)
    names = [x for e in estimators for x in (e, f"{e}_filtered")]
    for e in names:
        entry = estimator_statistics(results, e)
        if entry is not None:  # position estimators (not ellipse_fit)
            wall = results[f"{e.removesuffix('_filtered')}_wall_s"].values
            entry["wall_s_per_flight"] = float(np.mean(wall))
            summary["estimators"][e] = entry
        if e != "ins" and e in estimators and f"{e}_dgz_error_E" in results:
            grad[e] = metrics.mean_std(results[f"{e}_dgz_error_E"].values)
    if grad:
        summary["gradient_error_E"] = grad
    if bound is not None:
        _add_bound(summary, bound)
    elif uses_map:
        summary["bound_m"] = None
    return summary


def estimator_statistics(results: xr.Dataset, name: str) -> dict | None:
    """One output's error statistics over every epoch of every flight, or None without one.

    ``radial_error_m`` (:func:`gravfg.analysis.metrics.pooled_stats`), and where the output has
    a covariance ``nees_mean``, ``fraction_outside_99`` and ``coverage`` (its calibration).
    The one definition of these figures: the summary and the sensitivity table use it.
    """
    if f"{name}_radial_error_m" not in results:
        return None
    entry: dict = {"radial_error_m": metrics.pooled_stats(results[f"{name}_radial_error_m"].values)}
    if f"{name}_nees" in results:
        n = results[f"{name}_nees"].values
        entry["nees_mean"] = float(np.nanmean(n))
        entry["fraction_outside_99"] = metrics.fraction_outside(n, 0.99, 2)
        entry["coverage"] = {
            f"{level:g}": frac for level, frac in metrics.coverage(n, dof=2).items()
        }
    return entry


def _add_bound(summary: dict, bound: dict) -> None:
    """``bound_m`` and each estimator's RMS as a multiple of the bound of its kind."""
    lag = "fixed_lag_rms_m" in bound
    summary["bound_m"] = {"filtering": bound["filter_rms_m"], "smoothing": bound["smoother_rms_m"]}
    if lag:
        summary["bound_m"]["fixed_lag"] = bound["fixed_lag_rms_m"]
        summary["bound_m"]["fixed_lag_s"] = bound["lag_s"]
    for name, entry in summary["estimators"].items():
        rms = entry["radial_error_m"]["rms"]
        entry["rms_over_filtering_bound"] = rms / bound["filter_rms_m"]
        entry["rms_over_smoothing_bound"] = rms / bound["smoother_rms_m"]
        if lag and name == "isam2":
            entry["rms_over_fixed_lag_bound"] = rms / bound["fixed_lag_rms_m"]
