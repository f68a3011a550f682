"""Flight logs as netCDF: build the groups of a flight, write them, read and validate a log."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import xarray as xr

from gravfg._version import __version__
from gravfg.config import INITIAL_SIGMAS, Scenario, to_toml
from gravfg.instrument import k_eff, phase_scale, sigma_s
from gravfg.logs.schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    GRAD_KEYS,
    GRAD_TEXT_KEYS,
    GROUPS,
    INS_KEYS,
    MAX_GAP_SAMPLES,
    FlightLog,
    LogError,
)
from gravfg.logs.validation import parse_groups
from gravfg.types import SensorData

# ============================================================================ writing


def _v(dims, values, units: str, long_name: str, **attrs) -> tuple:
    return (dims, values, {"units": units, "long_name": long_name, **attrs})


def flight_groups(
    scenario: Scenario,
    data: SensorData,
    *,
    flight_index: int,
    truth=None,
    measurement: str = "mean_rate",
    initial_sigma: dict | None = None,
    history: str | None = None,
) -> dict[str, xr.Dataset]:
    """A flight's log as one ``xarray.Dataset`` per group (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
        The scenario simulated (stored as TOML; supplies the sensor constants).
    data : SensorData
        The flight's sensor data (times since the start of the flight, s).
    flight_index : int
        Monte Carlo index of the flight; with ``scenario.seed`` it selects the estimators'
        random streams.
    truth : Truth, optional
        Written to the ``truth`` group, apart from the sensor data.
    measurement : {"mean_rate", "increment"}
        Store interval-mean specific force and angular rate, or velocity and angle
        increments.
    initial_sigma : dict, optional
        ``position``, ``velocity``, ``attitude`` sigmas (NED, m, m/s, rad); default the ones
        the data carry (``data.x0_sigma``: the scenario's ``[alignment]``), else the paper's
        softened perfect alignment.
    history : str, optional
        Appended to the CF ``history`` attribute.

    Returns
    -------
    dict of str to xarray.Dataset
        Keys ``""`` (root), ``imu``, ``gradiometer`` (when shots exist), ``altimeter``,
        ``initial_state`` and ``truth`` (when given).
    """
    if measurement not in ("mean_rate", "increment"):
        raise LogError(f"measurement = {measurement!r}: expected 'mean_rate' or 'increment'")
    dt = float(data.dt)
    n = data.f_ib_b.shape[0]
    root = xr.Dataset(
        attrs={
            "Conventions": "CF-1.10",
            "title": f"gravfg flight log: {scenario.name}, flight {flight_index}",
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "source": f"gravfg {__version__} simulate",
            "history": history or f"written by gravfg {__version__}",
            "frames": "n = North-East-Down; b = body, x forward, y right, z down",
            "time_convention": "all times are seconds on the log's clock; "
            "initial_state/time is the start of the first IMU interval",
            "scenario_name": scenario.name,
            "scenario_toml": to_toml(scenario),
            "seed": int(scenario.seed),
            "flight_index": int(flight_index),
            "gravfg_version": __version__,
        }
    )
    t_imu = (np.arange(n) + 1.0) * dt
    axis = {"body_axis": ("body_axis", np.array(["x", "y", "z"]), {"long_name": "body axis"})}
    ins_attrs = {k: float(getattr(scenario.ins, k)) for k in INS_KEYS}
    if measurement == "mean_rate":
        imu_vars = {
            "specific_force": _v(
                ("time", "body_axis"),
                data.f_ib_b,
                "m s-2",
                "specific force, mean over the sample interval, body frame",
            ),
            "angular_rate": _v(
                ("time", "body_axis"),
                data.omega_ib_b,
                "rad s-1",
                "angular rate of the body w.r.t. inertial space, mean over the interval",
            ),
        }
    else:
        imu_vars = {
            "delta_velocity": _v(
                ("time", "body_axis"),
                data.f_ib_b * dt,
                "m s-1",
                "integrated specific force over the sample interval, body frame",
            ),
            "delta_angle": _v(
                ("time", "body_axis"),
                data.omega_ib_b * dt,
                "rad",
                "integrated angular rate over the sample interval, body frame",
            ),
        }
    imu = xr.Dataset(
        imu_vars,
        coords={
            "time": ("time", t_imu, {"units": "s", "long_name": "end of the sample interval"}),
            **axis,
        },
        attrs={
            "measurement": measurement,
            "sample_interval_s": dt,
            "sample_convention": "sample k covers (time[k] - sample_interval_s, time[k]]",
            "error_model": "1-sigma per-flight errors; keys as in the scenario's [ins] section",
            **ins_attrs,
        },
    )
    groups = {"": root, "imu": imu}
    if data.shots is not None:
        g = scenario.gradiometer
        sh = data.shots
        grad_attrs = {k: float(getattr(g, k)) for k in GRAD_KEYS}
        grad_attrs.update({k: str(getattr(g, k)) for k in GRAD_TEXT_KEYS})
        grad_attrs.update(
            rate_hz=float(g.rate_hz),
            k_eff_rad_m=k_eff(g),
            phase_scale_rad_s2=phase_scale(g),
            sigma_s=sigma_s(g),
            signal_model="S0 = sin(u) + bias_s0, S1 = sin(u - phase_scale_rad_s2 * dgz_dz) "
            "+ bias_s1, normalised by eta N, noise sigma_s",
        )
        groups["gradiometer"] = xr.Dataset(
            {
                "s0": _v("shot", np.asarray(sh.s0, float), "1", "normalised signal S0"),
                "s1": _v("shot", np.asarray(sh.s1, float), "1", "normalised signal S1"),
                "failed": (
                    "shot",
                    np.asarray(sh.failed, bool).astype(np.int8),
                    {
                        "long_name": "measurement failed (no signal)",
                        "flag_values": np.array([0, 1], np.int8),
                        "flag_meanings": "valid failed",
                    },
                ),
            },
            coords={"time": ("shot", np.asarray(sh.t, float), {"units": "s", "long_name": "shot"})},
            attrs=grad_attrs,
        )
    spa = data.steps_per_alt
    groups["altimeter"] = xr.Dataset(
        {
            "height": _v(
                "time",
                np.asarray(data.alt_h, float),
                "m",
                "altimeter reading of height above the WGS84 ellipsoid",
            )
        },
        coords={"time": ("time", np.asarray(data.t_alt, float), {"units": "s"})},
        attrs={"noise_m": float(scenario.altimeter.noise_m), "sample_interval_s": spa * dt},
    )
    x0 = np.asarray(data.x0, float)
    if initial_sigma is None and data.x0_sigma is not None:
        initial_sigma = data.x0_sigma
    if initial_sigma is None:
        initial_sigma = {k: np.full(3, float(v)) for k, v in INITIAL_SIGMAS.items()}
    ned = {"ned_axis": ("ned_axis", np.array(["N", "E", "D"]), {"long_name": "NED axis"})}
    groups["initial_state"] = xr.Dataset(
        {
            "time": _v((), 0.0, "s", "epoch of the initial state"),
            "latitude": _v((), x0[0], "rad", "geodetic latitude"),
            "longitude": _v((), x0[1], "rad", "longitude"),
            "height": _v((), x0[2], "m", "height above the WGS84 ellipsoid"),
            "velocity": _v("ned_axis", x0[3:6], "m s-1", "velocity w.r.t. the Earth, NED"),
            "C_nb": _v(("row", "col"), x0[6:15].reshape(3, 3), "1", "body-to-NED rotation"),
            "sigma_position": _v(
                "ned_axis", np.asarray(initial_sigma["position"], float), "m", "1-sigma"
            ),
            "sigma_velocity": _v(
                "ned_axis", np.asarray(initial_sigma["velocity"], float), "m s-1", "1-sigma"
            ),
            "sigma_attitude": _v(
                "ned_axis",
                np.asarray(initial_sigma["attitude"], float),
                "rad",
                "1-sigma of the attitude error (rotation vector, NED)",
            ),
        },
        coords=ned,
    )
    if truth is not None:
        tv = {
            "latitude": _v("time", truth.lla[:, 0], "rad", "true geodetic latitude"),
            "longitude": _v("time", truth.lla[:, 1], "rad", "true longitude"),
            "height": _v("time", truth.lla[:, 2], "m", "true ellipsoidal height"),
            "velocity": _v(("time", "ned_axis"), truth.v_n, "m s-1", "true velocity, NED"),
            "C_nb": _v(("time", "row", "col"), truth.C_nb, "1", "true body-to-NED rotation"),
        }
        if data.shots is not None and truth.shots is not None:
            tv["shot_dphi"] = _v(
                "shot", truth.shots.dphi, "rad", "true phase difference of each shot"
            )
            tv["shot_laser_phase"] = _v(
                "shot", truth.shots.laser_phase, "rad", "true common laser phase of each shot"
            )
        groups["truth"] = xr.Dataset(
            tv,
            coords={
                "time": ("time", np.asarray(truth.t, float), {"units": "s"}),
                "shot_time": (
                    "shot",
                    np.asarray(data.shots.t, float) if data.shots is not None else np.zeros(0),
                    {"units": "s"},
                ),
                **ned,
            },
            attrs={
                "comment": "truth: never read by the estimators, only by the evaluation",
                "length_m": float(truth.length_m),
                "route_length_m": float(truth.route_length_m),
            },
        )
    return groups


def write_log(path: str | Path, groups: dict[str, xr.Dataset]) -> Path:
    """Write a log's groups to one netCDF-4 file (atomically: temporary name, then rename).

    Parameters
    ----------
    path : path
        Output file (``.nc``).
    groups : dict
        From :func:`flight_groups` (key ``""`` is the root group).

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        mode = "w"
        for name, ds in groups.items():
            enc = {v: {"zlib": False} for v in ds.data_vars}
            ds.to_netcdf(tmp, mode=mode, group=name or None, engine="netcdf4", encoding=enc)
            mode = "a"
        os.replace(tmp, path)
    except BaseException:  # a failed (or interrupted) write leaves neither the log nor its tmp
        tmp.unlink(missing_ok=True)
        raise
    return path


# ============================================================================ reading


def open_groups(path: str | Path) -> dict[str, xr.Dataset]:
    """Load every group of a netCDF log into memory (no validation).

    Raises
    ------
    LogError
        If the file does not exist or is not a netCDF-4 file with the log's groups.
    """
    import netCDF4

    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file: expected a gravfg flight log (.nc, or a CSV .toml)")
    try:
        with netCDF4.Dataset(p) as nc:
            present = set(nc.groups)
            root_attrs = {k: nc.getncattr(k) for k in nc.ncattrs()}
    except OSError as exc:
        raise LogError(f"{p}: not a netCDF file ({exc}): expected a gravfg flight log") from None
    groups: dict[str, xr.Dataset] = {"": xr.Dataset(attrs=root_attrs)}
    for g in GROUPS:
        if g in present:
            with xr.open_dataset(
                p, group=g, engine="netcdf4", decode_times=False, decode_timedelta=False
            ) as ds:
                groups[g] = ds.load()
    return groups


def read_log(
    path: str | Path,
    *,
    max_gap_samples: int = MAX_GAP_SAMPLES,
    check_magnitudes: bool = True,
    scenario: Scenario | None = None,
    overrides: dict | None = None,
) -> FlightLog:
    """Read and validate a flight log (netCDF, or the TOML/JSON header of the CSV variant).

    Parameters
    ----------
    path : path
        ``.nc`` file, or the ``.toml`` / ``.json`` header of a CSV log.
    max_gap_samples : int
        Longest IMU gap (consecutive missing or non-finite samples) bridged by holding the
        last sample; longer gaps are refused.
    check_magnitudes : bool
        Check that the specific force looks like m/s^2 (gravity) and the angular rate like
        rad/s (Earth rate), that the altimeter agrees with the initial height and that the
        shot signals are normalised; turn off only for data known to violate them.
    scenario : Scenario, optional
        Estimator settings to use instead of the log's embedded scenario.
    overrides : dict, optional
        ``{"section.key": value}`` applied last to the estimator scenario; an override of a
        sensor constant (``ins``, ``altimeter``, ``gradiometer``) wins over the log's and is
        reported in the notes.

    Returns
    -------
    FlightLog

    Raises
    ------
    LogError
        Naming the file, the variable, the value seen and what was expected.
    """
    p = Path(path)
    if p.suffix.lower() in (".toml", ".json"):
        from gravfg.logs.tables import open_csv_groups

        groups = open_csv_groups(p)
    else:
        groups = open_groups(p)
    return parse_groups(
        groups,
        str(p),
        max_gap_samples=max_gap_samples,
        check_magnitudes=check_magnitudes,
        scenario=scenario,
        overrides=overrides,
    )
