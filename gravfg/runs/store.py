"""The run directory: flight files written atomically with checksums, checked, combined; a lock."""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import threading
from pathlib import Path

import numpy as np
import xarray as xr

from gravfg._version import __version__
from gravfg.config import Scenario

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class RunDirError(RuntimeError):
    """The output directory holds results of a different run, or another run is using it."""


#: File in the output directory naming the flights its summary and report were made from.
OUTPUTS_STAMP = ".outputs.sha256"


def outputs_key(results: xr.Dataset, scenario: Scenario, estimators: list[str]) -> str:
    """A digest of everything ``summary.json`` and ``report.md`` are made from.

    The flights (their checksums), the scenario, the estimators and the gravfg version. Equal
    keys mean equal outputs, so a re-run of a finished directory can keep them (see
    :data:`OUTPUTS_STAMP`). ``results`` must come from :func:`combine` given every flight's
    checksum (as :func:`gravfg.runs.montecarlo.run` does), which stamps ``flights_digest``.
    """
    digest = results.attrs.get("flights_digest")
    if not digest:
        raise ValueError(
            "results: no 'flights_digest' attribute: expected the output of combine(out, "
            "flights, checksums) with every flight's checksum"
        )
    blob = json.dumps([digest, __version__, scenario.to_dict(), list(estimators)], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _file_sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def outputs_stamp(out: str | Path, key: str) -> str:
    """The text of :data:`OUTPUTS_STAMP` for outputs just written into ``out``.

    The :func:`outputs_key` they were made from and the SHA-256 of ``summary.json`` and
    ``report.md`` as written, so a later check compares contents, not the files' existence.
    """
    out = Path(out)
    files = {n: _file_sha256(out / n) for n in ("summary.json", "report.md")}
    return json.dumps({"key": key, "files": files}, sort_keys=True) + "\n"


def outputs_up_to_date(out: str | Path, key: str, flights: int) -> dict | None:
    """The summary of ``out`` when its outputs still describe exactly these flights, else None.

    Up to date means: the stamp names ``key``; ``summary.json`` and ``report.md`` are the
    very files written with it (their SHA-256 match); ``summary.json`` is a readable JSON
    object whose ``flights`` and ``flight_indices`` are the run's 0..flights-1 with no
    ``missing_flights``. Anything else (a garbage or edited summary, a report replaced by
    another command, an older stamp) means: recompute the outputs.
    """
    out = Path(out)
    try:
        stamp = json.loads((out / OUTPUTS_STAMP).read_text())
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(stamp, dict) or stamp.get("key") != key:
        return None
    files = stamp.get("files")
    if not isinstance(files, dict):
        return None
    for n in ("summary.json", "report.md"):
        if files.get(n) is None or files.get(n) != _file_sha256(out / n):
            return None
    if not isinstance(summary, dict) or not isinstance(summary.get("estimators"), dict):
        return None
    if (
        summary.get("flights") != flights
        or summary.get("flight_indices") != list(range(flights))
        or summary.get("missing_flights") != []
    ):
        return None
    return summary


def refuse_foreign_dir(out: str | Path, command: str) -> None:
    """Refuse ``gravfg run`` / ``sweep`` (``command``) an ``--out`` holding other results.

    A run's directory holds ``run.json`` and ``flights/``; a sweep's ``sweep.json`` and
    ``points/``; a smoothing's ``log_report.json`` and ``trajectories.nc``. Writing one into
    another would replace its ``summary.json`` / ``report.md`` with a description of other
    results, so it is a :class:`RunDirError` naming what the directory holds.
    """
    out = Path(out)
    kinds = {
        "run": ("run.json", "flights"),
        "sweep": ("sweep.json", "points"),
        "smooth": ("log_report.json", "trajectories.nc"),
        "sensitivity": ("sensitivity.json", "rows"),
    }
    for kind, marks in kinds.items():
        if kind == command:
            continue
        held = [out / m for m in marks if (out / m).exists()]
        if held:
            raise RunDirError(
                f"{out}: holds the results of gravfg {kind} ({', '.join(map(str, held))}); "
                f"gravfg {command} would replace its summary.json and report.md: use another "
                "--out"
            )


#: What marks a directory as written by each command (any one of them), and what else that
#: command writes at its top: the files a user's own directory must not lose to it.
_OWN = {
    # flights/ too: a run whose run.json was lost is still a run (each flight carries its key)
    "run": (("run.json", "flights"), ("summary.json", "report.md", "flights.nc")),
    "sweep": (("sweep.json", "points"), ("report.md",)),
    "sensitivity": (("sensitivity.json", "rows", "after"), ("report.md",)),
}


def refuse_user_files(out: str | Path, command: str, overwrite: bool | None = None) -> None:
    """Refuse ``gravfg run`` / ``sweep`` / ``sensitivity`` an ``--out`` of the user's own files.

    A directory that holds none of ``command``'s marks (``run.json`` or ``flights/``;
    ``sweep.json`` or ``points/``; ``sensitivity.json``, ``rows/`` or ``after/``) is not one
    of its directories: a file there that the command would write (``summary.json``,
    ``report.md``, ``flights.nc``, ``figures/*.png``) is the user's, and replacing it without
    a word loses it. ``overwrite``: the command's ``--overwrite`` was given (True: replace
    them) or not (False), or the command has none (None).
    """
    out = Path(out)
    if not out.is_dir() or overwrite:
        return
    marks, files = _OWN[command]
    if any((out / m).exists() for m in marks):
        return
    held = [out / n for n in files if (out / n).exists()]
    held += sorted((out / "figures").glob("*.png")) if (out / "figures").is_dir() else []
    if not held:
        return
    shown = ", ".join(map(str, held[:3])) + (f" and {len(held) - 3} more" if len(held) > 3 else "")
    what = f"no {' or '.join(marks)}"
    remedy = "; or give --overwrite to replace them" if overwrite is False else ""
    raise RunDirError(
        f"{out}: is not a directory of gravfg {command} ({what}) and holds {shown}, which "
        f"gravfg {command} would replace: give as --out a new or empty directory, or one that "
        f"gravfg {command} wrote{remedy}"
    )


def json_object_problem(path: Path, keys: tuple[str, ...]) -> tuple[dict | None, str | None]:
    """A JSON file that must hold an object with ``keys``, and what is wrong with it.

    Returns
    -------
    (object, None) when it is readable and complete, else (None or the object, the problem as
    a clause to follow "it": ``"lacks the key(s) flights"``), on one line.
    """
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        return None, f"is not readable JSON ({type(exc).__name__}: {' '.join(str(exc).split())})"
    if not isinstance(old, dict):
        return None, f"holds a JSON {type(old).__name__}, expected an object"
    lacking = [k for k in keys if k not in old]
    if lacking:
        return old, f"lacks the key(s) {', '.join(lacking)}"
    return old, None


def _flight_path(out: Path, i: int) -> Path:
    return out / "flights" / f"flight_{i:04d}.nc"


def _open(path: Path) -> xr.Dataset:
    return xr.open_dataset(path, decode_times=False, decode_timedelta=False)


def _read_or_refuse(path: Path) -> xr.Dataset:
    """A flight file opened, or a :class:`RunDirError` saying it is damaged (not a path error)."""
    try:
        return _open(path)
    except Exception as exc:  # the reader's errors (OSError, ValueError, ...) are all damage
        raise RunDirError(
            f"{path}: damaged ({_reader_problem(exc)}); run the same gravfg command again: it "
            "sets the file aside as .corrupt and recomputes that flight"
        ) from None


def _reader_problem(exc: Exception) -> str:
    """What the netCDF reader said of a file it could not read, in one line."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return f"not a complete netCDF flight file, truncated or overwritten: {text}"


def check_flight(
    path: Path, index: int, estimators: list[str], run_key=None
) -> tuple[str | None, str | None]:
    """Check one flight file (of the run identified by ``run_key``, if given).

    A good file holds the flight ``index``, a result of every estimator, a ``checksum``
    attribute matching its contents and, when ``run_key`` is given, that ``run_key``
    attribute (``run_key`` may be a collection of keys that all identify the same run: the
    keys of the same scenario before and after the schema gained a key at its default). A
    file lacking either attribute (written by an older gravfg) is bad: its run cannot be
    told, so it is recomputed like any other bad file.

    Returns
    -------
    checksum : str or None
        The file's verified checksum, or None for a bad file.
    problem : str or None
        Why the file cannot be used (unreadable, truncated, another flight or run, incomplete,
        no checksum or run key, checksum mismatch), or None if it is good.
    """
    try:
        with _open(path) as ds:
            ds.load()
    except Exception as exc:  # any file the reader rejects is recomputed
        return None, f"damaged ({_reader_problem(exc)})"
    attrs = ds.attrs
    try:
        held = int(attrs.get("flight", -1))
    except (TypeError, ValueError):
        held = None
    if held != index:
        shown = attrs.get("flight") if held is None else held  # a plain int, not np.int64(0)
        return None, f"the file of flight {shown!r}, expected flight {index}"
    if run_key is not None:
        if "run_key" not in attrs:
            return None, "written by an older gravfg (no run_key attribute)"
        keys = {run_key} if isinstance(run_key, str) else set(run_key)
        if attrs["run_key"] not in keys:
            return None, "from a different run (scenario, estimators or gravfg version)"
    for e in estimators:
        w = attrs.get(f"{e}_wall_s")
        if w is None or not math.isfinite(float(w)):
            return None, f"incomplete (no result of estimator {e!r})"
    stored = attrs.get("checksum")
    if stored is None:
        return None, "written by an older gravfg (no checksum attribute)"
    actual = flight_checksum(ds)
    if actual != stored:
        return None, f"corrupt (checksum {actual[:12]}..., stored {str(stored)[:12]}...)"
    return stored, None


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


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file renamed over it (never half a file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _digest(checksums: dict[int, str] | None, indices: list[int]) -> str | None:
    """Digest of the flights' checksums; None when none are given (not a run's own combine)."""
    if not checksums:
        return None
    missing = [i for i in indices if i not in checksums]
    if missing:
        raise ValueError(f"checksums: none for flight(s) {missing[:5]} of {indices[:5]}...")
    return hashlib.sha256("\n".join(checksums[i] for i in indices).encode()).hexdigest()


def flight_indices(out: str | Path) -> list[int]:
    """The indices of the flight files in ``DIR/flights`` (``flight_NNNN.nc``), sorted.

    Every file on disk, gaps or not: a missing flight must not hide the ones after it.
    """
    found = []
    for p in (Path(out) / "flights").glob("flight_*.nc"):
        m = re.fullmatch(r"flight_(\d{4,})\.nc", p.name)
        if m and p.is_file():
            found.append(int(m.group(1)))
    return sorted(found)


def combine(out: str | Path, flights: int | list[int], checksums: dict | None = None) -> xr.Dataset:
    """Stream ``flight_0000.nc`` ... into ``DIR/flights.nc`` and open it (lazily).

    ``flights``: how many (indices ``0..flights-1``) or the indices themselves, which become
    the ``flight`` coordinate (a run with a gap keeps its flights' own numbers).
    Flights are read and written one at a time, so memory does not grow with their number.
    Variables are ``(flight, time)``; each flight's wall times become ``(flight,)``
    variables ``{e}_wall_s`` and ``flight_wall_s``. When ``checksums`` (flight index ->
    checksum) are given and ``flights.nc`` already holds exactly those flights, it is kept.
    A flight file that cannot be read is a :class:`RunDirError` naming it (check the files
    with :func:`check_flight` first to leave such a flight out instead).
    """
    import netCDF4

    out = Path(out)
    path = out / "flights.nc"
    indices = list(range(flights)) if isinstance(flights, int) else [int(i) for i in flights]
    if not indices:
        raise ValueError("combine: no flights to combine")
    digest = _digest(checksums or {}, indices)
    if digest is not None and path.exists():
        with contextlib.suppress(Exception):
            with netCDF4.Dataset(path) as nc:
                if getattr(nc, "flights_digest", None) == digest:
                    return _open(path)
    files = [_flight_path(out, i) for i in indices]
    tmp = path.with_name(f".flights.nc.{os.getpid()}.tmp")
    try:
        with _read_or_refuse(files[0]) as d0:
            t = d0["time"].values
            t_attrs = dict(d0["time"].attrs)
        with netCDF4.Dataset(tmp, "w", format="NETCDF4") as nc:
            if digest is not None:
                nc.flights_digest = digest
            nc.createDimension("flight", len(indices))
            nc.createDimension("time", t.size)
            nc.createVariable("flight", "i8", ("flight",))[:] = np.asarray(indices)
            v = nc.createVariable("time", t.dtype, ("time",))
            v.setncatts(t_attrs)
            v[:] = t
            # The union of every flight's variables: one a flight lacks stays at the fill
            # value there, never dropped.
            for i, f in enumerate(files):
                with _read_or_refuse(f) as d:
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


# --- flight files -------------------------------------------------------------------------


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def flight_checksum(ds: xr.Dataset) -> str:
    """SHA-256 of a flight's values, dimensions and attributes (but ``checksum`` itself).

    Computed on the in-memory dataset before writing and again on the dataset read back
    (NaN payloads are canonicalised, so a round trip through netCDF gives the same digest).
    """
    h = hashlib.sha256()
    for name in sorted(ds.variables):
        v = ds.variables[name]
        a = np.ascontiguousarray(v.values)
        if a.dtype.kind == "f":
            a = np.where(np.isnan(a), np.nan, a)
        h.update(f"{name}|{a.dtype.str}|{a.shape}|{v.dims}\n".encode())
        h.update(a.tobytes())
    attrs = {k: _plain(v) for k, v in ds.attrs.items() if k != "checksum"}
    h.update(json.dumps(attrs, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_flight(ds: xr.Dataset, walls: dict, path: str | Path) -> str:
    """Stamp a flight's wall times and checksum into ``ds`` and write it atomically.

    Written to a temporary name in the same directory, flushed to disk, then renamed over
    ``path``: a reader (or a resumed run after a crash) sees the old file, no file, or the
    complete new one, never a partial one. Returns the checksum.
    """
    path = Path(path)
    ds.attrs["flight_wall_s"] = float(walls["flight"])
    ds.attrs["checksum"] = flight_checksum(ds)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        ds.to_netcdf(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)
    return ds.attrs["checksum"]
