"""The damage of each realistic error source: one resumable Monte Carlo per source, on record.

``gravfg sensitivity REALISTIC --baseline SCENARIO`` compares two scenarios that differ only in
error sources. The rows are ``paper`` (the baseline), one row per source of :data:`SOURCES`
(the baseline plus only that source's keys as the realistic scenario has them) and ``all`` (the
realistic scenario). A row is the baseline with overrides: the difference between the two
scenarios restricted to the source's keys. A source whose keys do not differ is "same as
paper" and is not run; any difference outside every source is refused, naming the keys (the
rows would not isolate the sources otherwise).

Each (row, estimator) is an ordinary Monte Carlo run in ``DIR/rows/<row>/<estimator>/``
(:func:`gravfg.runs.montecarlo.run`: atomic flight files, resumable, refused when it holds
another scenario). One directory per estimator, because every estimator has its own random
stream (:mod:`gravfg.streams`): an estimator's flights do not depend on which others ran, so
adding an estimator later, or flying iSAM2 (~80 s a flight) on fewer flights than the others,
recomputes nothing that is finished. Every row has the same seed and flight indices, so the
flights of two rows share the draws of every source they have in common.

Per row and estimator (``isam2`` also ``isam2_filtered``) ``DIR/sensitivity.json`` holds the
RMS radial error, the mean NEES and the fraction of epochs outside the estimator's own 99 %
ellipse (:func:`gravfg.analysis.summary.estimator_statistics`); the report
(:mod:`gravfg.report.sensitivity`) draws them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scipy import stats

from gravfg._version import __version__
from gravfg.analysis.summary import estimator_statistics
from gravfg.config import Scenario, ScenarioError
from gravfg.report.sensitivity import write_sensitivity_report
from gravfg.runs import montecarlo, store

#: Each error source and the scenario keys (``section.key``) or whole sections it consists of.
#: Defined once: the rows, the refusal of unclassified differences and the report follow it.
SOURCES: dict[str, tuple[str, ...]] = {
    "alignment": ("alignment",),
    "altimeter": ("altimeter",),
    "imu_gravity": ("world.imu_gravity",),
    "map": ("map_error",),
    "attitude": ("world.attitude",),
}

#: Keys that may differ between the two scenarios without being an error source: what the
#: scenario is called and the ``[montecarlo]`` defaults (flights and estimators are given on
#: the command line and are not part of a run's identity).
IGNORED: tuple[str, ...] = ("name", "description", "montecarlo")

#: Probability content of the ellipse the "% outside" column counts against.
LEVEL = 0.99

#: The file a sensitivity directory is recognised by (``gravfg report DIR``).
SUMMARY = "sensitivity.json"


@dataclass(frozen=True)
class Row:
    """One row of the table: a name, its overrides of the baseline, and whether it runs.

    ``same_as`` names an earlier row with the very same overrides (``"paper"`` for a source
    whose keys do not differ): the row is not run and the report says so.
    """

    name: str
    overrides: dict[str, Any] = field(default_factory=dict)
    same_as: str | None = None


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _member(key: str, members: tuple[str, ...]) -> bool:
    return any(key == m or key.startswith(m + ".") for m in members)


def scenario_diff(baseline: Scenario, realistic: Scenario) -> dict[str, Any]:
    """``{"section.key": realistic value}`` for every key where the two scenarios differ.

    Every value counts, defaults included (:meth:`Scenario.to_dict`), except :data:`IGNORED`.
    """
    a, b = _flat(baseline.to_dict()), _flat(realistic.to_dict())
    keys = [k for k in dict.fromkeys([*a, *b]) if not _member(k, IGNORED)]
    return {k: b.get(k) for k in keys if a.get(k) != b.get(k)}


def build_rows(
    baseline: Scenario,
    realistic: Scenario,
    sources: dict[str, tuple[str, ...]] | None = None,
) -> list[Row]:
    """The rows: ``paper``, one per source, ``all``; every row validated.

    Parameters
    ----------
    baseline, realistic : Scenario
        The paper's scenario and the realistic one (``--set`` already applied to both).
    sources : dict, optional
        Source name -> keys or sections (default :data:`SOURCES`).

    Returns
    -------
    list of Row

    Raises
    ------
    ScenarioError
        The scenarios differ outside every source (each such key is named with both values),
        or a row's overrides give an invalid scenario.
    """
    sources = SOURCES if sources is None else sources
    diff = scenario_diff(baseline, realistic)
    a = _flat(baseline.to_dict())
    stray = [k for k in diff if not any(_member(k, m) for m in sources.values())]
    if stray:
        shown = "; ".join(f"{k}: {a.get(k)!r} -> {diff[k]!r}" for k in stray)
        raise ScenarioError(
            f"{realistic.source} differs from {baseline.source} outside every error source "
            f"({shown}); the rows would not isolate the sources: make these keys equal in "
            f"both scenarios (or --set them) (sources: "
            + ", ".join(f"{n} = {list(m)}" for n, m in sources.items())
            + ")"
        )
    rows = [Row("paper")]
    for name, members in [*sources.items(), ("all", ("",))]:
        ov = {k: v for k, v in diff.items() if name == "all" or _member(k, members)}
        same = next((r.name for r in rows if r.same_as is None and r.overrides == ov), None)
        rows.append(Row(name, ov, same))
    for r in rows:
        if r.same_as is None:
            row_scenario(baseline, r)  # refuse an invalid row before any flight
    return rows


def row_scenario(baseline: Scenario, row: Row) -> Scenario:
    """The scenario a row flies: the baseline with the row's overrides."""
    try:
        return baseline.with_overrides(row.overrides)
    except ScenarioError as exc:
        raise ScenarioError(f"sensitivity row {row.name!r}: {exc}") from None


