"""The CSV variant of the flight log, for lab scripts: a TOML header plus CSV tables.

``FLIGHT.toml`` (or ``.json`` with the same structure) names the tables (paths relative to
the header) and holds what the netCDF root and group attributes hold::

    format = "gravfg-flight-log"
    format_version = 1
    seed = 1                 # optional: the estimators' random streams
    flight_index = 0         # optional
    scenario_toml = "..."    # optional: estimator settings and provenance

    [imu]
    file = "FLIGHT.imu.csv"  # columns: time, then specific_force_x/y/z, angular_rate_x/y/z
                             # (or delta_velocity_x/y/z, delta_angle_x/y/z)
    measurement = "mean_rate"
    sample_interval_s = 0.01
    units = { time = "s", specific_force = "m s-2", angular_rate = "rad s-1" }
    accel_bias_ug = 30.0     # ... the [ins] error-model keys

    [gradiometer]            # optional
    file = "FLIGHT.shots.csv"  # columns: time, s0, s1, failed
    units = { time = "s", s0 = "1", s1 = "1" }
    atom_mass_kg = ...       # ... the constants of the netCDF /gradiometer group

    [altimeter]
    file = "FLIGHT.altimeter.csv"  # columns: time, height
    units = { time = "s", height = "m" }
    noise_m = 1.0
    sample_interval_s = 1.0

    [initial_state]
    time = 0.0
    latitude = 0.9321        # with units below ("rad" or "degrees_north")
    longitude = -0.0518
    height = 3000.0
    velocity = [62.9, -77.7, 0.0]
    C_nb = [[...], [...], [...]]
    sigma_position = [1.0, 1.0, 1.0]    # optional, as sigma_velocity, sigma_attitude
    units = { time = "s", latitude = "rad", longitude = "rad", height = "m",
              velocity = "m s-1", C_nb = "1", sigma_position = "m", ... }

    [truth]                  # optional
    file = "FLIGHT.truth.csv"  # columns: time, latitude, longitude, height
    units = { time = "s", latitude = "rad", longitude = "rad", height = "m" }

Reading turns the header and tables into the same in-memory groups as the netCDF file, so one
validator (:func:`gravfg.logs.validation.parse_groups`) serves both. Floats are written with 17
significant digits, so a CSV log round-trips float64 values exactly.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from gravfg.logs.schema import FORMAT_NAME, FORMAT_VERSION, LogError

VECTORS = {
    "mean_rate": ("specific_force", "angular_rate"),
    "increment": ("delta_velocity", "delta_angle"),
}
TABLE_COLUMNS = {
    "gradiometer": ("time", "s0", "s1", "failed"),
    "altimeter": ("time", "height"),
    "truth": ("time", "latitude", "longitude", "height"),
}
# pandas < 3 parses floats exactly only when asked; pandas 3 always does (and warns if asked).
_EXACT = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
#: Tables whose section may be left out of the header.
OPTIONAL = ("gradiometer", "truth")
SCALARS = ("time", "latitude", "longitude", "height")
STATE_VECTORS = ("velocity", "C_nb", "sigma_position", "sigma_velocity", "sigma_attitude")


# ---------------------------------------------------------------------------- writing


def _toml_value(v) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, str):
        if "\n" in v:
            return '"""\n' + v.replace("\\", "\\\\").replace('"""', '\\"\\"\\"') + '"""'
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(x) for x in np.asarray(v).tolist()) + "]"
    if isinstance(v, float | np.floating):
        return repr(float(v))
    if isinstance(v, int | np.integer):
        return str(int(v))
    raise TypeError(f"cannot write {v!r} to TOML")


def _units(ds: xr.Dataset, names) -> dict:
    return {n: str(ds[n].attrs["units"]) for n in names if "units" in ds[n].attrs}


def _write_table(path: Path, columns: dict) -> None:
    df = pd.DataFrame(columns)
    df.to_csv(path, index=False, float_format="%.17g")


