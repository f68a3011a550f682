"""Diagnostics computed for reports: land along the route, the ellipse fit's lag regression."""

from __future__ import annotations

import functools

import numpy as np
import xarray as xr


def land_along_route(lla: np.ndarray) -> np.ndarray | None:
    """Land (1) or sea (0) at each point of a track (30 arc-second mask), None if unavailable.

    Reads a window of the global mask once (about a second and 1 GB while it runs), so call it
    once per report, not per flight.
    """
    try:
        from gravfg.maps.landmask import land_mask_grid
    except ImportError:
        return None
    lat = np.degrees(lla[:, 0])
    lon = np.degrees(lla[:, 1])
    step = 1.0 / 120.0
    lat_ax = np.arange(lat.min() - step, lat.max() + 2 * step, step)
    lon_ax = np.arange(lon.min() - step, lon.max() + 2 * step, step)
    try:
        grid = land_mask_grid(lat_ax, lon_ax)
    except Exception:  # the mask package is optional for reports
        return None
    i = np.clip(np.rint((lat - lat_ax[0]) / step).astype(int), 0, lat_ax.size - 1)
    j = np.clip(np.rint((lon - lon_ax[0]) / step).astype(int), 0, lon_ax.size - 1)
    return grid[i, j]


def ellipse_fit_lag(results: xr.Dataset) -> dict | None:
    """Regress the ellipse-fit error on the field's rate of change along the route.

    A causal fit over a window of w shots lags the field by (w - 1)/2 shots, so its error is
    about -(w - 1)/2 s times d(dg_z/dz)/dt: the paper's bias from the field varying within each
    window. Returns the fitted slope (s), intercept (E) and the residual std (E).
    """
    if "ellipse_fit_dgz_error_E" not in results or "truth_dgz_E" not in results:
        return None
    truth = results["truth_dgz_E"].values
    err = results["ellipse_fit_dgz_error_E"].values
    rate = np.gradient(truth, axis=-1)
    ok = np.isfinite(err) & np.isfinite(rate)
    if ok.sum() < 10:
        return None
    A = np.column_stack([rate[ok], np.ones(ok.sum())])
    (slope, icpt), *_ = np.linalg.lstsq(A, err[ok], rcond=None)
    resid = err[ok] - A @ np.array([slope, icpt])
    return {
        "slope_s": float(slope),
        "intercept_E": float(icpt),
        "rate_std_E_per_s": float(rate[ok].std()),
        "residual_std_E": float(resid.std()),
    }


@functools.lru_cache(maxsize=4)
def land_along_scenario_route(route, ins_cfg) -> np.ndarray | None:
    """:func:`land_along_route` of a scenario's route (cached: a report per run reads it once)."""
    from gravfg.sim.trajectory import generate

    return land_along_route(generate(route, ins_cfg).lla)
