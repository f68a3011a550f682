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

Flights run on an executor from :mod:`gravfg.executors`: this process, a local process pool,
or a Dask cluster.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import xarray as xr

from gravfg import __version__
from gravfg import scenario as scen_mod
from gravfg.executors import FlightSpec, Task, flight_checksum, make_executor
from gravfg.scenario import Scenario

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class RunDirError(RuntimeError):
    """The output directory holds results of a different run, or another run is using it."""


#: File in the output directory naming the flights its summary and report were made from.
OUTPUTS_STAMP = ".outputs.sha256"


def outputs_key(results: xr.Dataset, scenario: Scenario, estimators: list[str]) -> str | None:
    """A digest of everything ``summary.json`` and ``report.md`` are made from.

    The flights (their checksums), the scenario, the estimators and the gravfg version; None
    when some flight file predates checksums. Equal keys mean equal outputs, so a re-run of a
    finished directory can keep them (see :data:`OUTPUTS_STAMP`).
    """
    digest = results.attrs.get("flights_digest")
    if not digest:
        return None
    blob = json.dumps([digest, __version__, scenario.to_dict(), list(estimators)], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _flight_path(out: Path, i: int) -> Path:
    return out / "flights" / f"flight_{i:04d}.nc"


def _open(path: Path) -> xr.Dataset:
    return xr.open_dataset(path, decode_times=False, decode_timedelta=False)


def check_flight(
    path: Path, index: int, estimators: list[str], run_key: str | None = None
) -> tuple[str | None, str | None]:
    """Check one flight file (of the run identified by ``run_key``, if given).

    Returns
    -------
    checksum : str or None
        The file's verified checksum (None for a file written before checksums, or a bad one).
    problem : str or None
        Why the file cannot be used (unreadable, truncated, incomplete, checksum mismatch),
        or None if it is good.
    """
    try:
        with _open(path) as ds:
            ds.load()
    except Exception as exc:  # any file the reader rejects is recomputed
        return None, f"unreadable or truncated ({type(exc).__name__}: {exc})"
    attrs = ds.attrs
    try:
        held = int(attrs.get("flight", -1))
    except (TypeError, ValueError):
        held = None
    if held != index:
        return None, f"holds flight {attrs.get('flight')!r}, expected {index}"
    if run_key is not None and attrs.get("run_key", run_key) != run_key:
        return None, "from a different run (scenario, estimators or gravfg version)"
    for e in estimators:
        w = attrs.get(f"{e}_wall_s")
        if w is None or not math.isfinite(float(w)):
            return None, f"incomplete (no result of estimator {e!r})"
    stored = attrs.get("checksum")
    if stored is None:
        return None, None  # written before checksums existed: readable and complete
    actual = flight_checksum(ds)
    if actual != stored:
        return None, f"corrupt (checksum {actual[:12]}..., stored {str(stored)[:12]}...)"
    return stored, None


@dataclass
class _Job:
    scenario: Scenario
    flights: int
    estimators: list[str]
    out: Path
    spec: FlightSpec
    todo: list[int] = field(default_factory=list)
    checksums: dict[int, str | None] = field(default_factory=dict)
    lock: object = None

    def unlock(self) -> None:
        if self.lock is not None:
            self.lock.close()
            self.lock = None


def _lock(out: Path):
    f = open(out / ".lock", "a+")  # noqa: SIM115 - held for the whole run
    if fcntl is None:
        return f
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        raise RunDirError(
            f"{out}: another gravfg run (pid {holder}) is writing into this directory; "
            "wait for it to finish or use another --out"
        ) from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _prepare(
    scenario: Scenario,
    flights: int,
    estimators: list[str],
    out: Path,
    overwrite: bool,
    overrides: dict | None,
    log: Callable[[str], None] | None,
) -> _Job:
    out.mkdir(parents=True, exist_ok=True)
    (out / "flights").mkdir(exist_ok=True)
    lock = _lock(out)
    try:
        # A flight depends on the physics, not on the [montecarlo] defaults (how many flights,
        # which estimators: both given here): changing those in a scenario file must not
        # invalidate finished flights, so they are left out of the run's identity.
        scenario = replace(scenario, montecarlo=scen_mod.MonteCarlo())
        meta = {
            "gravfg_version": __version__,
            "scenario": scenario.to_dict(),
            "estimators": list(estimators),
        }
        meta_path = out / "run.json"
        if meta_path.exists():
            try:
                old = json.loads(meta_path.read_text())
            except (OSError, ValueError):
                old = {}
            if isinstance(old.get("scenario"), dict):  # written before montecarlo was ignored
                old["scenario"]["montecarlo"] = meta["scenario"]["montecarlo"]
            diff = [k for k in meta if old.get(k) != meta[k]]
            if diff and not overwrite:
                raise RunDirError(
                    f"{out}: holds results of a different run ({', '.join(diff)} differ; see "
                    f"{meta_path}, holding gravfg {old.get('gravfg_version')!r}, scenario "
                    f"{(old.get('scenario') or {}).get('name')!r}, estimators "
                    f"{old.get('estimators')!r}); use another --out, or --overwrite to discard "
                    "them"
                )
            if diff:
                if log:
                    log(f"{out}: --overwrite: discarding the results of a different run")
                for p in (out / "flights").glob("flight_*.nc*"):
                    p.unlink()
                for name in ("flights.nc", "summary.json", OUTPUTS_STAMP):
                    (out / name).unlink(missing_ok=True)
        # Temporary files of a killed run (we hold the lock: nobody else is writing them).
        for p in list((out / "flights").glob(".flight_*.tmp")) + list(out.glob(".*.tmp")):
            p.unlink(missing_ok=True)
        meta["overrides"] = {k: v for k, v in (overrides or {}).items()}
        meta["flights"] = flights
        _write_text_atomic(meta_path, json.dumps(meta, indent=1, default=str) + "\n")
        spec = FlightSpec(scen_mod.to_toml(scenario), scenario.source, tuple(estimators))
        job = _Job(scenario, flights, list(estimators), out, spec, lock=lock)
        for i in range(flights):
            p = _flight_path(out, i)
            if not p.exists():
                job.todo.append(i)
                continue
            checksum, problem = check_flight(p, i, estimators, spec.run_key)
            if problem is None:
                job.checksums[i] = checksum
                continue
            if log:
                log(f"flight {i}: {p} is {problem}; recomputing it")
            os.replace(p, p.with_name(p.name + ".corrupt"))
            job.todo.append(i)
        return job
    except BaseException:
        lock.close()
        raise


def route_length_duration(s: Scenario) -> tuple[float, float]:
    """Route length (m) and simulated duration of one flight (s), without building the truth.

    The duration is approximate to the second (the truth generator's own rounding governs);
    it serves log lines and progress bars.
    """
    from pyproj import Geod

    r = s.route
    _, _, dist = Geod(ellps="WGS84").inv(
        r.start_lon_deg, r.start_lat_deg, r.end_lon_deg, r.end_lat_deg
    )
    full = math.floor(dist / r.speed_mps)
    return float(dist), float(min(r.duration_s, full) if r.duration_s > 0 else full)


def _route_duration(s: Scenario) -> float:
    return route_length_duration(s)[1]


class _Bars:
    """The flights bar and, while they run, one bar per flight over its simulated time."""

    def __init__(self, enabled: bool, total: int, initial: int, job: _Job) -> None:
        self.enabled = enabled
        self.main = None
        self.slots: dict[Task, object] = {}
        self.stages = ["sensors", *job.estimators]
        self.duration = _route_duration(job.scenario) if enabled else 0.0
        self.finished: set[Task] = set()
        if enabled:
            from tqdm import tqdm

            self._tqdm = tqdm
            self.main = tqdm(
                total=total, initial=initial, unit="flight", desc="flights", dynamic_ncols=True
            )

    def flight(self, task: Task, stage: str, t_s: float) -> None:
        if not self.enabled or task in self.finished:  # a heartbeat late for its flight
            return
        bar = self.slots.get(task)
        if bar is None:
            used = {b.pos for b in self.slots.values()}
            pos = next(k for k in range(1, len(self.slots) + 2) if k not in used)
            bar = self._tqdm(
                total=len(self.stages) * self.duration,
                desc=f"flight {task.index}",
                unit="s sim",
                unit_scale=True,
                position=pos,
                leave=False,
                dynamic_ncols=True,
                bar_format="{desc} {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            )
            bar.pos = pos
            self.slots[task] = bar
        if stage == "done":
            n = bar.total
        else:
            k = self.stages.index(stage) if stage in self.stages else 0
            n = k * self.duration + min(t_s, self.duration)
        bar.n = n
        bar.set_description_str(
            f"flight {task.index}: {stage} {t_s:,.0f}/{self.duration:,.0f} s simulated"
        )

    def done(self, task: Task) -> None:
        if not self.enabled:
            return
        self.finished.add(task)
        bar = self.slots.pop(task, None)
        if bar is not None:
            bar.close()
        self.main.update(1)

    def write(self, msg: str, log: Callable[[str], None]) -> None:
        if self.enabled:  # clear the bars, write, redraw them
            with self._tqdm.external_write_mode(file=sys.stderr):
                log(msg)
        else:
            log(msg)

    def close(self) -> None:
        for bar in self.slots.values():
            bar.close()
        self.slots.clear()
        if self.main is not None:
            self.main.close()


def _fmt_eta(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _execute(job: _Job, executor, progress: bool, log: Callable[[str], None] | None) -> None:
    from gravfg.executors import write_flight

    tasks = [Task(job.spec, i, str(_flight_path(job.out, i))) for i in job.todo]
    total = job.flights
    done0 = total - len(tasks)
    bars = _Bars(progress, total, done0, job)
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
                    f"{done0 + n}/{total} flights, ETA {_fmt_eta(rate * (len(tasks) - n))}",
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
        From :func:`gravfg.executors.make_executor`; shared by the caller (sweeps), not
        closed here. Default: a process pool for this run.
    overrides : dict, optional
        The ``--set`` overrides given, recorded in ``run.json`` (the comparison with an
        earlier run uses the resulting scenario).

    Returns
    -------
    xarray.Dataset
        ``DIR/flights.nc``, opened lazily: per-flight results along a ``flight`` dimension.
    """
    out = Path(out)
    job = _prepare(scenario, flights, estimators, out, overwrite, overrides, log)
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
        return combine(out, flights, job.checksums)
    finally:
        job.unlock()


def _digest(checksums: dict[int, str | None], flights: int) -> str | None:
    if any(checksums.get(i) is None for i in range(flights)):
        return None
    return hashlib.sha256("\n".join(checksums[i] for i in range(flights)).encode()).hexdigest()


def combine(out: str | Path, flights: int, checksums: dict | None = None) -> xr.Dataset:
    """Stream ``flight_0000.nc`` ... into ``DIR/flights.nc`` and open it (lazily).

    Flights are read and written one at a time, so memory does not grow with their number.
    Variables are ``(flight, time)``; each flight's wall times become ``(flight,)``
    variables ``{e}_wall_s`` and ``flight_wall_s``. When ``checksums`` (flight index ->
    checksum) are given and ``flights.nc`` already holds exactly those flights, it is kept.
    """
    import netCDF4

    out = Path(out)
    path = out / "flights.nc"
    digest = _digest(checksums or {}, flights)
    if digest is not None and path.exists():
        with contextlib.suppress(Exception):
            with netCDF4.Dataset(path) as nc:
                if getattr(nc, "flights_digest", None) == digest:
                    return _open(path)
    files = [_flight_path(out, i) for i in range(flights)]
    tmp = path.with_name(f".flights.nc.{os.getpid()}.tmp")
    try:
        with _open(files[0]) as d0:
            t = d0["time"].values
            t_attrs = dict(d0["time"].attrs)
        with netCDF4.Dataset(tmp, "w", format="NETCDF4") as nc:
            if digest is not None:
                nc.flights_digest = digest
            nc.createDimension("flight", flights)
            nc.createDimension("time", t.size)
            nc.createVariable("flight", "i8", ("flight",))[:] = np.arange(flights)
            v = nc.createVariable("time", t.dtype, ("time",))
            v.setncatts(t_attrs)
            v[:] = t
            # The union of every flight's variables: one a flight lacks (a file from an older
            # gravfg that did not write it) stays at the fill value there, never dropped.
            for i, f in enumerate(files):
                with _open(f) as d:
                    if d.sizes["time"] != t.size:
                        raise RunDirError(
                            f"{f}: {d.sizes['time']} epochs, expected {t.size} as in {files[0]}"
                        )
                    for n in d.data_vars:
                        if d[n].dims != ("time",):
                            continue
                        if n not in nc.variables:
                            fill = np.nan if d[n].dtype.kind == "f" else None
                            var = nc.createVariable(n, d[n].dtype, ("flight", "time"),
                                                    fill_value=fill)  # fmt: skip
                            var.setncatts(
                                {k: a for k, a in d[n].attrs.items() if k != "_FillValue"}
                            )
                        nc[n][i, :] = d[n].values
                    for k in d.attrs:
                        if k.endswith("_wall_s"):
                            if k not in nc.variables:
                                nc.createVariable(k, "f8", ("flight",), fill_value=np.nan)
                            nc[k][i] = float(d.attrs[k])
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return _open(path)


def summarise(results: xr.Dataset, scenario: Scenario, estimators: list[str]) -> dict:
    """The ``summary.json`` of DESIGN.md from combined results (read one variable at a time)."""
    from gravfg import metrics

    summary: dict = {
        "gravfg_version": __version__,
        "scenario": scenario.name,
        "flights": int(results.sizes["flight"]),
        "seed": scenario.seed,
        "duration_s": float(results["time"].values[-1]),
        "estimators": {},
    }
    grad: dict = {}
    # the online smoother's causal estimate appears as "<name>_filtered" (same wall time)
    names = [x for e in estimators for x in (e, f"{e}_filtered")]
    for e in names:
        if f"{e}_radial_error_m" in results:  # position estimators (not ellipse_fit)
            wall = results[f"{e.removesuffix('_filtered')}_wall_s"].values
            entry: dict = {
                "radial_error_m": metrics.pooled_stats(results[f"{e}_radial_error_m"].values),
                "wall_s_per_flight": float(np.mean(wall)),
            }
            if f"{e}_nees" in results:
                entry["nees_mean"] = float(np.nanmean(results[f"{e}_nees"].values))
            summary["estimators"][e] = entry
        if e != "ins" and e in estimators and f"{e}_dgz_error_E" in results:
            grad[e] = metrics.mean_std(results[f"{e}_dgz_error_E"].values)
    if grad:
        summary["gradient_error_E"] = grad
    return summary