def write_csv_log(header: str | Path, groups: dict[str, xr.Dataset]) -> list[Path]:
    """Write a log's groups as the CSV variant: ``header`` (.toml) plus one CSV per table.

    Parameters
    ----------
    header : path
        ``FLIGHT.toml``; tables are written next to it as ``FLIGHT.imu.csv``,
        ``FLIGHT.shots.csv``, ``FLIGHT.altimeter.csv`` and ``FLIGHT.truth.csv``.
    groups : dict
        From :func:`gravfg.logs.flight_groups`.

    Returns
    -------
    list of Path
        The header first, then the tables.
    """
    header = Path(header)
    header.parent.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []  # temporary files: renamed at the end, removed on any failure
    try:
        paths = _write_csv_files(header, groups, written)
        for p in reversed(paths):  # the header last: it names the tables
            os.replace(_tmp_name(p), p)
    except BaseException:
        for t in written:
            t.unlink(missing_ok=True)
        raise
    return paths


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _write_csv_files(header: Path, groups: dict[str, xr.Dataset], written: list) -> list[Path]:
    """:func:`write_csv_log`'s files, each to its temporary name (listed in ``written``)."""

    def table(path: Path, columns: dict) -> None:
        written.append(_tmp_name(path))
        _write_table(written[-1], columns)

    stem = header.with_suffix("")
    root = groups[""].attrs
    lines = [f"format = {_toml_value(FORMAT_NAME)}", f"format_version = {FORMAT_VERSION}"]
    for k in ("seed", "flight_index", "scenario_name", "source", "history"):
        if k in root:
            lines.append(f"{k} = {_toml_value(root[k])}")
    if "scenario_toml" in root:
        lines.append(f"scenario_toml = {_toml_value(str(root['scenario_toml']))}")
    paths = [header]

    def section(name: str, attrs: dict, extra: dict) -> None:
        lines.append(f"\n[{name}]")
        for k, v in {**extra, **attrs}.items():
            if isinstance(v, str | float | int | np.floating | np.integer | list | dict):
                lines.append(f"{k} = {_toml_value(v)}")

    imu = groups["imu"]
    meas = imu.attrs["measurement"]
    a, b = VECTORS[meas]
    p = Path(f"{stem}.imu.csv")
    cols = {"time": imu["time"].values}
    for nm in (a, b):
        for j, ax in enumerate("xyz"):
            cols[f"{nm}_{ax}"] = imu[nm].values[:, j]
    table(p, cols)
    paths.append(p)
    section("imu", dict(imu.attrs), {"file": p.name, "units": _units(imu, ("time", a, b))})
    tables = {"gradiometer": "shots", "altimeter": "altimeter", "truth": "truth"}
    for g, suffix in tables.items():
        if g not in groups:
            continue
        ds = groups[g]
        p = Path(f"{stem}.{suffix}.csv")
        table(p, {c: ds[c].values for c in TABLE_COLUMNS[g]})
        paths.append(p)
        attrs = {k: v for k, v in ds.attrs.items() if k != "comment"}
        section(g, attrs, {"file": p.name, "units": _units(ds, TABLE_COLUMNS[g])})
    st = groups["initial_state"]
    vals = {k: float(st[k].values) for k in SCALARS}
    vals.update({k: st[k].values.tolist() for k in STATE_VECTORS if k in st})
    section("initial_state", {}, {**vals, "units": _units(st, (*SCALARS, *STATE_VECTORS))})
    written.append(_tmp_name(header))
    written[-1].write_text("\n".join(lines) + "\n", encoding="utf-8")
    return paths


# ---------------------------------------------------------------------------- reading


