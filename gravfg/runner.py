"""One runner for every estimator, one evaluation for all (after MagNav.jl's ``eval_filt``).

:func:`run_flight` simulates one flight's sensors, runs the requested estimators on them (each
sees only :class:`~gravfg.sensors.SensorData` and the database) and compares each estimate with
the truth into one ``xarray.Dataset`` on the 1 Hz epoch axis.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import xarray as xr

from . import ins, metrics, trajectory
from .scenario import ESTIMATORS, Scenario
from .sensors import SensorData, flight_streams, simulate


@dataclass
class Estimate:
    """What an estimator returns, on its own epoch axis.

    Attributes
    ----------
    t : ndarray, shape (m,)
        Epoch times, s (a subset of the truth's 1 Hz epochs).
    lla : ndarray, shape (m, 3) or None
        Estimated position.
    cov_ne : ndarray, shape (m, 2, 2) or None
        Reported north/east covariance, m^2.
    dgz_dz : ndarray, shape (m,) or None
        Estimated vertical gravity gradient, s^-2 (fitted, or the database at the estimate).
    extra : dict
        Estimator-specific 1 Hz series (name -> array of shape (m,)).
    """

    t: np.ndarray
    lla: np.ndarray | None = None
    cov_ne: np.ndarray | None = None
    dgz_dz: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def run_ins(scenario: Scenario, data: SensorData, database=None, rng=None) -> Estimate:
    """Unaided INS (vertical channel held by the altimeter)."""
    loop = ins.AltimeterLoop(
        interval_s=1.0 / scenario.altimeter.rate_hz,
        time_constant_s=scenario.altimeter.loop_time_constant_s,
    )
    x = data.x0.copy()
    spe = int(round(1.0 / data.dt))
    states = ins.propagate(
        x, data.f_ib_b, data.omega_ib_b, data.dt, data.alt_h, data.steps_per_alt, loop, spe
    )
    states = np.vstack([data.x0[None], states])
    lla, _, _ = ins.unpack(states)
    t = np.arange(states.shape[0], dtype=float)
    dgz = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz if database else None
    return Estimate(t=t, lla=lla.copy(), dgz_dz=dgz)


def run_ellipse_fit(scenario: Scenario, data: SensorData, database=None, rng=None) -> Estimate:
    """The standard method: a conic fitted to a sliding window of shots gives dg_z/dz."""
    from .gradiometer import fit_gradient

    dgz = fit_gradient(data.shots, scenario.gradiometer, scenario.ellipse_fit.window)
    return Estimate(t=np.asarray(data.shots.t, float), dgz_dz=dgz)


def _registry() -> dict[str, Callable[..., Estimate]]:
    reg: dict[str, Callable[..., Estimate]] = {"ins": run_ins, "ellipse_fit": run_ellipse_fit}
    try:
        from .pf import run_pf

        reg["pf"] = run_pf
    except ImportError:
        pass
    try:
        from .smoother import run_batch, run_isam2

        reg["isam2"] = run_isam2
        reg["batch"] = run_batch
    except ImportError:
        pass
    return reg


def available_estimators() -> list[str]:
    """Estimators this installation can run, in the canonical order."""
    reg = _registry()
    return [e for e in ESTIMATORS if e in reg]


NEEDS_GRADIOMETER = {"ellipse_fit", "pf", "isam2", "batch"}


def run_flight(
    scenario: Scenario,
    flight_index: int,
    estimators: list[str],
    database=None,
) -> xr.Dataset:
    """Simulate one flight and evaluate the estimators on it.

    Parameters
    ----------
    scenario : Scenario
    flight_index : int
        Monte Carlo index (selects the random streams).
    estimators : list of str
        Names from :data:`gravfg.scenario.ESTIMATORS`.
    database : GravityDatabase, optional
        Required by every estimator but ``ins``.

    Returns
    -------
    xarray.Dataset
        Dimension ``time`` (1 Hz epochs, s). Per estimator ``e``: ``{e}_north_error_m``,
        ``{e}_east_error_m``, ``{e}_radial_error_m``, optionally ``{e}_nees`` and
        ``{e}_dgz_error_E``; attribute ``{e}_wall_s``. Also ``truth_dgz_E`` when a
        database is given.
    """
    reg = _registry()
    unknown = [e for e in estimators if e not in reg]
    if unknown:
        raise ValueError(f"estimators {unknown} are not available; expected some of {list(reg)}")
    need_grad = bool(NEEDS_GRADIOMETER & set(estimators))
    if need_grad and database is None:
        raise ValueError(
            f"estimators {sorted(NEEDS_GRADIOMETER & set(estimators))} need a database"
        )
    truth = trajectory.generate(scenario.route, scenario.ins)
    data = simulate(scenario, truth, flight_index, database=database, gradiometer=need_grad)
    rngs = flight_streams(scenario.seed, flight_index)
    t = truth.t
    ds = xr.Dataset(coords={"time": ("time", t, {"units": "s"})})
    ds.attrs["flight"] = flight_index
    if database is not None:
        tv = database.evaluate(truth.lla[:, 0], truth.lla[:, 1], truth.lla[:, 2])
        true_dgz = tv.dgz_dz
        ds["truth_dgz_E"] = ("time", true_dgz / 1e-9, {"units": "E"})
        ds["truth_layer"] = ("time", tv.layer.astype(np.int16))
        ds.attrs["layer_names"] = ",".join(database.layer_names)

    for name in estimators:
        t0 = time.perf_counter()
        est = reg[name](scenario, data, database, rngs.get(name, rngs["smoother"]))
        ds.attrs[f"{name}_wall_s"] = time.perf_counter() - t0
        idx = np.searchsorted(t, est.t)
        if est.lla is not None:
            err_ne = np.full((t.size, 2), np.nan)
            err_ne[idx] = ins.horizontal_error_ne(est.lla, truth.lla[idx])
            ds[f"{name}_north_error_m"] = ("time", err_ne[:, 0], {"units": "m"})
            ds[f"{name}_east_error_m"] = ("time", err_ne[:, 1], {"units": "m"})
            ds[f"{name}_radial_error_m"] = (
                "time",
                np.hypot(err_ne[:, 0], err_ne[:, 1]),
                {"units": "m"},
            )
            if est.cov_ne is not None:
                n = np.full(t.size, np.nan)
                n[idx] = metrics.nees(err_ne[idx], est.cov_ne)
                ds[f"{name}_nees"] = ("time", n, {"units": "1"})
                sd = np.full((t.size, 2), np.nan)
                sd[idx] = np.sqrt(np.stack([est.cov_ne[:, 0, 0], est.cov_ne[:, 1, 1]], -1))
                ds[f"{name}_sigma_north_m"] = ("time", sd[:, 0], {"units": "m"})
                ds[f"{name}_sigma_east_m"] = ("time", sd[:, 1], {"units": "m"})
        if est.dgz_dz is not None and database is not None:
            g = np.full(t.size, np.nan)
            g[idx] = (est.dgz_dz - true_dgz[idx]) / 1e-9
            ds[f"{name}_dgz_error_E"] = ("time", g, {"units": "E"})
        for key, val in est.extra.items():
            v = np.full(t.size, np.nan)
            v[idx] = val
            ds[f"{name}_{key}"] = ("time", v)
    return ds
