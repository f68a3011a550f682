"""Monte Carlo over flights: parallel, streamed to disk, resumable.

Each finished flight is written atomically (to a temporary name, flushed, then renamed) as
``DIR/flights/flight_NNNN.nc`` the moment it completes, with its wall times and a SHA-256
checksum of its contents in its attributes, next to ``DIR/run.json``, which records the exact
scenario (after overrides), the overrides given, the estimators and the gravfg version. So a
run killed at any moment (Ctrl-C, SIGKILL, a lost machine) loses at most the flights that were
running. Running the same command again on the same directory checks every flight file
(readable, complete, checksum) and computes only the flights that are missing or bad (a bad
file is reported and kept aside as ``flight_NNNN.nc.corrupt``). A directory made by a
different scenario, estimator set or version is refused unless ``overwrite`` is set, and a
lock file keeps two runs from writing into one directory at once.

The per-flight files are then streamed one at a time into ``DIR/flights.nc`` and the
summary is computed one variable at a time, so memory does not grow with the number of
flights beyond one (flights, epochs) array. Everything in the summary, wall times included
(the mean of the per-flight walls stored in the files), is a function of the flight files
only: a resumed run's summary is identical to an uninterrupted one's apart from those walls,
and re-running a finished directory reproduces its summary byte for byte.

Flights run on an executor from :mod:`gravfg.runs.executors`: this process, a local process pool,
or a Dask cluster.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import xarray as xr

from gravfg import config
from gravfg._version import __version__
from gravfg.config import Scenario
from gravfg.runs.executors import FlightSpec, Task, make_executor
from gravfg.runs.progress import FlightBars, fmt_eta
from gravfg.runs.store import (
    OUTPUTS_STAMP,
    RunDirError,
    _flight_path,
    _lock,
    check_flight,
    combine,
    flight_indices,
    json_object_problem,
    refuse_foreign_dir,
    refuse_user_files,
    write_text_atomic,
)
from gravfg.sim.trajectory import flown_seconds, route_geometry


@dataclass
class _Job:
    scenario: Scenario
    flights: int
    estimators: list[str]
    out: Path
    spec: FlightSpec
    todo: list[int] = field(default_factory=list)
    checksums: dict[int, str] = field(default_factory=dict)
    lock: object = None

    def unlock(self) -> None:
        if self.lock is not None:
            self.lock.close()
            self.lock = None


def _differences(old, new, prefix: str = "") -> list[str]:
    """``key: held -> asked`` for every leaf of run.json's identity that differs.

    Scenario keys are named as in ``--set`` (``altimeter.noise_m``), the others as in
    run.json (``estimators``, ``gravfg_version``).
    """
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in dict.fromkeys([*old, *new]):
            o, n = old.get(k, _ABSENT), new.get(k, _ABSENT)
            if o != n:
                sub = "" if not prefix and k == "scenario" else f"{prefix}{k}."
                out += _differences(o, n, sub)
        return out

    def show(v):
        return "(absent)" if v is _ABSENT else repr(v)

    return [f"{prefix[:-1] or 'scenario'}: {show(old)} -> {show(new)}"]


_ABSENT = object()


def _with_defaults(held: dict) -> dict:
    """A held run.json scenario with the schema's defaults filled in, as it loads today.

    A key added to the schema after the run was written is absent from its run.json; every new
    key's default is the behaviour from before the key existed, so the held run is that
    default, not "a different run" (retired keys are dropped as on any load). A held scenario
    that no longer loads is compared as it is (and so differs).
    """
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", config.RetiredKeyWarning)
            s = config.from_dict(held, "run.json")
    except config.ScenarioError:
        return held
    return replace(s, montecarlo=config.MonteCarlo()).to_dict()


def _prepare(
    scenario: Scenario,
    flights: int,
    estimators: list[str],
    out: Path,
    overwrite: bool,
    overrides: dict | None,
    log: Callable[[str], None] | None,
    command: str = "run",
) -> _Job:
    refuse_foreign_dir(out, "run")  # a sweep's or a smoothing's directory
    # only gravfg run has --overwrite; a sweep's point or a sensitivity row is refused outright
    refuse_user_files(out, "run", overwrite if command == "run" else None)
    out.mkdir(parents=True, exist_ok=True)
    (out / "flights").mkdir(exist_ok=True)
    lock = _lock(out)
    try:
        # A flight depends on the physics, not on the [montecarlo] defaults (how many flights,
        # which estimators: both given here): changing those in a scenario file must not
        # invalidate finished flights, so they are left out of the run's identity.
        scenario = replace(scenario, montecarlo=config.MonteCarlo())
        meta = _run_identity(scenario, estimators)
        meta_path = out / "run.json"
        spec = FlightSpec(config.to_toml(scenario), scenario.source, tuple(estimators))
        accepted = {spec.run_key}
        if meta_path.exists():
            accepted |= _held_run(meta, meta_path, out, overwrite, log, command)
        # Temporary files of a killed run (we hold the lock: nobody else is writing them).
        for p in list((out / "flights").glob(".flight_*.tmp")) + list(out.glob(".*.tmp")):
            p.unlink(missing_ok=True)
        meta["overrides"] = {k: v for k, v in (overrides or {}).items()}
        meta["flights"] = flights
        meta["run_key"] = spec.run_key
        meta["accepted_run_keys"] = sorted(accepted - {spec.run_key})
        write_text_atomic(meta_path, json.dumps(meta, indent=1, default=str) + "\n")
        job = _Job(scenario, flights, list(estimators), out, spec, lock=lock)
        _check_held_flights(job, accepted, log)
        return job
    except BaseException:
        lock.close()
        raise


def check_resumable(scenario: Scenario, estimators: list[str], out: Path, command: str) -> None:
    """Refuse, without writing anything, a directory that ``run`` could not resume into.

    The checks of :func:`_prepare` without ``--overwrite``: another command's directory, the
    user's own files, a ``run.json`` of a different run. A caller that writes a plan of several
    runs (a sensitivity table) checks each of them first, so a refusal leaves its plan as it was.
    """
    out = Path(out)
    if not out.exists():
        return
    refuse_foreign_dir(out, "run")
    refuse_user_files(out, "run", None)
    meta_path = out / "run.json"
    if meta_path.exists():
        meta = _run_identity(replace(scenario, montecarlo=config.MonteCarlo()), estimators)
        _held_run(meta, meta_path, out, False, None, command)


def _run_identity(scenario: Scenario, estimators: list[str]) -> dict:
    """What ``run.json`` compares to tell the same run from another (``[montecarlo]`` reset)."""
    return {
        "gravfg_version": __version__,
        "scenario": scenario.to_dict(),
        "estimators": list(estimators),
    }


def _held_run(
    meta: dict,
    meta_path: Path,
    out: Path,
    overwrite: bool,
    log: Callable[[str], None] | None,
    command: str,
) -> set[str]:
    """Compare the directory's ``run.json`` with the run asked for.

    The same run: returns the earlier run keys its flights may carry. A different one is
    refused, or with ``overwrite`` its results are discarded (returns no key).
    """
    old = _read_meta(meta_path)
    if isinstance(old.get("scenario"), dict):
        old = {**old, "scenario": _with_defaults(old["scenario"])}
    diff = [k for k in meta if old.get(k) != meta[k]]
    if not diff:
        # the same run, perhaps written before the schema gained a key at its default:
        # its flights carry the run key it had then (recorded in run.json since)
        return {k for k in (old.get("run_key"), *old.get("accepted_run_keys", ()))
                if isinstance(k, str)}  # fmt: skip
    if not overwrite:
        _refuse_different_run(meta, old, diff, meta_path, out, command)
    if log:
        log(f"{out}: --overwrite: discarding the results of a different run")
    for p in (out / "flights").glob("flight_*.nc*"):
        p.unlink()
    for name in ("flights.nc", "summary.json", OUTPUTS_STAMP):
        (out / name).unlink(missing_ok=True)
    return set()


def _refuse_different_run(
    meta: dict, old: dict, diff: list[str], meta_path: Path, out: Path, command: str
) -> None:
    """Raise: ``out`` holds another run's results; name what differs and what would work."""
    changes = _differences({k: old.get(k) for k in meta}, meta)
    shown = "; ".join(changes[:8]) + ("; ..." if len(changes) > 8 else "")
    if command == "run":
        remedy = "use another --out, or --overwrite to discard them"
    else:  # sweep and sensitivity have no --overwrite: say what does work
        remedy = (
            f"use another --out, or give the settings of the earlier gravfg "
            f"{command} to resume it; to discard these results, delete {out} and "
            "run the same command again: only that directory's flights are "
            "recomputed"
        )
    raise RunDirError(
        f"{out}: holds results of a different run ({', '.join(diff)} differ, held -> "
        f"asked: {shown}; see {meta_path}); {remedy}"
    )


