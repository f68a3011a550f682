"""The summary of a run (``summary.json``): per-estimator statistics over flights and epochs."""

from __future__ import annotations

import numpy as np
import xarray as xr

from gravfg._version import __version__
from gravfg.config import Scenario


def summarise(results: xr.Dataset, scenario: Scenario, estimators: list[str]) -> dict:
    """The ``summary.json`` of DESIGN.md from combined results (read one variable at a time)."""
    from gravfg.analysis import metrics

    summary: dict = {
        "gravfg_version": __version__,
        "scenario": scenario.name,
        "flights": int(results.sizes["flight"]),
        "seed": scenario.seed,
        "duration_s": float(results["time"].values[-1]),
        "estimators": {},
    }
    grad: dict = {}
    # the online smoother's causal estimate appears as "<name>_filtered" (same wall time)
    names = [x for e in estimators for x in (e, f"{e}_filtered")]
    for e in names:
        if f"{e}_radial_error_m" in results:  # position estimators (not ellipse_fit)
            wall = results[f"{e.removesuffix('_filtered')}_wall_s"].values
            entry: dict = {
                "radial_error_m": metrics.pooled_stats(results[f"{e}_radial_error_m"].values),
                "wall_s_per_flight": float(np.mean(wall)),
            }
            if f"{e}_nees" in results:
                entry["nees_mean"] = float(np.nanmean(results[f"{e}_nees"].values))
            summary["estimators"][e] = entry
        if e != "ins" and e in estimators and f"{e}_dgz_error_E" in results:
            grad[e] = metrics.mean_std(results[f"{e}_dgz_error_E"].values)
    if grad:
        summary["gradient_error_E"] = grad
    return summary
