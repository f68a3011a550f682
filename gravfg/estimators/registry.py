"""The estimator registry: names, availability, the "needs a database" rule, and one runner.

One runner for every estimator (after MagNav.jl's ``eval_filt``): :func:`run_estimators` gives
each the flight's sensor data, the map and its own random stream, and times it.

Streams: each estimator gets a fresh copy of its own stream of
:func:`gravfg.streams.flight_streams` (``"pf"``, ``"mpf"``; the smoothers, and the estimators
that draw nothing, ``"smoother"``), so what one estimator draws never reaches another. The
smoothers also get the stream of their prior filter (``smoother.prior_source``) as
``filter_rng``: their priors are that filter's run, the same as the flight's PF (MPF) estimator,
which is run once per flight (:mod:`gravfg.estimators.smoother.priors`). No estimator's output
depends on which others run or in what order; only the wall time moves to whichever of them
runs the filter first.
"""

from __future__ import annotations

import copy
import inspect
import time
from collections.abc import Callable

from threadpoolctl import threadpool_limits

from gravfg.config import ESTIMATORS, Scenario
from gravfg.estimators.ellipse_fit import run_ellipse_fit
from gravfg.estimators.ins import run_ins
from gravfg.streams import flight_streams
from gravfg.types import Estimate, SensorData


def _registry() -> dict[str, Callable[..., Estimate]]:
    reg: dict[str, Callable[..., Estimate]] = {"ins": run_ins, "ellipse_fit": run_ellipse_fit}
    try:
        from gravfg.estimators.pf import run_pf

        reg["pf"] = run_pf
    except ImportError:
        pass
    try:
        from gravfg.estimators.mpf import run_mpf

        reg["mpf"] = run_mpf
    except ImportError:
        pass
    try:
        from gravfg.estimators.smoother import run_batch, run_isam2

        reg["isam2"] = run_isam2
        reg["batch"] = run_batch
    except ImportError:
        pass
    return reg


def available_estimators() -> list[str]:
    """Estimators this installation can run, in the canonical order."""
    reg = _registry()
    return [e for e in ESTIMATORS if e in reg]


#: The smoothers: they take their priors from the flight's ``smoother.prior_source`` filter.
SMOOTHERS = frozenset({"isam2", "batch"})


#: Estimators that read the gradiometer: their shots are simulated on, and matched against, the
#: gravity map, so each needs a database. Every estimator but the unaided INS.
NEEDS_MAP = frozenset({"ellipse_fit", "pf", "mpf", "isam2", "batch"})


def needs_map(estimators) -> bool:
    """Whether any of ``estimators`` needs the gravity database: the one rule, used everywhere."""
    return bool(NEEDS_MAP & set(estimators))


def check_estimators(estimators: list[str], database=None) -> None:
    """Raise ``ValueError`` if an estimator is unavailable or needs a missing database."""
    reg = _registry()
    unknown = [e for e in estimators if e not in reg]
    if unknown:
        raise ValueError(f"estimators {unknown} are not available; expected some of {list(reg)}")
    need = sorted(NEEDS_MAP & set(estimators))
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
        Select the estimators' random streams, :func:`gravfg.streams.flight_streams`
        (``seed`` defaults to ``scenario.seed``).
    progress : callable, optional
        ``progress(name, t_s)``: each estimator's start (``t_s = 0``) and, for estimators
        that accept a ``progress`` argument, the simulated time reached inside their loops
        (``progress(t_s, phase)`` from an estimator of several passes gives the stage
        ``"name:phase"``, e.g. ``"isam2:chain"``).

    Returns
    -------
    dict
        ``name -> (Estimate, wall-clock seconds)``, in the order run.
    """
    check_estimators(estimators, database)
    with threadpool_limits(limits=1, user_api="blas"):
        return _run(scenario, data, estimators, database, seed, flight_index, progress)


def _run(scenario, data, estimators, database, seed, flight_index, progress):
    # One BLAS thread: the estimators' products are small (a 20,000-particle cloud's weighted
    # mean, 15 x 15 covariances), where OpenBLAS's threads cost more than they save; with a
    # worker per core they also oversubscribe the machine, and spin. Measured: a cold-start
    # PF flight (1200 s, 20,000 particles) 33.3 s with the default threads beside another job,
    # 7.7 s with one.
    reg = _registry()
    rngs = flight_streams(scenario.seed if seed is None else seed, flight_index)
    # one filter run per flight for the PF (MPF) estimator and the smoothers' priors
    source = scenario.smoother.prior_source if SMOOTHERS & set(estimators) else None
    out: dict[str, tuple[Estimate, float]] = {}
    for name in estimators:
        fn = reg[name]
        kw = {}
        if name == source:
            from gravfg.estimators.smoother.priors import filter_estimate

            fn = filter_estimate
        if name in SMOOTHERS:
            kw["filter_rng"] = copy.deepcopy(rngs[source])
        if progress is not None:
            progress(name, 0.0)
            if _accepts_progress(fn):
                # an estimator of several passes (the smoothers: their PF, the IMU chain,
                # the solve) names the pass: the stage is then "name:phase"
                kw["progress"] = lambda t_s, phase=None, name=name: progress(
                    name if phase is None else f"{name}:{phase}", float(t_s)
                )
        rng = copy.deepcopy(rngs.get(name, rngs["smoother"]))
        t0 = time.perf_counter()
        est = fn(scenario, data, database, rng, **kw)
        out[name] = (est, time.perf_counter() - t0)
    return out


def _accepts_progress(fn: Callable) -> bool:
    try:
        return "progress" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
