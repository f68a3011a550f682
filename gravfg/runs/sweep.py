"""Parameter sweeps as one resumable job (the paper's Figures 4 and 5, the map design chart).

A sweep is the Cartesian product of ``--set section.key=v1,v2,...`` lists. Each point is an
ordinary Monte Carlo run in ``DIR/points/<label>/`` (so it resumes like ``gravfg run``), with the
same seed and flight indices at every point: the flights' truth, IMU and altimeter draws are
shared across points (they come from their own random streams, see :mod:`gravfg.sim.sensors`).

Paired keys: ``--set a.x+b.y=v1,v2,...`` (keys joined by :data:`PAIR`) is one axis of the grid
along which every key of the pair takes the same value at each point, e.g. the world's map
error and what the map states about itself, swept together (the map-accuracy design chart)::

    gravfg sweep liverpool_toulouse_realistic \
        --set map_error.amplitude_E+map.stated_rms_E=0.25,0.5,1,2,4 \
        --fix map_error.kind=random_field

A point's label (its directory), its ``point`` in ``sweep.json`` and the figures name the axis
by its first key (``map_error.amplitude_E=0.25``); its ``overrides`` hold every key. A key may
be on one axis only, and not also in ``--fix``. Unpaired sweeps keep their labels (``a.x=v``),
so their directories resume.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gravfg.config import Scenario, ScenarioError, parse_value
from gravfg.report.sweep import write_sweep_report
from gravfg.runs import montecarlo, outputs, store

#: Joins the keys of a paired axis: ``--set a.x+b.y=v1,v2`` sets both to each value.
PAIR = "+"


def axis_keys(axis: str) -> list[str]:
    """The scenario keys of a grid axis: ``"a.x+b.y"`` -> ``["a.x", "b.y"]``."""
    return axis.split(PAIR)


def axis_name(axis: str) -> str:
    """The name of a grid axis in labels and figures: its first key."""
    return axis_keys(axis)[0]


def parse_sweep(items: list[str], fixed: dict | None = None) -> dict[str, list]:
    """Parse ``section.key=v1,v2,...`` (TOML values, comma separated) into ordered lists.

    Parameters
    ----------
    items : list of str
        The ``--set`` options. ``a.x+b.y=v1,v2`` is a paired axis: both keys take each value.
    fixed : dict, optional
        The parsed ``--fix`` overrides.

    Returns
    -------
    dict
        Axis (``"section.key"`` or ``"a.x+b.y"``) -> values, in the order given.

    Raises
    ------
    ScenarioError
        A malformed item; a key swept twice (alone or in a pair: on two axes, or twice in one
        pair); a key both swept and in ``fixed``: which value wins would be a silent choice.
    """
    grid: dict[str, list] = {}
    owner: dict[str, str] = {}  # scenario key -> the axis it is on
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected section.key=v1,v2,...")
        axis, raw = item.split("=", 1)
        keys = [k.strip() for k in axis.split(PAIR)]
        for key in keys:
            if len(key.split(".")) != 2 or not all(key.split(".")):
                raise ScenarioError(
                    f"--set {item!r}: expected section.key=v1,v2,... (or paired keys "
                    f"section.key{PAIR}section.key=v1,v2,...); {key!r} is not section.key"
                )
        axis = PAIR.join(keys)
        parts = [p.strip() for p in raw.split(",")]
        if not parts or any(p == "" for p in parts):
            raise ScenarioError(f"--set {item!r}: empty value in the list")
        for n, key in enumerate(keys):
            if key in keys[:n]:
                raise ScenarioError(
                    f"--set {item!r}: {key} is paired with itself; give each key of a pair once"
                )
            if key in owner:
                other = owner[key]
                again = f"--set {other}={','.join(map(str, grid[other]))}"
                if key == other:
                    raise ScenarioError(
                        f"--set {item!r}: {key} is swept twice (also {again}); give one "
                        f"--set {key}=v1,v2,... with every value"
                    )
                raise ScenarioError(
                    f"--set {item!r}: {key} is swept twice: here and in {again}; a key may be "
                    f"on one axis only (paired with '{PAIR}' or alone)"
                )
        values = [parse_value(p, f"--set {item!r}") for p in parts]
        grid[axis] = values
        owner.update(dict.fromkeys(keys, axis))
    if not grid:
        raise ScenarioError("gravfg sweep: give at least one --set section.key=v1,v2,...")
    for key in fixed or {}:
        if key in owner:
            axis = owner[key]
            raise ScenarioError(
                f"--fix {key}={fixed[key]!r}: {key} is also swept (--set {axis}="
                f"{','.join(map(str, grid[axis]))}); either sweep it or fix it, not both"
            )
    return grid


def grid_points(grid: dict[str, list]) -> list[dict]:
    """Every point of a sweep grid as the overrides it flies, every key of a pair set.

    ``{"a.x+b.y": [1, 2], "c.z": [3]}`` -> ``[{"a.x": 1, "b.y": 1, "c.z": 3}, ...]``.
    """
    out = []
    for vals in itertools.product(*grid.values()):
        point: dict = {}
        for axis, v in zip(grid, vals, strict=True):
            point.update(dict.fromkeys(axis_keys(axis), v))
        out.append(point)
    return out


def grid_labels(grid: dict[str, list]) -> list[dict]:
    """Every point of a sweep grid by its axes' names (:func:`axis_name`), as labelled.

    The same order as :func:`grid_points`; for an unpaired grid the two are equal.
    """
    names = [axis_name(a) for a in grid]
    return [dict(zip(names, vals, strict=True)) for vals in itertools.product(*grid.values())]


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
    store.refuse_user_files(out, "sweep")  # the user's own report.md, figures
    _refuse_other_sweep(out, grid, scenario.name)
    points = grid_points(grid)
    labels = grid_labels(grid)
    for p, lab in zip(points, labels, strict=True):  # every point checked before any flight
        montecarlo.check_resumable(
            scenario.with_overrides(p), estimators, out / "points" / _label(lab), "sweep"
        )
    rows = []
    for n, (p, lab) in enumerate(zip(points, labels, strict=True)):
        s = scenario.with_overrides(p)
        if log:
            log(f"sweep point {n + 1}/{len(points)}: {p}")
        point_dir = out / "points" / _label(lab)
        montecarlo.run(
            s,
            flights,
            estimators,
            point_dir,
            workers=workers,
            progress=progress,
            log=log,
            executor=executor,
            command="sweep",
            # the point's summary.json is written while its lock is held
            finish=lambda res, p=p, lab=lab, s=s, d=point_dir: rows.append(
                _row(lab, s, res, estimators, d, p)
            ),
        )
    summary = {"scenario": scenario.name, "flights": flights, "grid": grid, "points": rows}
    store.write_text_atomic(out / "sweep.json", json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, estimators)
    return summary


def _refuse_other_sweep(out: Path, grid: dict[str, list], name: str) -> None:
    """Refuse a directory holding a sweep over other keys.

    Its ``sweep.json``, report and figures would be replaced by this one's. The same keys with
    other values are the same sweep extended (its points are reused), and go on.
    """
    path = out / "sweep.json"
    if not path.is_file():
        return
    held = list(_read_sweep(path)["grid"])
    if held != list(grid):
        raise store.RunDirError(
            f"{out}: holds a sweep over {', '.join(held)}, whose sweep.json, report.md and "
            f"figures this sweep over {', '.join(grid)} would replace: give it its own --out "
            f"DIR (the default, runs/{default_dir_name(name, grid)}, names the swept keys)"
        )


def default_dir_name(scenario_name: str, grid: dict[str, list]) -> str:
    """The default directory of a sweep: ``<scenario>_sweep_<key>[_<key>...]``.

    The last parts of the keys swept over more than one value (of every key when none is), so
    that sweeps over different keys of one scenario (the paper's Figures 4 and 5) keep their
    own directories.
    """
    swept = [key for key, values in grid.items() if len(values) > 1] or list(grid)
    keys = [part.rsplit(".", 1)[-1] for key in swept for part in key.split("+")]
    return f"{scenario_name}_sweep_" + "_".join(keys)


def _row(
    point: dict,
    s: Scenario,
    res,
    estimators: list[str],
    point_dir: Path,
    overrides: dict | None = None,
    *,
    requested: int | None = None,
) -> dict:
    """One point's entry of sweep.json from its combined results.

    ``point``: by the axes' names (the label); ``overrides``: every key flown, recorded when
    it differs (a paired axis). Writes the point's own ``summary.json`` (the schema of
    ``gravfg run``, bound included); the row carries its ``bound_m`` and the point's flights
    that ``res`` lacks of ``0..requested-1`` (``missing_flights``).
    """
    row: dict = {"point": point, "estimators": {}}
    if overrides is not None and overrides != point:
        row["overrides"] = overrides
    db = outputs.map_database(s, estimators)
    summary, _ = outputs.analyse(res, s, estimators, db, requested=requested)
    row["missing_flights"] = summary["missing_flights"]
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
            # its consistency beside its error: the mean NEES over every epoch of every flight
            # (2 for a consistent horizontal covariance) and its 95 % ellipses' coverage
            st = summary["estimators"][e] if e in summary["estimators"] else {}
            if "nees_mean" in st:
                row["estimators"][e]["nees_mean"] = st["nees_mean"]
                row["estimators"][e]["coverage_95"] = st["coverage"]["0.95"]
    if "bound_m" in summary:
        row["bound_m"] = summary["bound_m"]
    return row


def rebuild(out: str | Path, log: Callable[[str], None] | None = None) -> dict:
    """Rebuild ``sweep.json`` and the sweep report from the points' flight files.

    Each point takes the flight files a resumed run would keep
    (:func:`gravfg.runs.montecarlo.held_flights`): ``log`` receives a line for every file
    left out and why, and the point's row lists the flights it lacks (``missing_flights``).
    A point without a usable flight keeps its place in the table, empty.
    """
    out = Path(out)
    old = _read_sweep(out / "sweep.json")
    rows = []
    est: list[str] = []
    for r in old["points"]:
        d = out / "points" / _label(r["point"])
        if not (d / "run.json").is_file():
            if log:
                log(f"{d}: no run.json (the point was not run): its row is empty")
            rows.append(_empty_row(r, list(range(old["flights"]))))
            continue
        with store._lock(d):  # no run writes into the point meanwhile
            held = montecarlo.held_flights(d)
            for i in sorted(held.refused):
                if log:
                    log(f"{d}: flight {i} left out: {held.refused[i]}")
            est = est or held.estimators
            asked = max(old["flights"], held.asked)
            if not held.indices:
                rows.append(_empty_row(r, list(range(asked))))
                continue
            res = store.combine(d, held.indices, held.checksums)
            rows.append(
                _row(
                    r["point"],
                    held.scenario,
                    res,
                    held.estimators,
                    d,
                    r.get("overrides"),
                    requested=asked,
                )  # fmt: skip
            )
    missing = {_label(r["point"]): r["missing_flights"] for r in rows if r["missing_flights"]}
    if missing and log:
        log(
            f"{out}: points with missing or refused flights: "
            + "; ".join(f"{k}: {v}" for k, v in missing.items())
            + " (sweep.json lists them); run the same gravfg sweep command again to compute them"
        )
    summary = {**old, "points": rows}
    store.write_text_atomic(out / "sweep.json", json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, est)
    return summary


def _empty_row(old_row: dict, missing: list[int]) -> dict:
    row = {"point": old_row["point"], "estimators": {}, "missing_flights": missing}
    if "overrides" in old_row:
        row["overrides"] = old_row["overrides"]
    return row


def _read_sweep(path: Path) -> dict:
    """A sweep directory's ``sweep.json``; a corrupt one is refused, with the remedy."""
    old, problem = store.json_object_problem(path, ("flights", "grid", "points"))
    if problem is None and not (
        isinstance(old["points"], list)
        and all(isinstance(r, dict) and isinstance(r.get("point"), dict) for r in old["points"])
        and isinstance(old["flights"], int)
        and isinstance(old["grid"], dict)
    ):
        problem = "has points, flights or grid of the wrong type"
    if problem is None:
        return old
    raise store.RunDirError(
        f"{path}: corrupt: it {problem}. The points under {path.parent / 'points'} are not "
        "touched: run the gravfg sweep command that made this directory again (the same "
        "scenario, --set, --fix, --flights and --estimators) to rewrite it; no finished flight "
        "is recomputed"
    )
