"""Flight logs: netCDF and CSV round trips, and `simulate` then `smooth` == `run`, exactly."""

import json

import numpy as np
import pytest
import xarray as xr

from gravfg import cli, config
from gravfg.analysis import diagnostics
from gravfg.estimators import registry
from gravfg.logs import FORMAT_NAME, flight_groups, parse_groups, read_log, write_log
from gravfg.logs.smooth import one_flight, smooth
from gravfg.logs.tables import write_csv_log
from gravfg.runs import outputs, runner

FLIGHT = 1
OVERRIDE = {"route.duration_s": 300}


@pytest.fixture(scope="module")
def short():
    return config.load("liverpool_toulouse", OVERRIDE)


@pytest.fixture(scope="module")
def sim(short, db):
    truth, data = runner.simulate_flight(short, FLIGHT, db)
    return truth, data


@pytest.fixture(scope="module")
def log_path(tmp_path_factory, short, sim):
    truth, data = sim
    p = tmp_path_factory.mktemp("log") / "flight.nc"
    write_log(p, flight_groups(short, data, flight_index=FLIGHT, truth=truth))
    return p


def _estimators():
    return [e for e in registry.available_estimators() if e in config.ESTIMATORS]


def _same_data(a, b):
    assert a.dt == b.dt
    for k in ("f_ib_b", "omega_ib_b", "t_alt", "alt_h", "x0"):
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k
    for k in ("t", "s0", "s1", "failed"):
        assert np.array_equal(getattr(a.shots, k), getattr(b.shots, k), equal_nan=True), k


def _timing(name: str) -> bool:
    """Wall-clock diagnostics differ from run to run by nature."""
    return name.endswith(("_wall_s", "_ms"))


def _same_results(a: xr.Dataset, b: xr.Dataset):
    va = sorted(v for v in a.data_vars if not _timing(v))
    vb = sorted(v for v in b.data_vars if not _timing(v))
    assert va == vb
    assert np.array_equal(a["time"].values, b["time"].values)
    for v in va:
        assert np.array_equal(a[v].values, b[v].values, equal_nan=True), v


def test_netcdf_round_trip_is_exact(log_path, short, sim):
    truth, data = sim
    log = read_log(log_path)
    assert log.notes == ()
    _same_data(log.data, data)
    assert (log.seed, log.flight_index, log.time_origin) == (short.seed, FLIGHT, 0.0)
    for sec in ("ins", "altimeter", "gradiometer", "pf", "smoother", "ellipse_fit", "map"):
        assert getattr(log.scenario, sec) == getattr(short, sec), sec
    assert np.array_equal(log.truth.t, truth.t) and np.array_equal(log.truth.lla, truth.lla)
    # the estimators never see the truth of the shots: the log keeps it in its truth group
    assert not hasattr(log.data.shots, "dphi_true") and not hasattr(log.data.shots, "laser_phase")
    with xr.open_dataset(log_path, group="truth") as tg:
        np.testing.assert_array_equal(tg["shot_dphi"].values, truth.shots.dphi)
    with xr.open_dataset(log_path, group="imu") as imu:
        assert imu["specific_force"].attrs["units"] == "m s-2"
        assert imu["angular_rate"].attrs["units"] == "rad s-1"
        assert imu.attrs["measurement"] == "mean_rate"
    with xr.open_dataset(log_path) as root:
        assert root.attrs["format"] == FORMAT_NAME and "scenario_toml" in root.attrs


def test_a_moving_gradiometers_mount_survives_the_log(tmp_path, short, db):
    """The mount (a text key among the gradiometer's numbers) is written and read back."""
    s = short.with_overrides({"gradiometer.mount": "strapdown"})
    truth, data = runner.simulate_flight(s, FLIGHT, db)
    p = write_log(tmp_path / "strapdown.nc", flight_groups(s, data, flight_index=FLIGHT))
    with xr.open_dataset(p, group="gradiometer") as g:
        assert g.attrs["mount"] == "strapdown"
    assert read_log(p).scenario.gradiometer.mount == "strapdown"


