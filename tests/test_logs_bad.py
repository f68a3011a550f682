"""Bad logs: each defect is a clear error or a reported, documented handling."""

import math
import warnings

import numpy as np
import pytest
import xarray as xr

from gravfg import config
from gravfg.logs import LogError, flight_groups, parse_groups, read_log, write_log
from gravfg.logs.smooth import MapCoverageError, smooth
from gravfg.maps import default_database
from gravfg.runs import runner

FLIGHT = 0


@pytest.fixture(scope="module")
def clean():
    s = config.load("liverpool_toulouse", {"route.duration_s": 120})
    truth, data = runner.simulate_flight(s, FLIGHT, default_database())
    return s, data, flight_groups(s, data, flight_index=FLIGHT, truth=truth)


@pytest.fixture
def g(clean):
    """A fresh deep copy of the clean log's groups."""
    return {k: v.copy(deep=True) for k, v in clean[2].items()}


def _parse(g, **kw):
    return parse_groups(g, "bad.nc", **kw)


def _imu_time(g, t):
    g["imu"] = g["imu"].assign_coords(time=("time", t, g["imu"]["time"].attrs))


def _drop_imu(g, idx):
    keep = np.ones(g["imu"].sizes["time"], bool)
    keep[idx] = False
    g["imu"] = g["imu"].isel(time=keep)


def _notes(log) -> str:
    return "\n".join(log.notes)


# ------------------------------------------------------------------ time stamps


def test_non_monotonic_imu_time_is_refused(g):
    t = g["imu"]["time"].values.copy()
    t[500], t[501] = t[501], t[500]
    _imu_time(g, t)
    with pytest.raises(LogError, match=r"'imu/time' is not increasing: \[501\] = 5.01"):
        _parse(g)


def test_identical_duplicate_is_dropped_and_reported(g, clean):
    imu = g["imu"]
    g["imu"] = xr.concat([imu.isel(time=slice(0, 301)), imu.isel(time=slice(300, None))], "time")
    log = _parse(g)
    assert "dropped 1 record(s) duplicating" in _notes(log) and "3.01" in _notes(log)
    assert np.array_equal(log.data.f_ib_b, clean[1].f_ib_b)


def test_conflicting_duplicate_is_refused(g):
    imu = g["imu"]
    dup = imu.isel(time=slice(300, 301)).copy(deep=True)
    dup["specific_force"][:] += 0.1
    g["imu"] = xr.concat([imu.isel(time=slice(0, 301)), dup, imu.isel(time=slice(301, None))],
                         "time")  # fmt: skip
    with pytest.raises(LogError, match="duplicated time stamp 3.01.* with different values"):
        _parse(g)


def test_jittered_stamps_off_grid_are_refused(g):
    t = g["imu"]["time"].values.copy()
    t[10] += 0.004  # 0.4 interval
    _imu_time(g, t)
    with pytest.raises(LogError, match=r"'imu/time'\[10\].*off the sample grid"):
        _parse(g)


# ------------------------------------------------------------------ gaps and NaN


def test_short_imu_gap_is_bridged_by_holding_the_last_sample(g, clean):
    _drop_imu(g, [1000, 1001, 1002])
    log = _parse(g)
    f, f0 = log.data.f_ib_b, clean[1].f_ib_b
    assert f.shape == f0.shape
    assert (f[1000:1003] == f0[999]).all() and (
        log.data.omega_ib_b[1002] == clean[1].omega_ib_b[999]
    ).all()
    assert np.array_equal(f[1003:], f0[1003:])
    assert "bridged 1 gap(s)" in _notes(log) and "t = 10.000 s (3 samples)" in _notes(log)


def test_long_imu_gap_is_refused_with_time_and_length(g):
    _drop_imu(g, np.arange(2000, 2050))
    with pytest.raises(LogError, match=r"IMU gap of 50 samples \(0.500 s\) from t = 20.000 s"):
        _parse(g)
    assert _parse(g, max_gap_samples=50).data.f_ib_b.shape[0] == 12000  # when allowed


def test_gap_at_the_end_shortens_the_record_and_drops_late_shots(g):
    _drop_imu(g, np.arange(11000, 12000))
    log = _parse(g)
    assert log.duration_s == 110.0
    assert "dropped 10 of 120 shot(s) outside the IMU's time span" in _notes(log)
    assert "altimeter: dropped 10 reading(s)" in _notes(log)


