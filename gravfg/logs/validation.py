"""The netCDF flight log: write, read and validate (specification: ``docs/log_format.md``).

Layout (netCDF-4 groups, CF-style ``units`` and ``long_name`` on every variable)::

    /                root attributes: format, version, scenario TOML, seed, flight index
    /imu             time, specific_force + angular_rate (or delta_velocity + delta_angle)
    /gradiometer     time, s0, s1, failed; the sensor constants of the ellipse model
    /altimeter       time, height; noise
    /initial_state   time, latitude, longitude, height, velocity, C_nb and their sigmas
    /truth           optional: 1 Hz latitude, longitude, height, velocity, C_nb; never read
                     by the estimators, only by the evaluation

Reading (:func:`read_log`) validates everything and turns the log into the estimators' input,
a :class:`gravfg.types.SensorData` on the internal time axis (seconds since the initial
state), plus the estimator scenario: the sensor sections (``[ins]`` error model,
``[altimeter]``, ``[gradiometer]``) come from the log's own constants, the estimator settings
(``[pf]``, ``[smoother]``, ``[ellipse_fit]``, ``[map]``, the altimeter loop) from the embedded
scenario TOML, or the one passed in, or the shipped default.

Bad input raises :class:`LogError` naming the file, the variable, the value seen and what was
expected. A few defects have a documented, *reported* handling instead (every one is listed in
:attr:`FlightLog.notes`): identical duplicated records are dropped; IMU gaps (missing or
non-finite samples) of at most ``max_gap_samples`` samples are bridged by holding the last
sample; missing altimeter readings become "no reading" (the INS skips that correction);
shots and readings outside the IMU's time span are dropped; shots with NaN signals that are
not flagged are flagged failed; shot times off the IMU sample grid are moved to the nearest
sample boundary. Everything else is an error.
"""

from __future__ import annotations

import math
import tomllib
from typing import Any

import numpy as np
import xarray as xr

from gravfg import earth
from gravfg.config import DEFAULT_SCENARIO, Scenario, ScenarioError, from_dict, load
from gravfg.instrument import HBAR, phase_scale
from gravfg.logs.schema import (
    DEGREE_UNITS,
    FORMAT_NAME,
    FORMAT_VERSION,
    GRAD_KEYS,
    GRAD_PHYSICAL,
    HEIGHT_RANGE,
    HINTS,
    INS_KEYS,
    JITTER,
    MAX_ALTIMETER_OFFSET,
    MAX_ANGULAR_RATE,
    MAX_GAP_SAMPLES,
    MAX_MEDIAN_RATE,
    MAX_SIGNAL_DEVIATION,
    MAX_SPECIFIC_FORCE,
    MAX_SPEED,
    SENSOR_SECTIONS,
    SPECIFIC_FORCE_RANGE,
    STANDARD_GRAVITY,
    UNITS,
    FlightLog,
    LogError,
    LogTruth,
)
from gravfg.types import SensorData, Shots

# ---------------------------------------------------------------------------- helpers


def _norm(u: Any) -> str:
    return " ".join(str(u).strip().lower().split())


def _units_error(src: str, name: str, u: Any, expected: str) -> LogError:
    if u is None:
        return LogError(
            f"{src}: variable '{name}' has no 'units' attribute: expected units = {expected!r}"
        )
    hint = HINTS.get(_norm(u))
    extra = f" (that looks like {hint})" if hint else ""
    return LogError(f"{src}: variable '{name}' has units {u!r}{extra}: expected {expected!r}")


def _var(
    groups: dict, group: str, name: str, units: str | None, src: str, *, ndim=None, angle=False
) -> np.ndarray:
    """A variable as float64, its units checked (``angle``: degrees accepted, converted)."""
    ds = groups[group]
    full = f"{group}/{name}"
    if name not in ds.variables:
        raise LogError(f"{src}: variable '{full}' is missing: expected it ({units or 'flag'})")
    v = ds[name]
    a = np.asarray(v.values)
    if a.dtype.kind not in "fiub":
        raise LogError(f"{src}: variable '{full}' has dtype {a.dtype}: expected numbers")
    a = np.asarray(a, dtype=np.float64)
    if ndim is not None and a.ndim != ndim:
        raise LogError(f"{src}: variable '{full}' has shape {a.shape}: expected {ndim} dims")
    if units is not None:
        u = v.attrs.get("units")
        nu = None if u is None else _norm(u)
        if angle and nu in DEGREE_UNITS:
            return np.radians(a)
        if nu is None or nu not in UNITS[units]:
            raise _units_error(src, full, u, units)
    return a