def row_dir(out: str | Path, row: str, estimator: str) -> Path:
    """The Monte Carlo directory of one row and estimator."""
    return Path(out) / "rows" / row / estimator


def outputs_of(estimator: str) -> list[str]:
    """The evaluated outputs of an estimator: iSAM2 has its filtered one too."""
    return [estimator, f"{estimator}_filtered"] if estimator == "isam2" else [estimator]


def cell(results, name: str) -> dict | None:
    """One cell: RMS radial error, mean NEES and fraction outside the 99 % ellipse.

    From :func:`gravfg.analysis.summary.estimator_statistics` (the summary's own figures):
    ``flights``, ``rms_m``, ``nees_mean`` and ``fraction_outside`` (None where the estimator
    reports no covariance, e.g. the INS); None when the output has no position (the ellipse
    fit).
    """
    st = estimator_statistics(results, name)
    if st is None:
        return None

    def finite(v) -> float | None:
        return None if v is None or not math.isfinite(v) else float(v)

    return {
        "flights": int(results.sizes["flight"]),
        "rms_m": finite(st["radial_error_m"]["rms"]),
        "nees_mean": finite(st.get("nees_mean")),
        "fraction_outside": finite(st.get("fraction_outside_99")),
    }


def _cells(results, estimator: str) -> dict[str, dict]:
    with results:
        out = {n: cell(results, n) for n in outputs_of(estimator)}
    return {n: c for n, c in out.items() if c is not None}


def _plan(
    baseline: Scenario,
    realistic: Scenario,
    rows: list[Row],
    flights: dict[str, int],
    overrides: dict,
    command: str,
) -> dict:
    return {
        "gravfg_version": __version__,
        "command": command,
        "realistic": realistic.name,
        "baseline": baseline.name,
        # the baseline as flown (--set applied): `gravfg report` rebuilds the rows from it
        "baseline_scenario": baseline.to_dict(),
        "sources": {n: list(m) for n, m in SOURCES.items()},
        "overrides": dict(overrides),
        "estimators": list(flights),
        "flights": dict(flights),
        "level": LEVEL,
        "nees_threshold": float(stats.chi2.ppf(LEVEL, 2)),
        "rows": [
            {"row": r.name, "overrides": r.overrides, "same_as": r.same_as, "cells": {}}
            for r in rows
        ],
    }