def _read_header(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file: expected a CSV log header (.toml/.json)") from None
    except UnicodeDecodeError as exc:
        raise LogError(
            f"{path}: not a UTF-8 text file ({exc}): expected a CSV log header (.toml/.json) "
            "or a netCDF log (.nc)"
        ) from None
    try:
        return json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise LogError(f"{path}: not a valid header ({exc})") from None


def _section(head: dict, name: str, src: Path, required: bool) -> dict | None:
    sec = head.get(name)
    if sec is None:
        if required:
            raise LogError(f"{src}: section [{name}] is missing: expected it (docs/log_format.md)")
        return None
    if not isinstance(sec, dict):
        raise LogError(f"{src}: [{name}] is a {type(sec).__name__}: expected a table")
    return sec


def _table(src: Path, sec: dict, name: str, columns) -> pd.DataFrame:
    f = sec.get("file")
    if not isinstance(f, str):
        raise LogError(f"{src}: [{name}] key 'file' = {f!r}: expected the CSV file name")
    p = (src.parent / f).resolve()
    if not p.is_file():
        raise LogError(f"{src}: [{name}] file {str(p)!r} does not exist")
    try:
        df = pd.read_csv(p, skipinitialspace=True, **_EXACT)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise LogError(f"{p}: not a readable CSV table ({exc})") from None
    _refuse_cut_last_record(p, len(df))
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise LogError(
            f"{p}: column(s) {missing} missing (have {list(df.columns)}): expected {list(columns)}"
        )
    if len(df) == 0:
        optional = " (or remove the section for a log without them)" if name in OPTIONAL else ""
        raise LogError(
            f"{p}: [{name}] table has only a header row, no records: expected at least one row "
            f"of {list(columns)} under the header{optional}"
        )
    for c in columns:
        if df[c].dtype.kind not in "fiub":
            bad = pd.to_numeric(df[c], errors="coerce").isna() & df[c].notna()
            if bad.any():
                i = int(np.argmax(bad.to_numpy()))
                raise LogError(
                    f"{p}: column '{c}' row {i + 2} = {df[c].iloc[i]!r}: expected numbers"
                )
            raise LogError(f"{p}: column '{c}' has dtype {df[c].dtype}: expected numbers")
    return df


def _refuse_cut_last_record(p: Path, rows: int) -> None:
    """A table whose last record has no line end was cut (a copy or a write that stopped).

    Its last number may have lost digits and still parse (``-9.80665`` cut to ``-9.8``), so
    the only sign is the missing line end: every record gravfg writes ends with one.
    """
    with open(p, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() == 0:
            return
        fh.seek(-1, os.SEEK_END)
        if fh.read(1) in (b"\n", b"\r"):
            return
    raise LogError(
        f"{p}: line {rows + 1}: the last record ends without a line end: the file looks "
        "truncated (cut mid-record, its last number possibly short of digits); expected every "
        "record to end with a newline: copy the file again, or delete that line (or add the "
        "newline, if the record is complete)"
    )


def _attrs(sec: dict) -> dict:
    return {k: v for k, v in sec.items() if k not in ("file", "units") and not isinstance(v, dict)}


def _var(dims, values, units: dict, name: str) -> tuple:
    attrs = {"units": units[name]} if isinstance(units, dict) and name in units else {}
    return (dims, values, attrs)


def open_csv_groups(header: str | Path) -> dict[str, xr.Dataset]:
    """The in-memory groups of a CSV log (no validation beyond the file structure)."""
    src = Path(header)
    head = _read_header(src)
    root = {k: v for k, v in head.items() if not isinstance(v, dict)}
    groups: dict[str, xr.Dataset] = {"": xr.Dataset(attrs=root)}
    imu = _section(head, "imu", src, True)
    meas = imu.get("measurement")
    if meas not in VECTORS:
        raise LogError(
            f"{src}: [imu] key 'measurement' = {meas!r}: expected 'mean_rate' or 'increment'"
        )
    a, b = VECTORS[meas]
    cols = ["time"] + [f"{n}_{ax}" for n in (a, b) for ax in "xyz"]
    df = _table(src, imu, "imu", cols)
    u = imu.get("units", {})
    groups["imu"] = xr.Dataset(
        {
            a: _var(("time", "body_axis"), df[cols[1:4]].to_numpy(float), u, a),
            b: _var(("time", "body_axis"), df[cols[4:7]].to_numpy(float), u, b),
        },
        coords={"time": _var("time", df["time"].to_numpy(float), u, "time")},
        attrs=_attrs(imu),
    )
    for g in ("gradiometer", "altimeter", "truth"):
        sec = _section(head, g, src, g == "altimeter")
        if sec is None:
            continue
        df = _table(src, sec, g, TABLE_COLUMNS[g])
        u = sec.get("units", {})
        dim = "shot" if g == "gradiometer" else "time"
        data = {c: _var(dim, df[c].to_numpy(float), u, c) for c in TABLE_COLUMNS[g][1:]}
        groups[g] = xr.Dataset(
            data, coords={"time": _var(dim, df["time"].to_numpy(float), u, "time")},
            attrs=_attrs(sec),
        )  # fmt: skip
    st = _section(head, "initial_state", src, True)
    u = st.get("units", {})
    data = {}
    for k in SCALARS:
        if k not in st:
            raise LogError(f"{src}: [initial_state] key '{k}' is missing")
        data[k] = _var((), np.float64(st[k]), u, k)
    dims = {"velocity": ("ned_axis",), "C_nb": ("row", "col")}
    for k in STATE_VECTORS:
        if k in st:
            try:
                arr = np.asarray(st[k], dtype=np.float64)
            except (TypeError, ValueError):
                raise LogError(
                    f"{src}: [initial_state] key '{k}' = {st[k]!r}: expected numbers"
                ) from None
            data[k] = _var(dims.get(k, ("ned_axis",))[: arr.ndim], arr, u, k)
    if "velocity" not in data or "C_nb" not in data:
        raise LogError(f"{src}: [initial_state] needs 'velocity' (NED, 3) and 'C_nb' (3x3)")
    groups["initial_state"] = xr.Dataset(data)
    return groups