def test_simulate_then_smooth_equals_run(tmp_path, short, db, monkeypatch):
    """The issue's acceptance check: same seed, bit-identical per-epoch results."""
    monkeypatch.setattr(diagnostics, "land_along_route", lambda lla: None)  # 1 GB mask: not here
    est = _estimators()
    assert {"ins", "pf"} <= set(est)
    path = tmp_path / "f.nc"
    assert cli.main(["simulate", "liverpool_toulouse", "--flight", str(FLIGHT), "--set",
                     "route.duration_s=300", "--out", str(path), "--quiet"]) == 0  # fmt: skip
    out = tmp_path / "out"
    assert cli.main(["smooth", str(path), "--estimators", ",".join(est), "--out", str(out),
                     "--quiet"]) == 0  # fmt: skip
    expected = runner.run_flight(short, FLIGHT, est, db)
    got = xr.open_dataset(out / "flights.nc")
    assert got.sizes["flight"] == 1 and int(got["flight"][0]) == FLIGHT
    _same_results(expected, got.isel(flight=0))
    # the summary is gravfg run's (one schema, bound included) of the same one-flight
    # results: the run's bound comes from the scenario's generated truth, smooth's from the
    # log's own truth
    summary = json.loads((out / "summary.json").read_text())
    want, _ = outputs.analyse(one_flight(expected, FLIGHT), short, est, db)
    assert summary["bound_m"]["filtering"] > 0
    for entry in (*summary["estimators"].values(), *want["estimators"].values()):
        entry.pop("wall_s_per_flight")
    assert summary == want
    assert "radial_error.png" in (out / "report.md").read_text()
    traj = xr.open_dataset(out / "trajectories.nc")
    assert traj["pf_latitude"].attrs["units"] == "rad"
    assert traj["pf_cov_ne"].dims == ("time", "ne", "ne2")
    assert traj.sizes["time"] == 301
    assert json.loads((out / "log_report.json").read_text())["notes"] == []


def test_csv_variant_round_trip(tmp_path, short, sim, db):
    truth, data = sim
    groups = flight_groups(short, data, flight_index=FLIGHT, truth=truth)
    paths = write_csv_log(tmp_path / "lab.toml", groups)
    assert [p.name for p in paths] == [
        "lab.toml",
        "lab.imu.csv",
        "lab.shots.csv",
        "lab.altimeter.csv",
        "lab.truth.csv",
    ]
    log = read_log(tmp_path / "lab.toml")
    assert log.notes == ()
    _same_data(log.data, data)
    assert log.scenario.gradiometer == short.gradiometer and log.scenario.ins == short.ins
    a = smooth(log, ["ins", "pf"], db)
    b = runner.run_flight(short, FLIGHT, ["ins", "pf"], db)
    _same_results(b, a.results.isel(flight=0))


def test_increment_variant(tmp_path, short, sim):
    truth, data = sim
    p = write_log(
        tmp_path / "inc.nc",
        flight_groups(short, data, flight_index=FLIGHT, truth=truth, measurement="increment"),
    )
    with xr.open_dataset(p, group="imu") as imu:
        assert imu.attrs["measurement"] == "increment"
        assert imu["delta_angle"].attrs["units"] == "rad"
    log = read_log(p)
    np.testing.assert_allclose(log.data.f_ib_b, data.f_ib_b, rtol=1e-13)
    np.testing.assert_allclose(log.data.omega_ib_b, data.omega_ib_b, rtol=1e-13, atol=1e-20)


def test_log_without_truth_seed_or_scenario(short, sim, db):
    truth, data = sim
    g = flight_groups(short, data, flight_index=FLIGHT)
    assert "truth" not in g
    for k in ("scenario_toml", "seed", "flight_index"):
        del g[""].attrs[k]
    log = parse_groups(g, "lab")
    assert log.truth is None and log.seed == short.seed and log.flight_index == 0
    text = " ".join(log.notes)
    assert "no scenario in the log" in text and "seed" in text and "flight 0" in text
    res = smooth(log, ["ins", "pf"], db)
    assert res.results is None and res.summary["truth"] is False
    assert set(res.summary["estimators"]) == {"ins", "pf"}
    assert np.isfinite(res.trajectories["pf_latitude"].values).all()


def test_smooth_cli_check_and_errors(tmp_path, log_path, capsys):
    assert cli.main(["smooth", str(log_path), "--check"]) == 0
    assert "300 s of IMU" in capsys.readouterr().err
    assert cli.main(["smooth", str(tmp_path / "missing.nc"), "--check"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["smooth", str(log_path), "--estimators", "ins,kalman", "--out", "x"]) == 2
    assert "kalman" in capsys.readouterr().err
    # estimator settings can be overridden; overriding a sensor constant is reported
    log = read_log(log_path, overrides={"pf.particles": 50})
    assert log.scenario.pf.particles == 50 and log.notes == ()
    log = read_log(log_path, overrides={"gradiometer.phase_noise_rad": 0.005})
    assert log.scenario.gradiometer.phase_noise_rad == 0.005
    assert "sensor constants overridden" in log.notes[0]