def _write(out: Path, summary: dict) -> None:
    store.write_text_atomic(out / SUMMARY, json.dumps(summary, indent=1, default=str) + "\n")
    write_sensitivity_report(out, summary)


def run_sensitivity(
    baseline: Scenario,
    realistic: Scenario,
    flights: dict[str, int],
    out: str | Path,
    *,
    overrides: dict | None = None,
    command: str = "",
    workers: int | None = None,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
    executor=None,
) -> dict:
    """Run (or resume) every row and estimator; returns and writes ``DIR/sensitivity.json``.

    Parameters
    ----------
    baseline, realistic : Scenario
        ``--set`` already applied to both.
    flights : dict
        Estimator -> number of flights (in the order of the table's columns).
    out : path
        The sensitivity directory.
    overrides : dict, optional
        The ``--set`` overrides, recorded.
    command : str
        The command line, written at the top of the report.
    workers, progress, log, executor
        As :func:`gravfg.runs.montecarlo.run`; one ``executor`` serves every row.

    Returns
    -------
    dict
        The contents of ``sensitivity.json``.
    """
    out = Path(out)
    rows = build_rows(baseline, realistic)
    store.refuse_foreign_dir(out, "sensitivity")  # a run's, a sweep's or a smoothing's
    out.mkdir(parents=True, exist_ok=True)
    lock = store._lock(out)
    try:
        for p in out.glob(".*.tmp"):  # a killed run's (we hold the lock)
            p.unlink(missing_ok=True)
        summary = _plan(baseline, realistic, rows, flights, overrides or {}, command)
        _write(out, summary)  # the plan first: `gravfg report` works on a half-finished run
        todo = [r for r in rows if r.same_as is None]
        for n, r in enumerate(todo):
            s = row_scenario(baseline, r)
            entry = next(e for e in summary["rows"] if e["row"] == r.name)
            for est, k in flights.items():
                if log:
                    log(f"sensitivity row {n + 1}/{len(todo)} {r.name} ({r.overrides}): {est}")
                res = montecarlo.run(
                    s,
                    k,
                    [est],
                    row_dir(out, r.name, est),
                    workers=workers,
                    progress=progress,
                    log=log,
                    executor=executor,
                    overrides=r.overrides,
                )
                entry["cells"].update(_cells(res, est))
            _write(out, summary)
        return summary
    finally:
        lock.close()


def rebuild(out: str | Path) -> dict:
    """Rebuild ``sensitivity.json`` and the report from the flight files (none recomputed).

    A half-finished run is described by the flights it holds: each cell says how many.
    """
    out = Path(out)
    old = _read_summary(out / SUMMARY)
    lock = store._lock(out)
    try:
        for entry in old["rows"]:
            entry["cells"] = {}
            if entry.get("same_as"):
                continue
            for est in old["flights"]:
                d = row_dir(out, entry["row"], est)
                held = 0
                while store._flight_path(d, held).is_file():
                    held += 1
                if held == 0:
                    continue
                row_lock = store._lock(d)
                try:
                    entry["cells"].update(_cells(store.combine(d, held), est))
                finally:
                    row_lock.close()
        _write(out, old)
        return old
    finally:
        lock.close()


def _read_summary(path: Path) -> dict:
    """A sensitivity directory's ``sensitivity.json``; a corrupt one is refused, with the remedy."""
    problem = None
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        problem = f"is not readable JSON ({type(exc).__name__}: {exc})"
    else:
        if not isinstance(old, dict):
            problem = f"holds a JSON {type(old).__name__}, expected an object"
        else:
            lacking = [k for k in ("command", "flights", "rows", "estimators") if k not in old]
            if lacking:
                problem = f"lacks the key(s) {', '.join(lacking)}"
            elif not isinstance(old["rows"], list) or not isinstance(old["flights"], dict):
                problem = "has rows that are not a list or flights that are not an object"
    if problem is None:
        return old
    raise store.RunDirError(
        f"{path}: corrupt: it {problem}. The flights under {path.parent / 'rows'} are not "
        "touched: run the gravfg sensitivity command again (the one at the top of report.md, "
        "or the same options) to rewrite it; no finished flight is recomputed"
    )
