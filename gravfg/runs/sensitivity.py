"""The damage of each realistic error source: one resumable Monte Carlo per source, on record.

``gravfg sensitivity REALISTIC --baseline SCENARIO`` compares two scenarios that differ only in
error sources of the world and in the estimators' model of them. The rows are ``paper`` (the
baseline), one row per source of :data:`SOURCES` (the baseline plus only that source's keys as
the realistic scenario has them) and ``all`` (the realistic world). A row is the baseline with
overrides: the difference between the two scenarios restricted to the source's keys. A source
whose keys do not differ is "same as paper" and is not run; any difference outside every source
and outside :data:`MODEL` is refused, naming the keys (the rows would not isolate the sources
otherwise).

The keys of :data:`MODEL` (the PF's and smoothers' model of the world's errors, and what the
map states about its own accuracy) are a second dimension, the *models*
(:data:`MODELS`): every row is flown ``before`` (the baseline's estimator settings: the row's
world exactly as above) and ``after`` (the same world, the realistic scenario's estimator
settings, :func:`model_overrides`). ``--models before,after`` chooses; the default is both when
the two scenarios' estimator settings differ and ``before`` alone when they agree (``after``
would repeat it).

Each (row, estimator) is an ordinary Monte Carlo run in ``DIR/rows/<row>/<estimator>/``
(``before``) and ``DIR/after/<row>/<estimator>/`` (``after``; not for the estimators of
:data:`MODEL_BLIND`, the INS, which read no model key); the ``before`` directories are those of
the layout without models, so an earlier measurement resumes without recomputing a flight
(:func:`gravfg.runs.montecarlo.run`: atomic flight files, resumable, refused when it holds
another scenario). One directory per estimator, because every estimator has its own random
stream (:mod:`gravfg.streams`): an estimator's flights do not depend on which others ran, so
adding an estimator later, or flying iSAM2 (~80 s a flight) on fewer flights than the others,
recomputes nothing that is finished. Every row has the same seed and flight indices, so the
flights of two rows share the draws of every source they have in common.

Per row and estimator (``isam2`` also ``isam2_filtered``) ``DIR/sensitivity.json`` holds the
RMS radial error, the mean NEES and the fraction of epochs outside the estimator's own 99 %
ellipse (:func:`gravfg.analysis.summary.estimator_statistics`): ``cells`` for ``before``,
``cells_after`` for ``after`` (with ``models`` and ``model_overrides`` at the top); the report
(:mod:`gravfg.report.sensitivity`) draws them side by side.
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
from gravfg.config import ESTIMATORS, Scenario, ScenarioError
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

#: The estimators' model of the world's errors: keys that may differ between the two
#: scenarios without being a world error source. They are not rows but the second dimension of
#: the table (:data:`MODELS`): ``before`` flies each row with the baseline's values, ``after``
#: with the realistic scenario's. Specific keys, not whole sections: any other ``[pf]``,
#: ``[mpf]`` or ``[smoother]`` difference (particles, lag, ...) is still refused.
MODEL: tuple[str, ...] = (
    "pf.map_error",
    "pf.sigma_vel_mps",
    "mpf.map_error",
    "mpf.shot_noise",
    "mpf.gravity_disturbance",
    "smoother.altimeter_error",
    "smoother.map_error",
    "smoother.gravity_disturbance",
    "smoother.disturbance_distance_km",
    "smoother.priors",
    "smoother.online_priors",
    "smoother.online_linearisation",
    "smoother.robust",
    "smoother.robust_k",
    "smoother.integrity_window_s",
    "smoother.integrity_alpha",
    "map.stated_rms_E",
    "map.stated_half_value_km",
    "map.commission_rms_mGal",
)

#: The models a row may be flown with: the baseline's estimator settings, the realistic one's.
MODELS: tuple[str, ...] = ("before", "after")

#: Estimators that read none of the :data:`MODEL` keys: flown ``before`` only (their ``after``
#: would repeat it flight for flight); the report shows their one column.
MODEL_BLIND: tuple[str, ...] = ("ins",)

#: Estimators that estimate no position: the table has no column for them (the ellipse fit
#: estimates the gradiometer's mount, not where the aircraft is).
NO_POSITION: tuple[str, ...] = ("ellipse_fit",)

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
        The scenarios differ outside every source and outside :data:`MODEL` (each such key is
        named with both values), or a row's overrides give an invalid scenario.

    Notes
    -----
    The rows' overrides never hold a :data:`MODEL` key: a row is the ``before`` world; the
    ``after`` model adds :func:`model_overrides` to it (:func:`row_scenario`).
    """
    sources = SOURCES if sources is None else sources
    diff = {k: v for k, v in scenario_diff(baseline, realistic).items() if not _member(k, MODEL)}
    a = _flat(baseline.to_dict())
    stray = [k for k in diff if not any(_member(k, m) for m in sources.values())]
    if stray:
        shown = "; ".join(f"{k}: {a.get(k)!r} -> {diff[k]!r}" for k in stray)
        raise ScenarioError(
            f"{realistic.source} differs from {baseline.source} outside every error source "
            f"and the estimators' model ({shown}); the rows would not isolate the sources: "
            f"make these keys equal in both scenarios (or --set them) (sources: "
            + ", ".join(f"{n} = {list(m)}" for n, m in sources.items())
            + f"; model keys: {', '.join(MODEL)})"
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


def model_overrides(baseline: Scenario, realistic: Scenario) -> dict[str, Any]:
    """The ``after`` estimators' settings: the :data:`MODEL` keys that differ, realistic values.

    ``{}`` when the two scenarios' estimators agree (then only ``before`` is flown).
    """
    diff = scenario_diff(baseline, realistic)
    return {k: v for k, v in diff.items() if _member(k, MODEL)}


def parse_models(text: str | None, differ: bool) -> list[str]:
    """The models to fly from ``--models`` (comma list of :data:`MODELS`).

    Parameters
    ----------
    text : str or None
        The option's value; None: both when the estimator settings differ, else ``before``.
    differ : bool
        Whether the two scenarios' :data:`MODEL` keys differ.

    Raises
    ------
    ScenarioError
        An unknown or repeated model, an empty list, or ``after`` while the estimator settings
        agree (it would repeat ``before``).
    """
    if text is None:
        return list(MODELS) if differ else ["before"]
    names = [n.strip() for n in text.split(",")]
    bad = [n for n in names if n not in MODELS]
    if bad or not names:
        raise ScenarioError(
            f"--models {text!r}: unknown model(s) {', '.join(map(repr, bad))}; "
            f"give a comma list of {', '.join(MODELS)}"
        )
    if len(set(names)) != len(names):
        raise ScenarioError(f"--models {text!r}: a model is given twice")
    if "after" in names and not differ:
        raise ScenarioError(
            f"--models {text!r}: the two scenarios' estimator settings agree (keys "
            f"{', '.join(MODEL)}), so 'after' would repeat 'before'; use --models before"
        )
    return [m for m in MODELS if m in names]  # the table's order


def row_scenario(baseline: Scenario, row: Row, model: dict[str, Any] | None = None) -> Scenario:
    """The scenario a row flies: the baseline with the row's overrides.

    ``model``: the ``after`` estimators' settings (:func:`model_overrides`); None or ``{}``
    gives the ``before`` scenario.
    """
    try:
        return baseline.with_overrides({**row.overrides, **(model or {})})
    except ScenarioError as exc:
        raise ScenarioError(f"sensitivity row {row.name!r}: {exc}") from None


def row_dir(out: str | Path, row: str, estimator: str, model: str = "before") -> Path:
    """The Monte Carlo directory of one row, estimator and model.

    ``before``: ``DIR/rows/<row>/<estimator>`` (the layout without models, so an earlier
    measurement resumes); ``after``: ``DIR/after/<row>/<estimator>``.
    """
    if model not in MODELS:
        raise ValueError(f"model {model!r}: expected one of {MODELS}")
    return Path(out) / ("rows" if model == "before" else "after") / row / estimator


def cells_key(model: str) -> str:
    """The key of a row entry of ``sensitivity.json`` holding a model's cells."""
    return "cells" if model == "before" else f"cells_{model}"


def flown(models: list[str], estimators) -> list[tuple[str, str]]:
    """``(model, estimator)`` of every directory a row flies, in the order they are flown.

    Each estimator with each model, but those of :data:`MODEL_BLIND` (the INS) once, with
    ``before``: their ``after`` would repeat it flight for flight, so with ``--models after``
    alone they are still flown (their one column), in the ``before`` directory they share with
    every other measurement.
    """
    out = []
    for n, m in enumerate(models):
        for est in estimators:
            if est not in MODEL_BLIND:
                out.append((m, est))
            elif n == 0:
                out.append(("before", est))
    return out


def check_estimators(estimators) -> None:
    """Refuse an estimator list that gives the table no column (only :data:`NO_POSITION`).

    Raises
    ------
    ScenarioError
        Before any flight: such a run would fly flights for an empty table.
    """
    if any(e not in NO_POSITION for e in estimators):
        return
    raise ScenarioError(
        f"--estimators {','.join(estimators)}: the sensitivity table reports each estimator's "
        f"position error, and {', '.join(estimators)} estimates no position; give one or more "
        "of " + ", ".join(e for e in ESTIMATORS if e not in NO_POSITION)
    )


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
    models: list[str],
    model: dict,
) -> dict:
    held = [m for m in MODELS if any(m == mm for mm, _ in flown(models, flights))]
    return {
        "gravfg_version": __version__,
        "command": command,
        "realistic": realistic.name,
        "baseline": baseline.name,
        # the baseline as flown (--set applied): `gravfg report` rebuilds the rows from it
        "baseline_scenario": baseline.to_dict(),
        "sources": {n: list(m) for n, m in SOURCES.items()},
        "model_keys": list(MODEL),
        "model_blind": [e for e in flights if e in MODEL_BLIND],
        "models": list(models),
        # what "after" adds to every row (the realistic scenario's estimator settings)
        "model_overrides": dict(model),
        "overrides": dict(overrides),
        "estimators": list(flights),
        "flights": dict(flights),
        "level": LEVEL,
        "nees_threshold": float(stats.chi2.ppf(LEVEL, 2)),
        "rows": [
            {
                "row": r.name,
                "overrides": r.overrides,
                "same_as": r.same_as,
                **{cells_key(m): {} for m in held},
            }
            for r in rows
        ],
    }