def _attr_float(attrs: dict, key: str, where: str, src: str, default=None) -> float | None:
    if key not in attrs:
        return default
    val = attrs[key]
    try:
        x = float(np.asarray(val).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        raise LogError(f"{src}: attribute '{where}:{key}' = {val!r}: expected a number") from None
    if not math.isfinite(x):
        raise LogError(f"{src}: attribute '{where}:{key}' = {val!r}: expected a finite number")
    return x


def _check_times(t: np.ndarray, where: str, src: str) -> np.ndarray:
    """Raise on non-finite or decreasing stamps; return the indices i with t[i] == t[i-1]."""
    if t.ndim != 1:
        raise LogError(f"{src}: '{where}' has shape {t.shape}: expected one dimension")
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise LogError(f"{src}: '{where}'[{i}] = {float(t[i])!r}: expected finite time stamps (s)")
    d = np.diff(t)
    if (d < 0).any():
        i = int(np.argmax(d < 0)) + 1
        raise LogError(
            f"{src}: '{where}' is not increasing: [{i}] = {float(t[i])!r} s follows [{i - 1}] = "
            f"{float(t[i - 1])!r} s; expected strictly increasing time stamps (sort the records, "
            f"and check for clock resets)"
        )
    return np.flatnonzero(d == 0) + 1


def _check_range(x, lo, hi, name, unit, src, t=None, *, skip_nan=False, why="") -> None:
    """Raise on the first sample of ``x`` (1-D) that is not finite or lies outside [lo, hi].

    ``skip_nan``: non-finite samples are left alone (they have a documented handling).
    """
    ok = (x >= lo) & (x <= hi)
    if skip_nan:
        ok |= ~np.isfinite(x)
    if ok.all():
        return
    i = int(np.argmax(~ok))
    at = f"[{i}]" if x.size > 1 or t is not None else ""
    at += "" if t is None else f" (t = {float(t[i]):.6f} s)"
    raise LogError(
        f"{src}: '{name}'{at} = {float(x[i])!r} {unit}: expected a finite value in "
        f"[{lo:g}, {hi:g}] {unit}{why}"
    )


def _check_speed(v: np.ndarray, name: str, src: str, t=None) -> None:
    """Raise on the first velocity (rows of ``v``, m/s) faster than any aircraft flies."""
    with np.errstate(over="ignore"):
        speed = np.linalg.norm(v.reshape(-1, 3), axis=1)
    bad = ~(speed <= MAX_SPEED)
    if bad.any():
        i = int(np.argmax(bad))
        at = "" if t is None else f"[{i}] (t = {float(t[i]):.6f} s)"
        raise LogError(
            f"{src}: '{name}'{at} = {v.reshape(-1, 3)[i].tolist()} m s-1 (speed "
            f"{float(speed[i]):.4g} m/s): expected finite values and a speed of at most "
            f"{MAX_SPEED:g} m/s (faster than any aircraft has flown)"
        )


def _drop_duplicates(
    t: np.ndarray, arrays: list[np.ndarray], where: str, src: str, notes: list[str]
) -> tuple[np.ndarray, list[np.ndarray]]:
    dup = _check_times(t, where, src)
    if dup.size == 0:
        return t, arrays
    for a in arrays:
        same = np.all((a[dup] == a[dup - 1]) | (np.isnan(a[dup]) & np.isnan(a[dup - 1])), axis=-1)
        same = same.reshape(dup.size, -1).all(axis=1) if same.ndim > 1 else same
        if not same.all():
            i = int(dup[np.argmax(~same)])
            raise LogError(
                f"{src}: '{where}' has a duplicated time stamp {float(t[i])!r} s (records "
                f"{i - 1} and {i}) with different values: expected one record per time stamp"
            )
    keep = np.ones(t.size, bool)
    keep[dup] = False
    notes.append(
        f"{where}: dropped {dup.size} record(s) duplicating the previous one exactly "
        f"(first at t = {t[dup[0]]:.6f} s)"
    )
    return t[keep], [a[keep] for a in arrays]


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start indices and lengths of the runs of True in ``mask``."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts = np.flatnonzero(d == 1)
    return starts, np.flatnonzero(d == -1) - starts


def _fmt_runs(starts, lengths, t0: float, dt: float, k: int = 5) -> str:
    items = [f"t = {t0 + a * dt:.3f} s ({n} sample{'s' if n > 1 else ''})" for a, n in
             zip(starts[:k], lengths[:k], strict=True)]  # fmt: skip
    more = f" and {starts.size - k} more" if starts.size > k else ""
    return ", ".join(items) + more


# ---------------------------------------------------------------------------- groups


def _root(groups: dict, src: str) -> dict:
    attrs = dict(groups[""].attrs)
    fmt = attrs.get("format")
    if fmt != FORMAT_NAME:
        raise LogError(
            f"{src}: root attribute 'format' = {fmt!r}: expected {FORMAT_NAME!r} "
            f"(is this a gravfg flight log? see docs/log_format.md)"
        )
    ver = attrs.get("format_version")
    try:
        ver_i = int(ver)
    except (TypeError, ValueError):
        raise LogError(f"{src}: root attribute 'format_version' = {ver!r}: expected 1") from None
    if ver_i > FORMAT_VERSION or ver_i < 1:
        raise LogError(
            f"{src}: root attribute 'format_version' = {ver!r}: this gravfg reads versions "
            f"1..{FORMAT_VERSION}"
        )
    for g in ("imu", "altimeter", "initial_state"):
        if g not in groups:
            raise LogError(f"{src}: group '/{g}' is missing: expected it (docs/log_format.md)")
    return attrs


def _initial_state(groups: dict, src: str, notes: list[str]) -> tuple[float, np.ndarray, dict]:
    g = "initial_state"
    t0 = float(_var(groups, g, "time", "s", src).reshape(-1)[0])
    lat = float(_var(groups, g, "latitude", "rad", src, angle=True).reshape(-1)[0])
    lon = float(_var(groups, g, "longitude", "rad", src, angle=True).reshape(-1)[0])
    h = float(_var(groups, g, "height", "m", src).reshape(-1)[0])
    v = _var(groups, g, "velocity", "m s-1", src).reshape(-1)
    C = _var(groups, g, "C_nb", "1", src)
    if not math.isfinite(t0):
        raise LogError(f"{src}: 'initial_state/time' = {t0!r}: expected a finite time (s)")
    if not (abs(lat) <= math.pi / 2 and abs(lon) <= 2 * math.pi and math.isfinite(h)):
        raise LogError(
            f"{src}: initial_state latitude {lat!r}, longitude {lon!r} rad, height {h!r} m: "
            f"expected |lat| <= pi/2 and |lon| <= 2 pi in rad (degrees must say "
            f"units = 'degrees_north' / 'degrees_east')"
        )
    _check_range(np.array([h]), *HEIGHT_RANGE, "initial_state/height", "m", src,
                 why=" above the WGS84 ellipsoid (feet? km?)")  # fmt: skip
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise LogError(f"{src}: 'initial_state/velocity' = {v!r}: expected 3 finite NED values")
    _check_speed(v, "initial_state/velocity", src)
    if C.shape != (3, 3) or not np.all(np.isfinite(C)):
        raise LogError(f"{src}: 'initial_state/C_nb' has shape {C.shape}: expected finite 3x3")
    ortho = float(np.abs(C @ C.T - np.eye(3)).max())
    if ortho > 1e-6 or np.linalg.det(C) < 0:
        raise LogError(
            f"{src}: 'initial_state/C_nb' is not a rotation (|C C^T - I| = {ortho:.2e}, "
            f"det = {np.linalg.det(C):.6f}): expected an orthonormal body-to-NED matrix"
        )
    x0 = np.concatenate([[lat, lon, h], v, C.reshape(-1)])
    sig: dict = {}
    units = {"position": "m", "velocity": "m s-1", "attitude": "rad"}
    for k, u in units.items():
        if f"sigma_{k}" in groups[g].variables:
            s = _var(groups, g, f"sigma_{k}", u, src).reshape(-1)
            if s.shape != (3,) or not np.all(np.isfinite(s) & (s >= 0)):
                raise LogError(
                    f"{src}: 'initial_state/sigma_{k}' = {s!r}: expected 3 finite values >= 0"
                )
            sig[k] = s
    if len(sig) < 3:
        notes.append(
            "initial_state: no complete uncertainty (sigma_position, sigma_velocity, "
            "sigma_attitude); the estimators are told the scenario's [alignment] sigmas"
        )
    elif not all(np.all(v > 0) for v in sig.values()):
        notes.append(
            "initial_state: a zero sigma (a perfectly known state is no prior); the estimators "
            "are told the scenario's [alignment] sigmas"
        )
    return t0, x0, sig


def _imu(groups, src, t0, max_gap, notes) -> tuple[float, np.ndarray, np.ndarray, dict]:
    """The IMU's interval (s), specific force and angular rate (n, 3) and its attributes.

    On the sample grid ``initial_state/time + k dt``, k = 1 .. n, gaps bridged (at most
    ``max_gap`` samples) and increments turned into mean rates.
    """
    attrs = dict(groups["imu"].attrs)
    meas, names, t, a, b = _imu_records(groups, attrs, src)
    dt = _imu_interval(attrs, t, src, notes)
    _check_imu_samples(t, a, b, names, dt, meas, src)
    t, (a, b) = _drop_duplicates(t, [a, b], "imu/time", src, notes)
    k = _imu_grid_index(t, t0, dt, src)
    before = k < 0
    if before.any():
        notes.append(
            f"imu: dropped {int(before.sum())} sample(s) ending at or before the initial state "
            f"(t <= {t0} s)"
        )
        k, a, b = k[~before], a[~before], b[~before]
    if k.size == 0:
        raise LogError(f"{src}: no IMU sample after initial_state/time = {t0} s")
    f, w = _imu_on_grid(k, a, b, t0, dt, max_gap, src, notes)
    if meas == "increment":
        f, w = f / dt, w / dt
    return dt, f, w, attrs


def _imu_records(groups, attrs: dict, src: str) -> tuple:
    """(measurement, variable names and units, time, first and second variable) as logged."""
    g = "imu"
    meas = attrs.get("measurement")
    if meas == "mean_rate":
        names = (("specific_force", "m s-2"), ("angular_rate", "rad s-1"))
    elif meas == "increment":
        names = (("delta_velocity", "m s-1"), ("delta_angle", "rad"))
    else:
        raise LogError(
            f"{src}: attribute 'imu:measurement' = {meas!r}: expected 'mean_rate' "
            f"(specific_force, angular_rate) or 'increment' (delta_velocity, delta_angle)"
        )
    t = _var(groups, g, "time", "s", src, ndim=1)
    a = _var(groups, g, names[0][0], names[0][1], src, ndim=2)
    b = _var(groups, g, names[1][0], names[1][1], src, ndim=2)
    for (nm, _), arr in zip(names, (a, b), strict=True):
        if arr.shape != (t.size, 3):
            raise LogError(
                f"{src}: variable 'imu/{nm}' has shape {arr.shape}: expected ({t.size}, 3) "
                f"(time, body axis x/y/z)"
            )
    if t.size < 2:
        raise LogError(f"{src}: 'imu/time' has {t.size} sample(s): expected at least 2")
    return meas, names, t, a, b


def _imu_interval(attrs: dict, t: np.ndarray, src: str, notes: list[str]) -> float:
    """The sample interval (s): the attribute, checked against the stamps, or their median."""
    d_med = float(np.median(np.diff(t)))
    dt = _attr_float(attrs, "sample_interval_s", "imu", src)
    if dt is None:
        dt = d_med
        notes.append(f"imu: no 'sample_interval_s' attribute; using the median interval {dt} s")
    if not dt > 0:
        raise LogError(f"{src}: IMU sample interval {dt!r} s: expected > 0")
    if abs(d_med - dt) > JITTER * dt:
        raise LogError(
            f"{src}: attribute 'imu:sample_interval_s' = {dt} s but the median interval of "
            f"'imu/time' is {d_med} s: expected them to agree"
        )
    return dt


def _imu_grid_index(t: np.ndarray, t0: float, dt: float, src: str) -> np.ndarray:
    """Each sample's interval index ``k`` (0 ends at ``t0 + dt``); refused off the grid."""
    kf = (t - t0) / dt - 1.0
    far = ~(np.abs(kf) < 2.0**62)  # beyond int64 (or NaN): off any sample grid
    if far.any():
        i = int(np.argmax(far))
        raise LogError(
            f"{src}: 'imu/time'[{i}] = {float(t[i])!r} s is {float(kf[i]):.3g} IMU intervals "
            f"from initial_state/time = {t0!r} s: expected samples within the record"
        )
    k = np.rint(kf).astype(np.int64)
    off = np.abs(kf - k)
    if (off > JITTER).any():
        i = int(np.argmax(off > JITTER))
        raise LogError(
            f"{src}: 'imu/time'[{i}] = {float(t[i])!r} s is {off[i] * dt:.6f} s off the sample "
            f"grid initial_state/time + k * {dt} s: expected regular stamps at the end of each "
            f"interval (jitter < {JITTER} interval)"
        )
    if (np.diff(k) < 1).any():
        i = int(np.argmax(np.diff(k) < 1)) + 1
        raise LogError(
            f"{src}: 'imu/time'[{i - 1}] and [{i}] ({float(t[i - 1])!r}, {float(t[i])!r} s) "
            f"fall in the same sample interval: expected one sample per {dt} s"
        )
    return k


def _imu_on_grid(k, a, b, t0, dt, max_gap, src, notes) -> tuple[np.ndarray, np.ndarray]:
    """The samples on every interval 0 .. k[-1]: missing or non-finite ones bridged.

    A gap of at most ``max_gap`` samples holds the last sample (one at the very start, the
    first); a longer one is refused.
    """
    finite = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    n = int(k[-1]) + 1
    if not finite.all():
        notes.append(
            f"imu: {int((~finite).sum())} sample(s) with non-finite values treated as missing"
        )
    if finite.all() and k.size == n:  # the clean case: no copy
        return a, b
    kv = k[finite]
    present = np.zeros(n, bool)
    present[kv] = True
    starts, lengths = _runs(~present)
    if lengths.size and lengths.max() > max_gap:
        j = int(np.argmax(lengths > max_gap))
        s0, ln = int(starts[j]), int(lengths[j])
        raise LogError(
            f"{src}: IMU gap of {ln} samples ({ln * dt:.3f} s) from t = "
            f"{t0 + s0 * dt:.3f} s to {t0 + (s0 + ln) * dt:.3f} s (log time): longer "
            f"than the {max_gap} samples bridged by holding the last sample; split the log "
            f"there or allow longer gaps (max_gap_samples / --max-imu-gap)"
        )
    f = np.empty((n, 3))
    w = np.empty((n, 3))
    f[kv], w[kv] = a[finite], b[finite]
    src_idx = np.where(present, np.arange(n), -1)
    src_idx = np.maximum.accumulate(src_idx)
    src_idx[src_idx < 0] = kv[0]  # a gap at the very start holds the first sample back
    f, w = f[src_idx], w[src_idx]
    if starts.size:
        notes.append(
            f"imu: bridged {starts.size} gap(s) of at most {max_gap} samples by holding "
            f"the last sample: {_fmt_runs(starts, lengths, t0, dt)}"
        )
    return f, w


def _check_imu_samples(t, a, b, names, dt, meas, src) -> None:
    """Refuse a finite IMU sample beyond what any aviation IMU reports (record index, time).

    Non-finite samples are left to the gap handling; a finite spike is not a gap and is never
    bridged silently.
    """
    limits = ((MAX_SPECIFIC_FORCE, "m s-2"), (MAX_ANGULAR_RATE, "rad s-1"))
    scale = dt if meas == "increment" else 1.0
    for (nm, u), arr, (lim, ul) in zip(names, (a, b), limits, strict=True):
        finite = np.isfinite(arr).all(axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            mag = np.linalg.norm(arr, axis=1) / scale
        bad = finite & ~(mag <= lim)
        if not bad.any():
            continue
        i = int(np.argmax(bad))
        per = f" per {dt:g} s interval" if meas == "increment" else ""
        g = f" = {mag[i] / STANDARD_GRAVITY:.4g} g" if ul == "m s-2" else ""
        raise LogError(
            f"{src}: 'imu/{nm}'[{i}] (t = {float(t[i]):.6f} s) = {arr[i].tolist()} {u}{per}: "
            f"magnitude {mag[i]:.4g} {ul}{g}, beyond the {lim:.4g} {ul} that no aviation IMU "
            f"reports (docs/log_format.md): expected a real sample (a corrupted record? it is "
            f"not bridged like a gap: write NaN there to have it bridged, or remove it)"
        )


def _check_imu_magnitudes(f: np.ndarray, w: np.ndarray, dt: float, meas: str, src: str) -> None:
    spe = max(1, int(round(1.0 / dt)))
    nb = f.shape[0] // spe
    if nb == 0:
        fm, wm = f.mean(axis=0, keepdims=True), w.mean(axis=0, keepdims=True)
    else:
        fm = f[: nb * spe].reshape(nb, spe, 3).mean(axis=1)
        wm = w[: nb * spe].reshape(nb, spe, 3).mean(axis=1)
    med_f = float(np.median(np.linalg.norm(fm, axis=1)))
    med_w = float(np.median(np.linalg.norm(wm, axis=1)))
    name_f = "imu/specific_force" if meas == "mean_rate" else "imu/delta_velocity"
    name_w = "imu/angular_rate" if meas == "mean_rate" else "imu/delta_angle"
    lo, hi = SPECIFIC_FORCE_RANGE
    if not lo <= med_f <= hi:
        hint = ""
        if 0.6 < med_f < 1.4:
            hint = " (that looks like units of g: multiply by 9.80665)"
        elif 25 < med_f < 40:
            hint = " (that looks like ft s-2: multiply by 0.3048)"
        elif med_f < 0.5:
            hint = (
                " (that looks like velocity increments labelled as specific force, or "
                "measurement = 'increment' with the wrong sample interval)"
            )
        raise LogError(
            f"{src}: '{name_f}': median magnitude of the 1 s mean specific force is "
            f"{med_f:.4g} m s-2{hint}: expected about 9.8 m s-2 (gravity) for data in m s-2; "
            f"turn the magnitude check off only if the data are known to be right"
        )
    if med_w > MAX_MEDIAN_RATE:
        hint = ""
        if 1e-3 < med_w * math.pi / 180 < 5e-3 or med_w < 0.5:
            hint = (
                f" (that looks like deg s-1: it would be {med_w * math.pi / 180:.3g} rad s-1, "
                f"{med_w * math.pi / 180 / earth.OMEGA_E:.2g} x Earth rate)"
            )
        raise LogError(
            f"{src}: '{name_w}': median magnitude of the 1 s mean angular rate is "
            f"{med_w:.4g} rad s-1, {med_w / earth.OMEGA_E:.0f} x Earth rate{hint}: expected "
            f"below {MAX_MEDIAN_RATE} rad s-1 for mostly straight flight in rad s-1; turn the "
            f"magnitude check off if the vehicle really turns that much"
        )


def _altimeter(
    groups, src, t0, dt, n, x0, notes, check
) -> tuple[np.ndarray, np.ndarray, int, dict]:
    g = "altimeter"
    attrs = dict(groups[g].attrs)
    t = _var(groups, g, "time", "s", src, ndim=1)
    h = _var(groups, g, "height", "m", src, ndim=1)
    if h.shape != t.shape:
        raise LogError(f"{src}: 'altimeter/height' has shape {h.shape}: expected {t.shape}")
    if t.size == 0:
        raise LogError(f"{src}: the altimeter has no readings: the INS vertical channel needs it")
    _check_range(h, *HEIGHT_RANGE, "altimeter/height", "m", src, t, skip_nan=True,
                 why=" above the WGS84 ellipsoid (NaN = no reading)")  # fmt: skip
    t, (h,) = _drop_duplicates(t, [h], "altimeter/time", src, notes)
    interval = _attr_float(attrs, "sample_interval_s", "altimeter", src)
    if interval is None:
        interval = float(np.median(np.diff(t))) if t.size > 1 else dt
        notes.append(f"altimeter: no 'sample_interval_s'; using the median interval {interval} s")
    spa = int(round(interval / dt))
    if spa < 1 or abs(spa * dt - interval) > JITTER * dt:
        raise LogError(
            f"{src}: altimeter interval {interval} s: expected a whole number of IMU "
            f"intervals ({dt} s)"
        )
    kf = (t - t0) / dt
    far = ~(np.abs(kf) < 2.0**62)  # beyond int64 (or NaN): no IMU sample could match it
    if far.any():
        i = int(np.argmax(far))
        raise LogError(
            f"{src}: 'altimeter/time'[{i}] = {float(t[i])!r} s is {float(kf[i]):.3g} IMU "
            f"intervals from initial_state/time = {t0!r} s: expected readings within the record"
        )
    k = np.rint(kf).astype(np.int64)
    off = (np.abs(kf - k) > JITTER) | (k % spa != 0)
    if off.any():
        i = int(np.argmax(off))
        raise LogError(
            f"{src}: 'altimeter/time'[{i}] = {float(t[i])!r} s is off the altimeter grid "
            f"initial_state/time + j * {spa * dt:g} s: expected regular readings"
        )
    m = n // spa
    if m == 0:
        raise LogError(
            f"{src}: the IMU record ({n * dt:g} s) is shorter than one altimeter interval "
            f"({spa * dt:g} s)"
        )
    j = k // spa - 1
    inside = (j >= 0) & (j < m)
    if not inside.all():
        notes.append(
            f"altimeter: dropped {int((~inside).sum())} reading(s) outside the IMU's time span "
            f"({t0 + spa * dt:g} .. {t0 + m * spa * dt:g} s)"
        )
    alt = np.full(m, np.nan)
    alt[j[inside]] = h[inside]
    miss = ~np.isfinite(alt)
    if miss.all():
        raise LogError(f"{src}: no finite altimeter reading inside the IMU's time span")
    if miss.any():
        starts, lengths = _runs(miss)
        notes.append(
            f"altimeter: {int(miss.sum())} missing or non-finite reading(s) in {starts.size} "
            f"gap(s) (longest {int(lengths.max()) * spa * dt:g} s); the INS skips those "
            f"corrections"
        )
    if check:
        first = float(alt[np.argmax(~miss)])
        if abs(first - x0[2]) > MAX_ALTIMETER_OFFSET:
            raise LogError(
                f"{src}: first altimeter reading {first:.1f} m differs from the initial height "
                f"{x0[2]:.1f} m by more than {MAX_ALTIMETER_OFFSET:g} m: expected ellipsoidal "
                f"height in m (feet? a barometric altitude without the geoid?)"
            )
    t_alt = np.arange(spa, n + 1, spa) * dt
    return t_alt, alt, spa, attrs


def _gradiometer(groups, src, t0, dt, n, notes, check) -> tuple[Shots | None, dict]:
    g = "gradiometer"
    if g not in groups:
        return None, {}
    attrs = dict(groups[g].attrs)
    t = _var(groups, g, "time", "s", src, ndim=1)
    s0 = _var(groups, g, "s0", "1", src, ndim=1)
    s1 = _var(groups, g, "s1", "1", src, ndim=1)
    failed = _var(groups, g, "failed", None, src, ndim=1)
    if not (s0.shape == s1.shape == failed.shape == t.shape):
        raise LogError(
            f"{src}: gradiometer s0 {s0.shape}, s1 {s1.shape}, failed {failed.shape}: "
            f"expected the shape of 'gradiometer/time' {t.shape}"
        )
    if t.size == 0:
        raise LogError(
            f"{src}: group '/gradiometer' has no shots: expected at least one (or no "
            f"'/gradiometer' group for a log without shots)"
        )
    if not np.isin(failed, (0, 1)).all():
        i = int(np.argmax(~np.isin(failed, (0, 1))))
        raise LogError(f"{src}: 'gradiometer/failed'[{i}] = {float(failed[i])!r}: expected 0 or 1")
    for nm, sig in (("s0", s0), ("s1", s1)):
        b = _attr_float(attrs, f"bias_{nm}", g, src, 0.0)
        valid = (failed == 0) & np.isfinite(sig)
        bad = valid & ~(np.abs(sig - b) <= MAX_SIGNAL_DEVIATION)
        if bad.any():
            i = int(np.argmax(bad))
            raise LogError(
                f"{src}: 'gradiometer/{nm}'[{i}] (t = {float(t[i]):.6f} s) = {float(sig[i])!r}: "
                f"|S - bias_{nm}| = {abs(float(sig[i]) - b):.4g}, off the unit ellipse by more "
                f"than its radius ({int(bad.sum())} of {int(valid.sum())} valid shots are): "
                f"expected signals normalised by eta N, within {MAX_SIGNAL_DEVIATION:g} of the "
                f"bias {b:g}; flag a bad shot failed = 1"
            )
    t, (s0, s1, failed) = _drop_duplicates(t, [s0, s1, failed], "gradiometer/time", src, notes)
    ti = t - t0
    span = n * dt
    inside = (ti > 0.5 * dt) & (ti <= span + 0.5 * dt)
    if not inside.any():
        raise LogError(
            f"{src}: all {t.size} gradiometer shots ({t[0]:.3f} .. {t[-1]:.3f} s) lie outside "
            f"the IMU's time span ({t0:.3f} .. {t0 + span:.3f} s): expected shots during the "
            f"IMU record (clocks on different time scales?)"
        )
    if not inside.all():
        notes.append(
            f"gradiometer: dropped {int((~inside).sum())} of {t.size} shot(s) outside the IMU's "
            f"time span ({t0:.3f} .. {t0 + span:.3f} s)"
        )
        ti, s0, s1, failed = ti[inside], s0[inside], s1[inside], failed[inside]
    kf = ti / dt
    k = np.rint(kf)
    off = np.abs(kf - k) > 1e-6
    if off.any():
        shift = float(np.abs(kf - k).max() * dt)
        ti = np.where(off, k * dt, ti)
        notes.append(
            f"gradiometer: {int(off.sum())} shot time(s) moved to the nearest IMU sample "
            f"boundary (at most {shift:.6f} s)"
        )
    if (np.diff(k) < 1).any():
        i = int(np.argmax(np.diff(k) < 1)) + 1
        raise LogError(
            f"{src}: gradiometer shots {i - 1} and {i} fall on the same IMU sample boundary: "
            f"expected at most one shot per {dt} s"
        )
    fail = failed.astype(bool)
    nan_sig = ~fail & ~(np.isfinite(s0) & np.isfinite(s1))
    if nan_sig.any():
        notes.append(
            f"gradiometer: {int(nan_sig.sum())} shot(s) with non-finite signals but not "
            f"flagged failed were flagged failed"
        )
        fail = fail | nan_sig
    s0 = np.where(fail, np.nan, s0)
    s1 = np.where(fail, np.nan, s1)
    if check and (~fail).any():
        b0 = _attr_float(attrs, "bias_s0", g, src, 0.0)
        b1 = _attr_float(attrs, "bias_s1", g, src, 0.0)
        dev = np.maximum(np.abs(s0[~fail] - b0), np.abs(s1[~fail] - b1))
        frac = float(np.mean(dev > 1.5))
        if frac > 0.01:
            raise LogError(
                f"{src}: {frac:.0%} of the valid gradiometer signals have |S - bias| > 1.5 "
                f"(largest {dev.max():.4g}): expected signals normalised by eta N, in about "
                f"[-1, 1] around the biases"
            )
    shots = Shots(t=ti, s0=s0, s1=s1, failed=fail)
    return shots, attrs


def _truth(groups, src, t0) -> LogTruth | None:
    g = "truth"
    if g not in groups:
        return None
    t = _var(groups, g, "time", "s", src, ndim=1)
    lat = _var(groups, g, "latitude", "rad", src, ndim=1, angle=True)
    lon = _var(groups, g, "longitude", "rad", src, ndim=1, angle=True)
    h = _var(groups, g, "height", "m", src, ndim=1)
    if not (lat.shape == lon.shape == h.shape == t.shape):
        raise LogError(
            f"{src}: truth latitude {lat.shape}, longitude {lon.shape}, height {h.shape}: "
            f"expected the shape of 'truth/time' {t.shape}"
        )
    if t.size == 0:
        raise LogError(
            f"{src}: group '/truth' has no epochs: expected at least one (or no '/truth' group "
            f"for a log without truth)"
        )
    dup = _check_times(t, "truth/time", src)
    if dup.size:
        i = int(dup[0])
        raise LogError(
            f"{src}: 'truth/time'[{i}] = {float(t[i])!r} s repeats [{i - 1}]: expected strictly "
            f"increasing epochs (one truth record per epoch)"
        )
    _check_range(lat, -math.pi / 2, math.pi / 2, "truth/latitude", "rad", src, t,
                 why=" (degrees must say units = 'degrees_north')")  # fmt: skip
    _check_range(lon, -2 * math.pi, 2 * math.pi, "truth/longitude", "rad", src, t,
                 why=" (degrees must say units = 'degrees_east')")  # fmt: skip
    _check_range(h, *HEIGHT_RANGE, "truth/height", "m", src, t,
                 why=" above the WGS84 ellipsoid")  # fmt: skip
    ds = groups[g]
    v = _var(groups, g, "velocity", "m s-1", src) if "velocity" in ds else None
    C = _var(groups, g, "C_nb", "1", src) if "C_nb" in ds else None
    if v is not None:
        if v.shape != (t.size, 3):
            raise LogError(
                f"{src}: 'truth/velocity' has shape {v.shape}: expected ({t.size}, 3) (time, NED)"
            )
        _check_speed(v, "truth/velocity", src, t)
    if C is not None:
        if C.shape != (t.size, 3, 3):
            raise LogError(
                f"{src}: 'truth/C_nb' has shape {C.shape}: expected ({t.size}, 3, 3) "
                f"(time, row, col)"
            )
        bad = ~np.isfinite(C).reshape(t.size, 9).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise LogError(
                f"{src}: 'truth/C_nb'[{i}] (t = {float(t[i]):.6f} s) = {C[i].tolist()}: "
                f"expected a finite rotation matrix"
            )
    return LogTruth(t=t - t0, lla=np.stack([lat, lon, h], axis=-1), v_n=v, C_nb=C)


# ---------------------------------------------------------------------------- scenario


def _base_scenario(root: dict, scenario: Scenario | None, src: str, notes: list[str]):
    text = root.get("scenario_toml")
    if scenario is not None:
        return scenario, text
    if text:
        try:
            return from_dict(tomllib.loads(str(text)), f"{src}:scenario_toml"), str(text)
        except (tomllib.TOMLDecodeError, ScenarioError) as exc:
            raise LogError(f"{src}: root attribute 'scenario_toml' is invalid: {exc}") from None
    notes.append(
        f"no scenario in the log: estimator settings from the shipped '{DEFAULT_SCENARIO}' scenario"
    )
    return load(DEFAULT_SCENARIO), None


def _same(a: float, b: float) -> bool:
    return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))