def test_nan_samples_are_missing_samples(g, clean):
    g["imu"]["angular_rate"][700, 1] = np.nan
    g["imu"]["specific_force"][701, 2] = np.inf
    log = _parse(g)
    assert "2 sample(s) with non-finite values treated as missing" in _notes(log)
    assert (log.data.omega_ib_b[700:702] == clean[1].omega_ib_b[699]).all()
    g["imu"]["specific_force"][800:820] = np.nan
    with pytest.raises(LogError, match="IMU gap of 20 samples"):
        _parse(g)


def test_missing_altimeter_readings_become_no_reading(g):
    g["altimeter"]["height"][[5, 6, 40]] = np.nan
    log = _parse(g)
    assert np.isnan(log.data.alt_h[[5, 6, 40]]).all()
    assert "3 missing or non-finite reading(s) in 2 gap(s)" in _notes(log)


def test_unflagged_nan_shots_are_flagged_failed(g):
    g["gradiometer"]["s0"][7] = np.nan
    log = _parse(g)
    assert log.data.shots.failed[7] and np.isnan(log.data.shots.s1[7])
    assert "1 shot(s) with non-finite signals but not flagged failed" in _notes(log)


def test_nan_time_stamp_is_refused(g):
    t = g["altimeter"]["time"].values.copy()
    t[3] = np.nan
    g["altimeter"] = g["altimeter"].assign_coords(time=("time", t, {"units": "s"}))
    with pytest.raises(LogError, match=r"'altimeter/time'\[3\] = nan"):
        _parse(g)