def _check_held_flights(job: _Job, accepted: set[str], log: Callable[[str], None] | None) -> None:
    """Keep each good flight file's checksum; a missing or bad one goes on ``job.todo``.

    A bad file (unreadable, incomplete, another run's, wrong checksum) is set aside as
    ``.corrupt``.
    """
    for i in range(job.flights):
        p = _flight_path(job.out, i)
        if not p.exists():
            job.todo.append(i)
            continue
        checksum, problem = check_flight(p, i, job.estimators, accepted)
        if problem is None:
            job.checksums[i] = checksum
            continue
        if log:
            log(f"flight {i}: {p} is {problem}; recomputing it")
        os.replace(p, p.with_name(p.name + ".corrupt"))
        job.todo.append(i)


def recorded_run_keys(meta: dict) -> set[str]:
    """The run keys ``run.json`` records for its flights (``run_key``, ``accepted_run_keys``)."""
    keys = meta.get("accepted_run_keys")
    keys = list(keys) if isinstance(keys, list) else []
    return {k for k in (meta.get("run_key"), *keys) if isinstance(k, str)}


@dataclass
class HeldFlights:
    """The flights of a run directory that can be summarised, and those that cannot.

    Attributes
    ----------
    scenario : Scenario
        The run's scenario, from its ``run.json``.
    estimators : list of str
    asked : int
        Flights ``0..asked-1`` belong to the run (``run.json``'s ``flights``, or more when
        more files are on disk).
    checksums : dict
        Flight index -> verified checksum, for every usable flight file.
    refused : dict
        Flight index -> why its file is not used (the file named): damaged, of another
        flight or run, incomplete, or edited (checksum mismatch).
    """

    scenario: Scenario
    estimators: list[str]
    asked: int
    checksums: dict[int, str]
    refused: dict[int, str]

    @property
    def indices(self) -> list[int]:
        """The flights to summarise, in order."""
        return sorted(self.checksums)

    @property
    def missing(self) -> list[int]:
        """The flights of ``0..asked-1`` that are absent or refused."""
        return [i for i in range(self.asked) if i not in self.checksums]