def _estimator_scenario(
    base: Scenario, dt: float, spa: int, imu_a: dict, alt_a: dict, grad_a: dict, src, notes
) -> Scenario:
    """The base scenario with its sensor sections replaced by the log's constants."""
    d = base.to_dict()
    _ins_from_log(d["ins"], dt, imu_a, src, notes)
    _altimeter_from_log(d["altimeter"], 1.0 / (spa * dt), alt_a, src, notes)
    scale = _gradiometer_from_log(d["gradiometer"], grad_a, src, notes) if grad_a else None
    try:
        s = from_dict(d, base.source)
    except ScenarioError as exc:
        raise LogError(f"{src}: the log's sensor constants are invalid: {exc}") from None
    if grad_a and scale is not None and not math.isclose(phase_scale(s.gradiometer), scale,
                                                         rel_tol=1e-9):  # fmt: skip
        raise LogError(
            f"{src}: gradiometer 'phase_scale_rad_s2' = {scale} disagrees with the physical "
            f"constants (k_eff dz T^2 = {phase_scale(s.gradiometer)}): expected them to agree"
        )
    return s


def _ins_from_log(ins: dict, dt: float, imu_a: dict, src: str, notes: list[str]) -> None:
    """Set the scenario's ``[ins]`` (a dict, in place) from the IMU's interval and attributes."""
    rate = 1.0 / dt
    if not _same(ins["rate_hz"], rate):
        ins["rate_hz"] = rate
    missing = [k for k in INS_KEYS if k not in imu_a]
    for k in INS_KEYS:
        if k in imu_a:
            ins[k] = _attr_float(imu_a, k, "imu", src)
    if missing:
        notes.append(
            f"imu: error-model attribute(s) {missing} missing; the smoother's noise model uses "
            f"the scenario's [ins] values for them"
        )


