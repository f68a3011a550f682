"""Monte Carlo over flights: parallel, streamed to disk, resumable.

Each finished flight is written atomically (``write`` to a temporary name, then ``rename``)
as ``DIR/flights/flight_NNNN.nc`` the moment it completes, next to ``DIR/run.json``, which
records the exact scenario (after overrides), the estimators and the gravfg version. Running the
same command again on the same directory computes only the flights that are missing; a
directory made by a different scenario, estimator set or version is refused unless
``overwrite`` is set. A flight file that cannot be read is reported and recomputed.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import xarray as xr

from . import __version__, metrics
from . import scenario as scen_mod
from .runner import run_flight
from .scenario import Scenario


class RunDirError(RuntimeError):
    """The output directory holds results of a different run."""


_WORKER: dict = {}


def _load_database(s: Scenario, needed: bool):
    if not needed:
        return None
    from .maps import GravityDatabase

    return GravityDatabase.from_config(s.map, base_dir=Path(s.source).parent if s.source else None)


def _worker_init(toml_text: str, source: str, estimators: list[str]) -> None:
    import tomllib

    s = scen_mod.from_dict(tomllib.loads(toml_text), source)
    _WORKER["scenario"] = s
    _WORKER["estimators"] = estimators
    _WORKER["db"] = _load_database(s, estimators != ["ins"])


def _worker_flight(index: int, out_path: str) -> tuple[int, float]:
    t0 = time.perf_counter()
    ds = run_flight(_WORKER["scenario"], index, _WORKER["estimators"], _WORKER["db"])
    _atomic_write(ds, Path(out_path))
    return index, time.perf_counter() - t0


def _atomic_write(ds: xr.Dataset, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    ds.to_netcdf(tmp)
    os.replace(tmp, path)


def _flight_path(out: Path, i: int) -> Path:
    return out / "flights" / f"flight_{i:04d}.nc"


def _valid(path: Path, estimators: list[str]) -> bool:
    try:
        with xr.open_dataset(path) as ds:
            return all(f"{e}_wall_s" in ds.attrs for e in estimators)
    except Exception:  # any unreadable file is recomputed
        return False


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
        Processes (default: the machine's cores, at most ``flights``).
    overwrite : bool
        Accept a directory that holds another run's results (they are discarded).
    progress : bool, optional
        Show a progress bar (default: when stderr is a terminal).
    log : callable, optional
        Receives one line per finished flight.

    Returns
    -------
    xarray.Dataset
        Per-flight results stacked along a ``flight`` dimension.
    """
    out = Path(out)
    (out / "flights").mkdir(parents=True, exist_ok=True)
    meta = {
        "gravfg_version": __version__,
        "scenario": scenario.to_dict(),
        "estimators": list(estimators),
    }
    meta_path = out / "run.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        same = {k: old.get(k) for k in meta} == meta
        if not same and not overwrite:
            raise RunDirError(
                f"{out}: holds results of a different run (scenario, estimators or gravfg "
                f"version differ: {meta_path}); use another --out or --overwrite"
            )
        if not same:
            for p in (out / "flights").glob("flight_*.nc"):
                p.unlink()
    meta_path.write_text(json.dumps(meta, indent=1))
    todo = []
    for i in range(flights):
        p = _flight_path(out, i)
        if p.exists() and not _valid(p, estimators):
            if log:
                log(f"flight {i}: {p} is unreadable or incomplete; recomputing")
            p.unlink()
        if not p.exists():
            todo.append(i)
    if progress is None:
        progress = sys.stderr.isatty()
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    if todo:
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=flights, initial=flights - len(todo), unit="flight", desc="flights")
        toml_text = scen_mod.to_toml(scenario)
        with ProcessPoolExecutor(
            max_workers=workers,
            initializer=_worker_init,
            initargs=(toml_text, scenario.source, list(estimators)),
        ) as pool:
            futs = [pool.submit(_worker_flight, i, str(_flight_path(out, i))) for i in todo]
            for fut in as_completed(futs):
                i, wall = fut.result()
                if bar:
                    bar.update(1)
                if log:
                    log(f"flight {i} done in {wall:.1f} s")
        if bar:
            bar.close()
    return combine(out, flights)


def combine(out: Path, flights: int) -> xr.Dataset:
    """Stack ``flight_0000.nc`` ... into one dataset along ``flight``."""
    parts = []
    for i in range(flights):
        with xr.open_dataset(_flight_path(out, i)) as ds:
            d = ds.load()
        walls = {k: v for k, v in d.attrs.items() if k.endswith("_wall_s")}
        d.attrs = {}
        for k, v in walls.items():
            d[k] = ((), v)
        parts.append(d)
    return xr.concat(parts, dim=xr.DataArray(np.arange(flights), dims="flight", name="flight"))


def summarise(results: xr.Dataset, scenario: Scenario, estimators: list[str]) -> dict:
    """The ``summary.json`` of DESIGN.md from combined results."""
    summary: dict = {
        "gravfg_version": __version__,
        "scenario": scenario.name,
        "flights": int(results.sizes["flight"]),
        "seed": scenario.seed,
        "duration_s": float(results["time"].values[-1]),
        "estimators": {},
    }
    grad: dict = {}
    for e in estimators:
        if f"{e}_radial_error_m" in results:  # position estimators (not ellipse_fit)
            entry: dict = {
                "radial_error_m": metrics.pooled_stats(results[f"{e}_radial_error_m"].values),
                "wall_s_per_flight": float(results[f"{e}_wall_s"].mean()),
            }
            if f"{e}_nees" in results:
                entry["nees_mean"] = float(np.nanmean(results[f"{e}_nees"].values))
            summary["estimators"][e] = entry
        if e != "ins" and f"{e}_dgz_error_E" in results:
            grad[e] = metrics.mean_std(results[f"{e}_dgz_error_E"].values)
    if grad:
        summary["gradient_error_E"] = grad
    return summary