def _write(out: Path, summary: dict) -> None:
    store.write_text_atomic(out / SUMMARY, json.dumps(summary, indent=1, default=str) + "\n")
    write_sensitivity_report(out, summary)


def _check_rows(
    baseline: Scenario,
    rows: list[Row],
    flights: dict[str, int],
    models: list[str],
    model: dict,
    out: Path,
) -> None:
    """Refuse before writing the plan a row directory that holds other settings."""
    for r in rows:
        if r.same_as is not None:
            continue
        for m, est in flown(models, flights):
            s = row_scenario(baseline, r, model if m == "after" else None)
            montecarlo.check_resumable(s, [est], row_dir(out, r.name, est, m), "sensitivity")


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
    models: list[str] | None = None,
) -> dict:
    """Run (or resume) every row, model and estimator; returns and writes ``sensitivity.json``.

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
    models : list of str, optional
        Of :data:`MODELS` (:func:`parse_models`); default both when the scenarios' estimator
        settings differ, else ``before``.

    Returns
    -------
    dict
        The contents of ``sensitivity.json``.
    """
    out = Path(out)
    check_estimators(list(flights))
    rows = build_rows(baseline, realistic)
    model = model_overrides(baseline, realistic)
    models = parse_models(None if models is None else ",".join(models), bool(model))
    for r in rows:  # refuse an invalid "after" row before any flight
        if r.same_as is None and "after" in models:
            row_scenario(baseline, r, model)
    _check_rows(baseline, rows, flights, models, model, Path(out))
    store.refuse_foreign_dir(out, "sensitivity")  # a run's, a sweep's or a smoothing's
    store.refuse_user_files(out, "sensitivity")  # the user's own report.md, figures
    out.mkdir(parents=True, exist_ok=True)
    lock = store._lock(out)
    try:
        for p in out.glob(".*.tmp"):  # a killed run's (we hold the lock)
            p.unlink(missing_ok=True)
        summary = _plan(baseline, realistic, rows, flights, overrides or {}, command, models, model)
        _write(out, summary)  # the plan first: `gravfg report` works on a half-finished run
        todo = [r for r in rows if r.same_as is None]
        for n, r in enumerate(todo):
            entry = next(e for e in summary["rows"] if e["row"] == r.name)
            for m, est in flown(models, flights):
                ov = {**r.overrides, **(model if m == "after" else {})}
                s = row_scenario(baseline, r, model if m == "after" else None)
                if log:
                    log(f"sensitivity row {n + 1}/{len(todo)} {r.name} ({r.overrides}), {m}: {est}")
                res = montecarlo.run(
                    s,
                    flights[est],
                    [est],
                    row_dir(out, r.name, est, m),
                    workers=workers,
                    progress=progress,
                    log=log,
                    executor=executor,
                    overrides=ov,
                    command="sensitivity",
                )
                entry[cells_key(m)].update(_cells(res, est))
            _write(out, summary)
        return summary
    finally:
        lock.close()