def _altimeter_from_log(alt: dict, rate: float, alt_a: dict, src: str, notes: list[str]) -> None:
    """Set the scenario's ``[altimeter]`` (a dict, in place) from the log's rate and noise."""
    if not _same(alt["rate_hz"], rate):
        alt["rate_hz"] = rate
    if "noise_m" in alt_a:
        alt["noise_m"] = _attr_float(alt_a, "noise_m", "altimeter", src)
    else:
        notes.append(f"altimeter: no 'noise_m' attribute; using the scenario's {alt['noise_m']} m")


def _gradiometer_from_log(gd: dict, grad_a: dict, src: str, notes: list[str]) -> float | None:
    """Set the scenario's ``[gradiometer]`` (a dict, in place) from the log's attributes.

    Returns the log's ``phase_scale_rad_s2`` (None if it gives none), for the caller to check
    against the physical constants once the scenario is built.
    """
    for k in GRAD_KEYS:
        if k in grad_a:
            gd[k] = _attr_float(grad_a, k, "gradiometer", src)
    if "mount" in grad_a:  # how the axis moves: the scenario's schema checks the name
        gd["mount"] = str(grad_a["mount"])
    scale = _attr_float(grad_a, "phase_scale_rad_s2", "gradiometer", src)
    if not all(k in grad_a for k in GRAD_PHYSICAL):
        if scale is None:
            raise LogError(
                f"{src}: gradiometer constants: expected either all of {list(GRAD_PHYSICAL)} "
                f"or 'phase_scale_rad_s2' (rad per s^-2) as attributes of '/gradiometer'"
            )
        # Express the given phase scale through the recoil velocity (the rest kept).
        gd["recoil_velocity_mps"] = (
            scale * HBAR / (gd["atom_mass_kg"] * gd["baseline_m"] * gd["pulse_separation_s"] ** 2)
        )
    if "atom_number" not in grad_a:
        gd["atom_number"] = _atom_number_from_sigma(gd, grad_a, src)
    for k in ("bias_s0", "bias_s1"):
        if k not in grad_a:
            gd[k] = 0.0
            notes.append(f"gradiometer: no '{k}' attribute; assumed 0")
    rate_g = _attr_float(grad_a, "rate_hz", "gradiometer", src)
    if rate_g is not None:
        gd["rate_hz"] = rate_g
    return scale