def test_altimeter_time_beyond_any_imu_sample_is_refused(g):
    """A last reading stamped 1e300 s (increasing, finite): before, its offset in IMU intervals
    overflowed int64 with a RuntimeWarning (the fuzz suite found it) before being refused."""
    t = g["altimeter"]["time"].values.copy()
    t[-1] = 1e300
    g["altimeter"] = g["altimeter"].assign_coords(time=("time", t, {"units": "s"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(LogError, match=r"'altimeter/time'\[\d+\] = 1e\+300 s is .* IMU"):
            _parse(g)


def test_imu_time_beyond_int64_is_refused(g):
    """An IMU stamp of 1e300 s: before, an int64 cast overflowed (RuntimeWarning, found by the
    fuzz suite in CI) before the log was refused; now it is refused by name."""
    t = g["imu"]["time"].values.copy()
    t[-1] = 1e300
    _imu_time(g, t)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(LogError, match=r"'imu/time'\[\d+\] = 1e\+300 s"):
            _parse(g)


# ------------------------------------------------------------------ units


def test_missing_units_are_refused(g):
    del g["imu"]["angular_rate"].attrs["units"]
    with pytest.raises(LogError, match="'imu/angular_rate' has no 'units' attribute.*rad s-1"):
        _parse(g)


def test_wrong_units_are_refused_with_a_hint(g):
    g["imu"]["angular_rate"].attrs["units"] = "deg/s"
    with pytest.raises(LogError, match="units 'deg/s' .*degrees per second.*expected 'rad s-1'"):
        _parse(g)


def test_degrees_per_second_labelled_rad_s_is_caught_by_magnitude(g):
    g["imu"]["angular_rate"].values[:] = np.degrees(g["imu"]["angular_rate"].values)
    with pytest.raises(LogError, match=r"angular_rate.*x Earth rate.*looks like deg s-1"):
        _parse(g)


def test_specific_force_in_g_is_caught_by_magnitude(g):
    g["imu"]["specific_force"].values[:] /= 9.80665
    with pytest.raises(LogError, match="looks like units of g"):
        _parse(g)
    _parse(g, check_magnitudes=False)  # the check can be turned off


def test_altimeter_in_feet(g):
    g["altimeter"]["height"].attrs["units"] = "ft"
    with pytest.raises(LogError, match="units 'ft' .*feet"):
        _parse(g)
    g["altimeter"]["height"].attrs["units"] = "m"
    g["altimeter"]["height"].values[:] /= 0.3048
    with pytest.raises(LogError, match="differs from the initial height"):
        _parse(g)


def test_latitude_in_degrees_is_accepted_when_declared(g, clean):
    st = g["initial_state"]
    st["latitude"] = ((), math.degrees(float(st["latitude"])), {"units": "degrees_north"})
    assert _parse(g).data.x0[0] == pytest.approx(clean[1].x0[0], rel=1e-15)
    st["latitude"] = ((), math.degrees(float(clean[1].x0[0])), {"units": "rad"})
    with pytest.raises(LogError, match="expected .lat. <= pi/2"):
        _parse(g)


def test_unnormalised_shot_signals_are_refused(g):
    g["gradiometer"]["s0"].values[:] *= 1e3
    with pytest.raises(LogError, match="expected signals normalised"):
        _parse(g)


# ------------------------------------------------------------------ shots, structure


def test_shots_outside_the_imu_span(g):
    t = g["gradiometer"]["time"].values + 1000.0
    g["gradiometer"] = g["gradiometer"].assign_coords(time=("shot", t, {"units": "s"}))
    with pytest.raises(LogError, match="all 120 gradiometer shots .* outside the IMU's time span"):
        _parse(g)


def test_missing_sensor_constants_are_refused(g):
    for k in ("recoil_velocity_mps", "phase_scale_rad_s2"):
        del g["gradiometer"].attrs[k]
    with pytest.raises(LogError, match="either all of .* or 'phase_scale_rad_s2'"):
        _parse(g)


def test_phase_scale_alone_is_enough(g, clean):
    for k in ("atom_mass_kg", "recoil_velocity_mps", "baseline_m", "pulse_separation_s"):
        del g["gradiometer"].attrs[k]
    from gravfg.instrument import phase_scale

    log = _parse(g)
    assert phase_scale(log.scenario.gradiometer) == pytest.approx(
        phase_scale(clean[0].gradiometer), rel=1e-12
    )


def test_not_a_log(tmp_path, g):
    g[""].attrs["format"] = "something else"
    with pytest.raises(LogError, match="root attribute 'format'"):
        _parse(g)
    p = tmp_path / "x.nc"
    xr.Dataset({"a": ("x", [1.0])}).to_netcdf(p)
    with pytest.raises(LogError, match="'format' = None"):
        read_log(p)
    (tmp_path / "y.nc").write_bytes(b"garbage")
    with pytest.raises(LogError, match="not a netCDF file"):
        read_log(tmp_path / "y.nc")


def test_missing_group_and_bad_attitude(g):
    bad = dict(g)
    del bad["altimeter"]
    with pytest.raises(LogError, match="group '/altimeter' is missing"):
        _parse(bad)
    g["initial_state"]["C_nb"].values[0, 0] = 2.0
    with pytest.raises(LogError, match="'initial_state/C_nb' is not a rotation"):
        _parse(g)


# ------------------------------------------------------------------ map coverage


def test_map_that_does_not_cover_the_initial_position(g):
    g["initial_state"]["latitude"] = ((), math.radians(30.0), {"units": "rad"})
    g["altimeter"]["height"].values[:] = g["altimeter"]["height"].values  # unchanged
    log = _parse(g)
    with pytest.raises(MapCoverageError, match="the initial position.*outside every layer"):
        smooth(log, ["ins", "pf"], default_database())


def test_map_that_the_ins_track_leaves(g):
    # 11 km north of the embedded grid's southern edge (42.5 N), flying south-south-east
    g["initial_state"]["latitude"] = ((), math.radians(42.6), {"units": "rad"})
    log = _parse(g)
    with pytest.raises(MapCoverageError, match=r"INS-propagated position at t = \d+ s"):
        smooth(log, ["pf"], default_database())


def test_smooth_cli_reports_a_bad_log(tmp_path, g, capsys):
    from gravfg import cli

    g["imu"]["specific_force"].attrs["units"] = "g"
    p = write_log(tmp_path / "bad.nc", g)
    assert cli.main(["smooth", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "gravfg: error:" in err and "units of g" in err and str(p) in err


def test_estimators_that_need_shots(g):
    del g["gradiometer"]
    log = _parse(g)
    assert log.data.shots is None
    with pytest.raises(LogError, match=r"estimators \['pf'\] need gradiometer shots"):
        smooth(log, ["ins", "pf"], default_database())
    smooth(log, ["ins"], None)  # the INS alone needs neither shots nor a map


def test_shots_between_altimeter_readings(g):
    g["altimeter"] = g["altimeter"].isel(time=slice(1, None, 2))  # every 2 s, shots at 1 Hz
    g["altimeter"].attrs["sample_interval_s"] = 2.0
    log = _parse(g)
    with pytest.raises(LogError, match="not at an altimeter reading time"):
        smooth(log, ["pf"], default_database())


# ------------------------------------------------------------------ physical ranges
# Every value beyond what a flight can produce is refused naming the variable, the record and
# its time, so the error blames the log, not the map or an estimator later on.


def test_nan_truth_latitude_is_refused_naming_the_sample(g):
    g["truth"]["latitude"].values[5] = np.nan
    with pytest.raises(LogError, match=r"'truth/latitude'\[5\] \(t = 5.000000 s\) = nan rad"):
        _parse(g)


@pytest.mark.parametrize(
    ("var", "value", "limit"),
    [("truth/latitude", 3.0, "1.5708"), ("truth/longitude", 1e30, "6.28319"),
     ("truth/height", np.inf, "100000"), ("truth/height", -5000.0, "-1000")],
)  # fmt: skip
def test_truth_position_out_of_range_is_refused(g, var, value, limit):
    g["truth"][var.split("/")[1]].values[7] = value
    with pytest.raises(LogError, match=rf"'{var}'\[7\] \(t = 7.000000 s\).*{limit}"):
        _parse(g)


def test_truth_velocity_and_attitude_are_checked(g, clean):
    g["truth"]["velocity"].values[9, 0] = np.nan
    with pytest.raises(LogError, match=r"'truth/velocity'\[9\] \(t = 9.000000 s\)"):
        _parse(g)
    g["truth"]["velocity"].values[9, 0] = 1e30
    with pytest.raises(LogError, match=r"'truth/velocity'\[9\].*at most 3000 m/s"):
        _parse(g)
    g["truth"] = g["truth"].drop_vars("velocity")
    g["truth"]["C_nb"].values[4, 1, 2] = np.inf
    with pytest.raises(LogError, match=r"'truth/C_nb'\[4\] \(t = 4.000000 s\).*finite rotation"):
        _parse(g)


def test_truth_with_mismatched_velocity_length_is_refused(g):
    tr = g["truth"]
    v = tr["velocity"].values[:-1]
    g["truth"] = tr.drop_vars("velocity").assign(
        velocity=(("vtime", "ned_axis"), v, {"units": "m s-1"})
    )
    with pytest.raises(LogError, match=r"'truth/velocity' has shape \(120, 3\): expected \(121"):
        _parse(g)


def test_truth_time_must_strictly_increase(g):
    t = g["truth"]["time"].values.copy()
    t[3] = t[2]
    g["truth"] = g["truth"].assign_coords(time=("time", t, {"units": "s"}))
    with pytest.raises(LogError, match=r"'truth/time'\[3\] = 2.0 s repeats \[2\]"):
        _parse(g)
    t[3] = 1.0
    g["truth"] = g["truth"].assign_coords(time=("time", t, {"units": "s"}))
    with pytest.raises(LogError, match=r"'truth/time' is not increasing: \[3\] = 1.0"):
        _parse(g)


def test_empty_truth_and_empty_gradiometer_groups_are_refused(g):
    bad = dict(g, truth=g["truth"].isel(time=slice(0, 0)))
    with pytest.raises(LogError, match="group '/truth' has no epochs"):
        _parse(bad)
    g["gradiometer"] = g["gradiometer"].isel(shot=slice(0, 0))
    with pytest.raises(LogError, match="group '/gradiometer' has no shots"):  # IndexError before
        _parse(g)


@pytest.mark.parametrize("check", [True, False])
def test_imu_spike_is_refused_not_bridged(g, check):
    g["imu"]["specific_force"].values[500, 0] = 1e30
    with pytest.raises(
        LogError, match=r"'imu/specific_force'\[500\] \(t = 5.010000 s\) = \[1e\+30, .*490.3 m s-2"
    ):
        _parse(g, check_magnitudes=check)  # even with the magnitude checks off


def test_angular_rate_spike_is_refused(g):
    g["imu"]["angular_rate"].values[1234, 2] = -25.0
    with pytest.raises(LogError, match=r"'imu/angular_rate'\[1234\] \(t = 12.350000 s\).*20 rad"):
        _parse(g)


def test_increment_spike_is_refused(clean):
    s, data, _ = clean
    g = flight_groups(s, data, flight_index=FLIGHT, measurement="increment")
    assert np.allclose(_parse(g).data.f_ib_b, data.f_ib_b, rtol=1e-12, atol=1e-12)
    g["imu"]["delta_angle"].values[42] = [0.0, 0.3, 0.0]  # 30 rad/s over 10 ms
    with pytest.raises(LogError, match=r"'imu/delta_angle'\[42\].*per 0.01 s interval.*30 rad"):
        _parse(g)


def test_hard_but_possible_imu_samples_pass(g, clean):
    g["imu"]["specific_force"].values[300] = [0.0, 0.0, -30 * 9.80665]  # a 30 g jolt
    g["imu"]["angular_rate"].values[301] = [15.0, 0.0, 0.0]  # 860 deg/s
    log = _parse(g)
    assert log.notes == () and log.data.f_ib_b[300, 2] == -30 * 9.80665


def test_altimeter_spike_is_refused(g):
    g["altimeter"]["height"].values[5] = 1e30
    with pytest.raises(LogError, match=r"'altimeter/height'\[5\] \(t = 6.000000 s\) = 1e\+30 m"):
        _parse(g, check_magnitudes=False)


def test_shot_signal_off_the_ellipse_is_refused_unless_flagged(g):
    g["gradiometer"]["s1"].values[17] = 1e30
    with pytest.raises(LogError, match=r"'gradiometer/s1'\[17\] \(t = 18.000000 s\) = 1e\+30"):
        _parse(g, check_magnitudes=False)
    g["gradiometer"]["failed"].values[17] = 1  # a failed shot's signals are not used
    assert _parse(g).data.shots.failed[17]


def test_initial_height_and_speed_out_of_range(g):
    g["initial_state"]["height"] = ((), 1e7, {"units": "m"})
    with pytest.raises(LogError, match=r"'initial_state/height' = 10000000.0 m.*\[-1000, 100000\]"):
        _parse(g)
    g["initial_state"]["height"] = ((), 3000.0, {"units": "m"})
    g["initial_state"]["velocity"].values[1] = 1e6
    with pytest.raises(LogError, match=r"'initial_state/velocity' = .*at most 3000 m/s"):
        _parse(g)


def test_smooth_check_cli_refuses_nan_truth_with_exit_2(tmp_path, g, capsys):
    from gravfg import cli

    g["truth"]["latitude"].values[5] = np.nan
    p = write_log(tmp_path / "nan_truth.nc", g)
    assert cli.main(["smooth", str(p), "--check"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "'truth/latitude'[5]" in err and str(p) in err
    assert "database" not in err  # the log is blamed, not the map


def test_smooth_check_cli_refuses_an_imu_spike_with_exit_2(tmp_path, g, capsys):
    from gravfg import cli

    g["imu"]["angular_rate"].values[500, 0] = 1e30
    p = write_log(tmp_path / "spike.nc", g)
    assert cli.main(["smooth", str(p), "--check", "--no-magnitude-check"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "'imu/angular_rate'[500] (t = 5.010000 s)" in err


# ------------------------------------------------------------------ CSV tables


@pytest.fixture
def csv_log(tmp_path, clean):
    from gravfg.logs.tables import write_csv_log

    return write_csv_log(tmp_path / "f.toml", clean[2])


@pytest.mark.parametrize("table", ["imu", "shots", "altimeter", "truth"])
def test_csv_table_with_only_a_header_row(csv_log, table, capsys):
    from gravfg import cli

    p = csv_log[0].with_name(f"f.{table}.csv")
    p.write_text(p.read_text().splitlines()[0] + "\n")
    with pytest.raises(LogError, match=rf"f.{table}.csv: .*only a header row.*expected at least"):
        read_log(csv_log[0])
    assert cli.main(["smooth", str(csv_log[0]), "--check"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"f.{table}.csv" in err


def test_csv_string_in_a_numeric_column(csv_log):
    p = csv_log[0].with_name("f.altimeter.csv")
    lines = p.read_text().splitlines()
    lines[4] = lines[4].split(",")[0] + ",n/a m"  # line 5 of the file
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match=r"f.altimeter.csv: column 'height' row 5 = 'n/a m'"):
        read_log(csv_log[0])


def test_csv_imu_spike_names_the_record(csv_log):
    p = csv_log[0].with_name("f.imu.csv")
    lines = p.read_text().splitlines()
    row = lines[101].split(",")
    lines[101] = ",".join([row[0], "1e30", *row[2:]])
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match=r"'imu/specific_force'\[100\] \(t = 1.010000 s\)"):
        read_log(csv_log[0])


# ------------------------------------------------------------------ no false positives


def test_a_clean_300_s_flight_passes_unchanged():
    s = config.load("liverpool_toulouse", {"route.duration_s": 300})
    truth, data = runner.simulate_flight(s, 1, default_database())
    log = parse_groups(flight_groups(s, data, flight_index=1, truth=truth), "clean.nc")
    assert log.notes == ()
    assert np.array_equal(log.data.f_ib_b, data.f_ib_b)
    assert np.array_equal(log.data.alt_h, data.alt_h, equal_nan=True)
    assert np.array_equal(log.truth.lla, truth.lla)
