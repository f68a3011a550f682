"""What every run writes after its flights: ``summary.json`` with the bound, and the report.

The one place where ``gravfg run``, ``gravfg report``, ``gravfg smooth`` and every sweep point
turn combined results into outputs, so all of them write one summary schema: the statistics of
:func:`gravfg.analysis.summary.summarise` and, whenever an estimator used the map, the
posterior Cramér-Rao bound (``bound_m``) and each estimator's RMS as a multiple of it. The
report is then drawn from these values; it computes nothing itself.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import xarray as xr

from gravfg.analysis import diagnostics, information
from gravfg.analysis.bound import route_bound
from gravfg.analysis.summary import summarise
from gravfg.config import Scenario
from gravfg.estimators.registry import needs_map


def run_bound(scenario: Scenario, estimators: list[str], database, truth) -> dict | None:
    """The bound a run is measured against, or None when no estimator used the map.

    The filtering and smoothing bounds always; the fixed-lag bound at ``smoother.lag_s`` too
    when the online smoother ran (the reference of its lag-smoothed output). A truth without
    velocity (a log's) has no bound: its error model needs the velocity along the route.
    """
    if not needs_map(estimators) or database is None:
        return None
    if getattr(truth, "v_n", None) is None:
        return None
    lag = scenario.smoother.lag_s if "isam2" in estimators else None
    return route_bound(scenario, truth, database, lag_s=lag)


def map_database(scenario: Scenario, estimators: list[str]):
    """The scenario's navigation map when an estimator uses it, else None."""
    if not needs_map(estimators):
        return None
    from gravfg.maps import GravityDatabase

    return GravityDatabase.from_config(scenario.map, base_dir=Path(scenario.source).parent)


def _route_truth(scenario: Scenario, truth):
    """The route flown: ``truth`` when given (a log's), else the scenario's (cached)."""
    if truth is not None:
        return truth
    from gravfg.sim.trajectory import generate

    return generate(scenario.route, scenario.ins)


def analyse(
    results: xr.Dataset,
    scenario: Scenario,
    estimators: list[str],
    database=None,
    truth=None,
    *,
    requested: int | None = None,
) -> tuple[dict, dict | None]:
    """``summary.json`` of combined results and the bound behind its ``bound_m``.

    Parameters
    ----------
    results : xarray.Dataset
        Combined flights (dimensions ``flight``, ``time``).
    scenario : Scenario
    estimators : list of str
    database : GravityDatabase, optional
        The navigation map (needed for the bound).
    truth : Truth or LogTruth, optional
        The route flown; default: the scenario's.
    requested : int, optional
        Flights ``0..requested-1`` were asked for: those not in ``results`` are listed as
        ``missing_flights`` (see :func:`gravfg.analysis.summary.summarise`).

    Returns
    -------
    summary : dict
    bound : dict or None
        :func:`gravfg.analysis.bound.route_bound` of the run, None without a map.
    """
    uses_map = needs_map(estimators)
    bound = None
    if uses_map and database is not None:
        bound = run_bound(scenario, estimators, database, _route_truth(scenario, truth))
    summary = summarise(
        results, scenario, estimators, bound=bound, uses_map=uses_map, requested=requested
    )
    return summary, bound


def write_report(
    out: str | Path,
    results: xr.Dataset,
    scenario: Scenario,
    estimators: list[str],
    summary: dict,
    bound: dict | None,
    database=None,
    truth=None,
    *,
    map_figures: bool = True,
) -> Path:
    """Write ``report.md`` with its figures into ``out`` from an :func:`analyse`d run.

    The land track, the map's information profile and the paper's Figure 2 are computed here
    when a map is in use (``map_figures=False`` leaves Figure 2 out); the report draws them,
    beside the figures of the results and of ``summary`` (``figures/radial_error.png``, ...,
    ``figures/calibration.png``: each covariance's observed against nominal coverage).
    """
    from gravfg.report.markdown import write_report as draw

    out = Path(out)
    if truth is None:
        land = diagnostics.land_along_scenario_route(scenario.route, scenario.ins)
    else:
        land = diagnostics.land_along_route(truth.lla)
    figs, profile = [], None
    if database is not None and needs_map(estimators):
        profile = information.map_information_profile(_route_truth(scenario, truth), database)
        if map_figures:
            from gravfg.report.maps import figure2

            figs = figure2(scenario, database, out / "figures")
    return draw(
        out,
        results,
        summary,
        scenario,
        estimators,
        land=land,
        map_figures=figs,
        bound=bound,
        profile=profile,
        fit_lag=diagnostics.ellipse_fit_lag(results),
    )


def write_outputs(
    out: str | Path,
    results: xr.Dataset,
    scenario: Scenario,
    estimators: list[str],
    database=None,
    truth=None,
    *,
    requested: int | None = None,
) -> tuple[dict, Path]:
    """:func:`analyse`, then :func:`write_report`: returns the summary and the report's path.

    The caller writes ``summary.json`` (atomically, next to its own stamp).
    """
    summary, bound = analyse(results, scenario, estimators, database, truth, requested=requested)
    return summary, write_report(
        out, results, scenario, estimators, summary, bound, database, truth
    )


def rebuild_run(out: str | Path, log: Callable[[str], None] | None = None):
    """``gravfg report`` of a run directory: its outputs rebuilt from every usable flight file.

    Every flight file on disk is checked as a resumed ``gravfg run`` checks it
    (:func:`gravfg.runs.montecarlo.held_flights`); the good ones are summarised, gaps or not,
    and ``summary.json`` lists them (``flight_indices``) and the run's flights that are absent
    or refused (``missing_flights``). ``log`` receives one line per refused file and why. No
    flight is computed, moved or deleted.

    Returns
    -------
    summary : dict
    report : Path
    held : HeldFlights
        The flights used and refused.

    Raises
    ------
    RunDirError
        No ``run.json``, a corrupt one, or no usable flight file.
    """
    import json

    from gravfg.runs import montecarlo, store

    out = Path(out)
    with store._lock(out):  # no run writes into the directory meanwhile
        held = montecarlo.held_flights(out)
        for i in sorted(held.refused):
            if log:
                log(f"{out}: flight {i} left out: {held.refused[i]}")
        if not held.indices:
            refused = f" ({len(held.refused)} refused, above)" if held.refused else ""
            raise store.RunDirError(
                f"{out / 'flights'}: no usable flight file{refused}; run the gravfg run "
                "command that made this directory again to compute its flights"
            )
        s, est = held.scenario, held.estimators
        results = store.combine(out, held.indices, held.checksums)
        with results:
            summary, rep = write_outputs(
                out, results, s, est, map_database(s, est), requested=held.asked
            )
        (out / store.OUTPUTS_STAMP).unlink(missing_ok=True)
        store.write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary, rep, held
