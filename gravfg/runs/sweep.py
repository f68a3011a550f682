"""Parameter sweeps as one resumable job (the paper's Figures 4 and 5).

A sweep is the Cartesian product of ``--set section.key=v1,v2,...`` lists. Each point is an
ordinary Monte Carlo run in ``DIR/points/<label>/`` (so it resumes like ``gravfg run``), with the
same seed and flight indices at every point: the flights' truth, IMU and altimeter draws are
shared across points (they come from their own random streams, see :mod:`gravfg.sim.sensors`).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from gravfg.config import Scenario, ScenarioError, parse_value
from gravfg.report.sweep import write_sweep_report
from gravfg.runs import montecarlo, outputs, store


def parse_sweep(items: list[str], fixed: dict | None = None) -> dict[str, list]:
    """Parse ``section.key=v1,v2,...`` (TOML values, comma separated) into ordered lists.

    A key swept twice, or both swept and in ``fixed`` (the parsed ``--fix`` overrides), is
    refused: which value wins would be a silent choice.
    """
    grid: dict[str, list] = {}
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected section.key=v1,v2,...")
        key, raw = item.split("=", 1)
        key = key.strip()
        if len(key.split(".")) != 2 or not all(key.split(".")):
            raise ScenarioError(f"--set {item!r}: expected section.key=v1,v2,...")
        parts = [p.strip() for p in raw.split(",")]
        if not parts or any(p == "" for p in parts):
            raise ScenarioError(f"--set {item!r}: empty value in the list")
        if key in grid:
            raise ScenarioError(
                f"--set {item!r}: {key} is swept twice (also --set {key}="
                f"{','.join(map(str, grid[key]))}); give one --set {key}=v1,v2,... with every "
                "value"
            )
        grid[key] = [parse_value(p, f"--set {item!r}") for p in parts]
    if not grid:
        raise ScenarioError("gravfg sweep: give at least one --set section.key=v1,v2,...")
    for key in fixed or {}:
        if key in grid:
            raise ScenarioError(
                f"--fix {key}={fixed[key]!r}: {key} is also swept (--set {key}="
                f"{','.join(map(str, grid[key]))}); either sweep it or fix it, not both"
            )
    return grid


def grid_points(grid: dict[str, list]) -> list[dict]:
    """Every point of a sweep grid (``{"section.key": [v1, v2, ...]}``) as overrides."""
    keys = list(grid)
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*grid.values())]


def _label(point: dict) -> str:
    return "__".join(f"{k}={v}" for k, v in point.items()).replace("/", "_")


def run_sweep(
    scenario: Scenario,
    grid: dict[str, list],
    flights: int,
    estimators: list[str],
    out: str | Path,
    *,
    workers: int | None = None,
    progress: bool | None = None,
    log=None,
    executor=None,
) -> dict:
    """Run every point of the sweep; returns and writes ``DIR/sweep.json``.

    Each point's entry holds, per estimator, the route-averaged mean radial error of each
    flight and their mean and standard deviation over flights (the paper's error bars).
    ``executor`` (:func:`gravfg.runs.executors.make_executor`) serves every point, so its workers
    start, and load the database, once for the whole sweep.
    """
    out = Path(out)
    store.refuse_foreign_dir(out, "sweep")  # a run's or a smoothing's directory
    points = grid_points(grid)
    for p in points:  # validate every point before computing anything
        scenario.with_overrides(p)
    rows = []
    for n, p in enumerate(points):
        s = scenario.with_overrides(p)
        if log:
            log(f"sweep point {n + 1}/{len(points)}: {p}")
        point_dir = out / "points" / _label(p)
        montecarlo.run(
            s,
            flights,
            estimators,
            point_dir,
            workers=workers,
            progress=progress,
            log=log,
            executor=executor,
            # the point's summary.json is written while its lock is held
            finish=lambda res, p=p, s=s, d=point_dir: rows.append(_row(p, s, res, estimators, d)),
        )
    summary = {"scenario": scenario.name, "flights": flights, "grid": grid, "points": rows}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, estimators)
    return summary


def _row(point: dict, s: Scenario, res, estimators: list[str], point_dir: Path) -> dict:
    """One point's entry of sweep.json from its combined results.

    Writes the point's own ``summary.json`` (the schema of ``gravfg run``, bound included);
    the row carries its ``bound_m``.
    """
    row: dict = {"point": point, "estimators": {}}
    summary, _ = outputs.analyse(res, s, estimators, outputs.map_database(s, estimators))
    store.write_text_atomic(point_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    with res:
        for e in estimators:
            key = f"{e}_radial_error_m"
            if key not in res:
                continue
            per_flight = np.nanmean(res[key].values, axis=1)
            row["estimators"][e] = {
                "route_mean_m": per_flight.tolist(),
                "mean": float(per_flight.mean()),
                "std": float(per_flight.std()),
            }
    if "bound_m" in summary:
        row["bound_m"] = summary["bound_m"]
    return row


def rebuild(out: str | Path) -> dict:
    """Rebuild ``sweep.json`` and the sweep report from the points' flight files."""
    from gravfg.config import from_dict

    out = Path(out)
    old = json.loads((out / "sweep.json").read_text())
    rows = []
    for r in old["points"]:
        d = out / "points" / _label(r["point"])
        meta = json.loads((d / "run.json").read_text())
        s = from_dict(meta["scenario"], str(d / "run.json"))
        est = list(meta["estimators"])
        res = store.combine(d, old["flights"])
        rows.append(_row(r["point"], s, res, est, d))
    summary = {**old, "points": rows}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, est)
    return summary