def held_flights(out: str | Path) -> HeldFlights:
    """Every flight of a run directory checked as ``gravfg run`` checks it before resuming.

    The same :func:`gravfg.runs.store.check_flight`, with the run keys ``run.json`` records, so
    a report takes no flight file that a resumed run would recompute: a damaged file, one
    whose checksum no longer matches (an edited value), one of another run (another seed,
    scenario or estimator set) or of another flight is refused, with why. Nothing is moved
    or written (the caller holds the directory's lock while it reads the files).

    Raises
    ------
    RunDirError
        ``run.json`` is absent or corrupt.
    ScenarioError
        Its scenario no longer loads.
    """
    out = Path(out)
    meta_path = out / "run.json"
    if not meta_path.is_file():
        raise RunDirError(f"{out}: no run.json: expected the output directory of gravfg run")
    meta = _read_meta(meta_path)
    # keys added to the schema since the run take their defaults; retired keys are dropped
    # with a warning
    scenario = config.from_dict(meta["scenario"], str(meta_path))
    estimators = list(meta["estimators"])
    accepted = recorded_run_keys(meta)
    if not accepted and meta.get("gravfg_version") == __version__:
        # a run.json from before run keys were recorded: its flights carry the key of its own
        # scenario, estimators and version, as _prepare computes it
        base = replace(scenario, montecarlo=config.MonteCarlo())
        accepted = {FlightSpec(config.to_toml(base), base.source, tuple(estimators)).run_key}
    on_disk = flight_indices(out)
    asked = meta.get("flights")
    asked = asked if isinstance(asked, int) and not isinstance(asked, bool) and asked > 0 else 0
    asked = max([asked, *(i + 1 for i in on_disk)])
    checksums: dict[int, str] = {}
    refused: dict[int, str] = {}
    for i in on_disk:
        p = _flight_path(out, i)
        checksum, problem = check_flight(p, i, estimators, accepted)
        if problem is None:
            checksums[i] = checksum
        else:
            refused[i] = f"{p}: {problem}"
    return HeldFlights(scenario, estimators, asked, checksums, refused)