def rebuild(out: str | Path, log: Callable[[str], None] | None = None) -> dict:
    """Rebuild ``sensitivity.json`` and the report from the flight files (none recomputed).

    A half-finished run is described by the flights it holds: each cell says how many. Each
    cell takes the flight files a resumed run would keep
    (:func:`gravfg.runs.montecarlo.held_flights`); ``log`` receives a line for every file left
    out and why.
    """
    out = Path(out)
    old = _read_summary(out / SUMMARY)
    lock = store._lock(out)
    try:
        models = [m for m in old.get("models", ["before"]) if m in MODELS] or ["before"]
        pairs = flown(models, old["flights"])
        for entry in old["rows"]:
            for m in dict.fromkeys(m for m, _ in pairs):
                entry[cells_key(m)] = {}
            if entry.get("same_as"):
                continue
            for m, est in pairs:
                d = row_dir(out, entry["row"], est, m)
                if not (d / "run.json").is_file():
                    continue  # not flown yet
                with store._lock(d):
                    held = montecarlo.held_flights(d)
                    for i in sorted(held.refused):
                        if log:
                            log(f"{d}: flight {i} left out: {held.refused[i]}")
                    if held.indices:
                        res = store.combine(d, held.indices, held.checksums)
                        entry[cells_key(m)].update(_cells(res, est))
        _write(out, old)
        return old
    finally:
        lock.close()


def _read_summary(path: Path) -> dict:
    """A sensitivity directory's ``sensitivity.json``; a corrupt one is refused, with the remedy."""
    old, problem = store.json_object_problem(path, ("command", "flights", "rows", "estimators"))
    if problem is None and (
        not isinstance(old["rows"], list) or not isinstance(old["flights"], dict)
    ):
        problem = "has rows that are not a list or flights that are not an object"
    if problem is None:
        return old
    raise store.RunDirError(
        f"{path}: corrupt: it {problem}. The flights under {path.parent / 'rows'} (and "
        f"{path.parent / 'after'}) are not "
        "touched: run the gravfg sensitivity command again (the one at the top of report.md, "
        "or the same options) to rewrite it; no finished flight is recomputed"
    )