def _atom_number_from_sigma(gd: dict, grad_a: dict, src: str) -> float:
    """The atom number from the log's signal noise ``sigma_s^2 = 1/N + phase_noise^2``."""
    sig = _attr_float(grad_a, "sigma_s", "gradiometer", src)
    if sig is None:
        raise LogError(
            f"{src}: gradiometer noise: expected 'atom_number' (and 'phase_noise_rad') "
            f"or 'sigma_s' as attributes of '/gradiometer'"
        )
    var = sig**2 - gd["phase_noise_rad"] ** 2
    if var <= 0:
        raise LogError(
            f"{src}: gradiometer 'sigma_s' = {sig} is not above 'phase_noise_rad' = "
            f"{gd['phase_noise_rad']}: expected sigma_s^2 = 1/N + phase_noise^2"
        )
    return 1.0 / var


# ---------------------------------------------------------------------------- parse


def parse_groups(
    groups: dict[str, xr.Dataset],
    source: str = "<log>",
    *,
    max_gap_samples: int = MAX_GAP_SAMPLES,
    check_magnitudes: bool = True,
    scenario: Scenario | None = None,
    overrides: dict | None = None,
) -> FlightLog:
    """Validate a log's groups (in memory) into a :class:`FlightLog`; see :func:`read_log`."""
    if isinstance(max_gap_samples, bool) or not isinstance(max_gap_samples, int | np.integer):
        raise LogError(f"max_gap_samples = {max_gap_samples!r}: expected an integer >= 0")
    if max_gap_samples < 0:
        raise LogError(f"max_gap_samples = {max_gap_samples!r}: expected an integer >= 0")
    src = source
    notes: list[str] = []
    root = _root(groups, src)
    t0, x0, sig = _initial_state(groups, src, notes)
    dt, f, w, imu_a = _imu(groups, src, t0, int(max_gap_samples), notes)
    if check_magnitudes:
        _check_imu_magnitudes(f, w, dt, imu_a["measurement"], src)
    n = f.shape[0]
    t_alt, alt_h, spa, alt_a = _altimeter(groups, src, t0, dt, n, x0, notes, check_magnitudes)
    shots, grad_a = _gradiometer(groups, src, t0, dt, n, notes, check_magnitudes)
    truth = _truth(groups, src, t0)
    base, toml_text = _base_scenario(root, scenario, src, notes)
    est_scen = _estimator_scenario(base, dt, spa, imu_a, alt_a, grad_a, src, notes)
    if overrides:
        try:
            est_scen = est_scen.with_overrides(overrides)
        except ScenarioError as exc:
            raise LogError(f"{src}: {exc}") from None
        sensor = sorted(k for k in overrides if k.split(".")[0] in SENSOR_SECTIONS)
        if sensor:
            notes.append(f"sensor constants overridden for the estimators: {sensor}")
    seed = root.get("seed")
    idx = root.get("flight_index")
    if seed is None:
        seed = est_scen.seed
        notes.append(f"no 'seed' attribute: the estimators' random streams use seed {seed}")
    if idx is None:
        idx = 0
        notes.append("no 'flight_index' attribute: the estimators' random streams use flight 0")
    try:
        seed, idx = int(seed), int(idx)
    except (TypeError, ValueError):
        raise LogError(
            f"{src}: root attributes seed = {seed!r}, flight_index = {idx!r}: expected integers"
        ) from None
    if seed < 0 or idx < 0:
        raise LogError(f"{src}: seed = {seed}, flight_index = {idx}: expected integers >= 0")
    told = sig if len(sig) == 3 and all(np.all(v > 0) for v in sig.values()) else None
    data = SensorData(
        dt=dt, f_ib_b=f, omega_ib_b=w, t_alt=t_alt, alt_h=alt_h, x0=x0, shots=shots,
        x0_sigma=told,
    )  # fmt: skip
    return FlightLog(
        source=src,
        data=data,
        scenario=est_scen,
        scenario_toml=toml_text,
        seed=seed,
        flight_index=idx,
        time_origin=t0,
        initial_sigma=sig,
        truth=truth,
        notes=tuple(notes),
    )