def _read_meta(meta_path: Path) -> dict:
    """An earlier run's ``run.json``; a corrupt one is refused with how to recover.

    Never "a different run": the flights beside a corrupt ``run.json`` may be good (each flight
    file carries its own run key and checksum), so ``--overwrite``, which discards them, is not
    the remedy; moving ``run.json`` aside is (the next run rewrites it and keeps every flight
    file of the same scenario, estimators and version).
    """
    old, problem = json_object_problem(meta_path, ("gravfg_version", "scenario", "estimators"))
    if problem is None:
        return old
    out = meta_path.parent
    raise RunDirError(
        f"{meta_path}: corrupt: it {problem}. The flight files in {out / 'flights'} are not "
        "touched and each is checked on its own (run key and checksum). To recover without "
        f"losing them: move it aside (mv {meta_path} {meta_path}.corrupt) and run the same "
        "command again: run.json is rebuilt from the scenario given, and every flight file of "
        "that scenario, estimator set and version is kept (others are set aside as .corrupt). "
        "Do not use --overwrite here: it would delete the flights"
    )


def route_length_duration(s: Scenario) -> tuple[float, float]:
    """Route length (m) and simulated duration of one flight (s), without building the truth."""
    return float(route_geometry(s.route)[1]), float(flown_seconds(s.route))


def _execute(job: _Job, executor, progress: bool, log: Callable[[str], None] | None) -> None:
    from gravfg.runs.store import write_flight

    tasks = [Task(job.spec, i, str(_flight_path(job.out, i))) for i in job.todo]
    total = job.flights
    done0 = total - len(tasks)
    duration = float(flown_seconds(job.scenario.route)) if progress else 0.0
    bars = FlightBars(progress, total, done0, ["sensors", *job.estimators], duration)
    t_start = time.perf_counter()
    n = 0
    try:
        for ev in executor.run(tasks, bars.flight if progress else None):
            checksum = ev.checksum
            if ev.dataset is not None:  # streamed back to the client: write it here
                checksum = write_flight(ev.dataset, ev.walls, ev.task.path)
            job.checksums[ev.task.index] = checksum
            n += 1
            bars.done(ev.task)
            if log:
                rate = (time.perf_counter() - t_start) / n
                est = ", ".join(f"{e} {ev.walls[e]:.1f} s" for e in job.estimators)
                bars.write(
                    f"flight {ev.task.index} done in {ev.walls['flight']:.1f} s ({est}); "
                    f"{done0 + n}/{total} flights, ETA {fmt_eta(rate * (len(tasks) - n))}",
                    log,
                )
    finally:
        bars.close()


def run(
    scenario: Scenario,
    flights: int,
    estimators: list[str],
    out: str | Path,
    *,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
    executor=None,
    overrides: dict | None = None,
    finish: Callable[[xr.Dataset], object] | None = None,
    command: str = "run",
) -> xr.Dataset:
    """Run (or resume) a Monte Carlo and return the combined per-flight results.

    Parameters
    ----------
    scenario : Scenario
    flights : int
        Number of flights (indices 0..flights-1).
    estimators : list of str
    out : path
        Output directory; created if needed.
    workers : int, optional
        Processes when no ``executor`` is given (default: the machine's cores, at most the
        flights to compute; one runs in this process).
    overwrite : bool
        Accept a directory that holds another run's results (they are discarded).
    progress : bool, optional
        Show progress bars (default: when stderr is a terminal).
    log : callable, optional
        Receives one line per finished flight and a line per bad flight file found.
    executor : optional
        From :func:`gravfg.runs.executors.make_executor`; shared by the caller (sweeps), not
        closed here. Default: a process pool for this run.
    overrides : dict, optional
        The ``--set`` overrides given, recorded in ``run.json`` (the comparison with an
        earlier run uses the resulting scenario).
    finish : callable, optional
        Called with the combined results while the directory's lock is still held: the
        caller writes its outputs (``summary.json``, ``report.md``) there, so no other run can
        write into the directory between the flights and the outputs made from them.

    Returns
    -------
    xarray.Dataset
        ``DIR/flights.nc``, opened lazily: per-flight results along a ``flight`` dimension.
    """
    out = Path(out)
    job = _prepare(scenario, flights, estimators, out, overwrite, overrides, log, command)
    try:
        if job.todo:
            if progress is None:
                progress = sys.stderr.isatty()
            own = executor is None
            ex = executor
            if own:
                n = max(1, min(workers or os.cpu_count() or 1, len(job.todo)))
                ex = make_executor("process", n)
            try:
                _execute(job, ex, bool(progress), log)
            except BaseException:
                ex.abort()
                raise
            finally:
                if own:
                    ex.close()
        results = combine(out, flights, job.checksums)
        if finish is not None:
            finish(results)
        return results
    finally:
        job.unlock()
