"""One runner for every estimator, one evaluation for all (after MagNav.jl's ``eval_filt``).

:func:`run_flight` simulates one flight's sensors, runs the requested estimators on them (each
sees only :class:`~gravfg.sensors.SensorData` and the database) and compares each estimate with
the truth into one ``xarray.Dataset`` on the 1 Hz epoch axis. It is :func:`simulate_flight`
followed by :func:`evaluate_flight` (= :func:`run_estimators` + :func:`compare`); ``gravfg
simulate`` / ``gravfg smooth`` (:mod:`gravfg.logs`) run the same steps with a flight log in
between, which is why they reproduce ``gravfg run`` exactly.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import xarray as xr

from gravfg import ins, metrics, trajectory
from gravfg.scenario import ESTIMATORS, Scenario
from gravfg.sensors import SensorData, flight_streams, simulate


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
    from gravfg.gradiometer import fit_gradient

    dgz = fit_gradient(data.shots, scenario.gradiometer, scenario.ellipse_fit.window)
    return Estimate(t=np.asarray(data.shots.t, float), dgz_dz=dgz)


def _registry() -> dict[str, Callable[..., Estimate]]:
    reg: dict[str, Callable[..., Estimate]] = {"ins": run_ins, "ellipse_fit": run_ellipse_fit}
    try:
        from gravfg.pf import run_pf

        reg["pf"] = run_pf
    except ImportError:
        pass
    try:
        from gravfg.smoother import run_batch, run_isam2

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


def simulate_flight(
    scenario: Scenario,
    flight_index: int,
    database=None,
    *,
    gradiometer: bool = True,
) -> tuple[trajectory.Truth, SensorData]:
    """Simulate one flight: its truth and its sensor data (the producer of a flight log).

    Parameters
    ----------
    scenario : Scenario
    flight_index : int
        Monte Carlo index (selects the random streams).
    database : GravityDatabase, optional
        The navigation map; required when ``gradiometer`` is true. The gradiometer measures
        :func:`gravfg.maperror.truth_field` of it: the map itself unless ``[map_error]`` says
        otherwise.
    gradiometer : bool
        Simulate gradiometer shots.

    Returns
    -------
    truth : Truth
    data : SensorData
    """
    truth = trajectory.generate(scenario.route, scenario.ins)
    field = database
    if gradiometer and database is not None:
        from gravfg.maperror import truth_field

        field = truth_field(scenario, database, truth)
    data = simulate(scenario, truth, flight_index, database=field, gradiometer=gradiometer)
    return truth, data


def check_estimators(estimators: list[str], database=None) -> None:
    """Raise ``ValueError`` if an estimator is unavailable or needs a missing database."""
    reg = _registry()
    unknown = [e for e in estimators if e not in reg]
    if unknown:
        raise ValueError(f"estimators {unknown} are not available; expected some of {list(reg)}")
    need = sorted(NEEDS_GRADIOMETER & set(estimators))
    if need and database is None:
        raise ValueError(f"estimators {need} need a database")


def run_estimators(
    scenario: Scenario,
    data: SensorData,
    estimators: list[str],
    database=None,
    *,
    seed: int | None = None,
    flight_index: int = 0,
    progress: Callable[[str, float], None] | None = None,
) -> dict[str, tuple[Estimate, float]]:
    """Run estimators on one flight's sensor data (they see nothing else).

    Parameters
    ----------
    scenario : Scenario
        Estimator settings (and the sensor constants the estimators model).
    data : SensorData
    estimators : list of str
        Run in this order.
    database : GravityDatabase, optional
    seed, flight_index : int
        Select the estimators' random streams, :func:`gravfg.sensors.flight_streams`
        (``seed`` defaults to ``scenario.seed``).
    progress : callable, optional
        ``progress(name, t_s)``: each estimator's start (``t_s = 0``) and, for estimators
        that accept a ``progress`` argument, the simulated time reached inside their loops.

    Returns
    -------
    dict
        ``name -> (Estimate, wall-clock seconds)``, in the order run.
    """
    check_estimators(estimators, database)
    reg = _registry()
    rngs = flight_streams(scenario.seed if seed is None else seed, flight_index)
    out: dict[str, tuple[Estimate, float]] = {}
    for name in estimators:
        kw = {}
        if progress is not None:
            progress(name, 0.0)
            if _accepts_progress(reg[name]):
                kw["progress"] = lambda t_s, name=name: progress(name, float(t_s))
        t0 = time.perf_counter()
        est = reg[name](scenario, data, database, rngs.get(name, rngs["smoother"]), **kw)
        out[name] = (est, time.perf_counter() - t0)
    return out


def compare(
    t: np.ndarray,
    lla_true: np.ndarray,
    estimates: dict[str, tuple[Estimate, float]],
    database=None,
    flight_index: int = 0,
) -> xr.Dataset:
    """Compare estimates with the truth on the truth's 1 Hz epochs.

    Parameters
    ----------
    t : ndarray, shape (m,)
        Truth epochs, s.
    lla_true : ndarray, shape (m, 3)
        True position at ``t`` (rad, rad, m).
    estimates : dict
        From :func:`run_estimators`.
    database : GravityDatabase, optional
        Gives the true gradient (for gradient errors).
    flight_index : int
        Stored as the ``flight`` attribute.

    Returns
    -------
    xarray.Dataset
        As :func:`run_flight`.
    """
    ds = xr.Dataset(coords={"time": ("time", t, {"units": "s"})})
    ds.attrs["flight"] = flight_index
    if database is not None:
        tv = database.evaluate(lla_true[:, 0], lla_true[:, 1], lla_true[:, 2])
        true_dgz = tv.dgz_dz
        ds["truth_dgz_E"] = ("time", true_dgz / 1e-9, {"units": "E"})
        ds["truth_layer"] = ("time", tv.layer.astype(np.int16))
        ds.attrs["layer_names"] = ",".join(database.layer_names)

    for name, (est, wall) in estimates.items():
        ds.attrs[f"{name}_wall_s"] = wall
        idx = np.searchsorted(t, est.t)
        if est.lla is not None:
            _position_errors(ds, name, t, idx, est.lla, est.cov_ne, lla_true)
        x = est.extra
        if "filtered_lat" in x and "filtered_lon" in x and est.lla is not None:
            # the online smoother's causal (filtered) estimate, evaluated like an estimator
            lla_f = np.column_stack([x["filtered_lat"], x["filtered_lon"], est.lla[:, 2]])
            cov_f = None
            if all(f"filtered_cov_{c}" in x for c in ("nn", "ne", "ee")):
                cov_f = np.empty((lla_f.shape[0], 2, 2))
                cov_f[:, 0, 0], cov_f[:, 1, 1] = x["filtered_cov_nn"], x["filtered_cov_ee"]
                cov_f[:, 0, 1] = cov_f[:, 1, 0] = x["filtered_cov_ne"]
            _position_errors(ds, f"{name}_filtered", t, idx, lla_f, cov_f, lla_true)
        if est.dgz_dz is not None and database is not None:
            g = np.full(t.size, np.nan)
            g[idx] = (est.dgz_dz - true_dgz[idx]) / 1e-9
            ds[f"{name}_dgz_error_E"] = ("time", g, {"units": "E"})
        for key, val in est.extra.items():
            v = np.full(t.size, np.nan)
            v[idx] = val
            ds[f"{name}_{key}"] = ("time", v)
    return ds


def _position_errors(ds, name, t, idx, lla, cov_ne, lla_true) -> None:
    """Add ``{name}_north/east/radial_error_m`` (and NEES, sigmas when ``cov_ne``) to ``ds``."""
    err_ne = np.full((t.size, 2), np.nan)
    err_ne[idx] = ins.horizontal_error_ne(lla, lla_true[idx])
    ds[f"{name}_north_error_m"] = ("time", err_ne[:, 0], {"units": "m"})
    ds[f"{name}_east_error_m"] = ("time", err_ne[:, 1], {"units": "m"})
    ds[f"{name}_radial_error_m"] = ("time", np.hypot(err_ne[:, 0], err_ne[:, 1]), {"units": "m"})
    if cov_ne is None:
        return
    ok = np.isfinite(cov_ne).all(axis=(1, 2)) & np.isfinite(err_ne[idx]).all(axis=1)
    n = np.full(t.size, np.nan)
    n[idx[ok]] = metrics.nees(err_ne[idx[ok]], cov_ne[ok])
    ds[f"{name}_nees"] = ("time", n, {"units": "1"})
    sd = np.full((t.size, 2), np.nan)
    sd[idx] = np.sqrt(np.stack([cov_ne[:, 0, 0], cov_ne[:, 1, 1]], -1))
    ds[f"{name}_sigma_north_m"] = ("time", sd[:, 0], {"units": "m"})
    ds[f"{name}_sigma_east_m"] = ("time", sd[:, 1], {"units": "m"})


def _accepts_progress(fn: Callable) -> bool:
    try:
        return "progress" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def evaluate_flight(
    scenario: Scenario,
    data: SensorData,
    truth,
    estimators: list[str],
    database=None,
    *,
    seed: int | None = None,
    flight_index: int = 0,
) -> xr.Dataset:
    """Run the estimators on sensor data and compare them with a truth.

    Parameters
    ----------
    scenario, data, estimators, database, seed, flight_index
        As for :func:`run_estimators`.
    truth : object
        Anything with ``t`` (m,) epochs, s, and ``lla`` (m, 3) (e.g. :class:`Truth`).

    Returns
    -------
    xarray.Dataset
        As :func:`run_flight`.
    """
    est = run_estimators(scenario, data, estimators, database, seed=seed, flight_index=flight_index)
    return compare(np.asarray(truth.t), np.asarray(truth.lla), est, database, flight_index)


def run_flight(
    scenario: Scenario,
    flight_index: int,
    estimators: list[str],
    database=None,
    *,
    progress: Callable[[str, float], None] | None = None,
) -> xr.Dataset:
    """Simulate one flight and evaluate the estimators on it.

    Equivalent to :func:`simulate_flight` then :func:`evaluate_flight`; ``gravfg simulate``
    then ``gravfg smooth`` go through the same two steps with a log file in between.

    Parameters
    ----------
    scenario : Scenario
    flight_index : int
        Monte Carlo index (selects the random streams).
    estimators : list of str
        Names from :data:`gravfg.scenario.ESTIMATORS`.
    database : GravityDatabase, optional
        Required by every estimator but ``ins``.
    progress : callable, optional
        ``progress(stage, t_s)``: called with the simulated time ``t_s`` (s) reached in each
        stage (``"sensors"``, then each estimator; ``0`` when it starts) and ``("done",
        duration)`` at the end. Estimators that accept a ``progress`` argument report
        from inside their loops too.

    Returns
    -------
    xarray.Dataset
        Dimension ``time`` (1 Hz epochs, s). Per estimator ``e``: ``{e}_north_error_m``,
        ``{e}_east_error_m``, ``{e}_radial_error_m``, optionally ``{e}_nees`` and
        ``{e}_dgz_error_E``; attribute ``{e}_wall_s``. Also ``truth_dgz_E`` when a
        database is given.
    """
    check_estimators(estimators, database)
    need_grad = bool(NEEDS_GRADIOMETER & set(estimators))
    if progress is not None:
        progress("sensors", 0.0)
    truth, data = simulate_flight(scenario, flight_index, database, gradiometer=need_grad)
    if progress is None:
        return evaluate_flight(
            scenario, data, truth, estimators, database, flight_index=flight_index
        )
    est = run_estimators(
        scenario, data, estimators, database, flight_index=flight_index, progress=progress
    )
    ds = compare(np.asarray(truth.t), np.asarray(truth.lla), est, database, flight_index)
    progress("done", float(truth.t[-1]))
    return ds
