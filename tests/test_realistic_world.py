"""The realistic scenario, end to end.

The paper's scenario keeps the paper's world exactly; the realistic one differs from it only by
the error sources `gravfg sensitivity` isolates; each source changes what it should and
nothing else; and a recorded realistic flight smoothed from its log reproduces `run` bit for
bit.
"""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from gravfg import cli, config
from gravfg.analysis import diagnostics
from gravfg.runs import runner, sensitivity

SHORT = {"route.duration_s": 300}


def test_paper_scenario_is_the_paper_world():
    """Every new key of the paper's scenario is at the paper's value."""
    s = config.load("liverpool_toulouse")
    assert s.world.imu_gravity == "normal" and s.world.attitude == "wings_level"
    assert not s.alignment.draw_error
    assert s.alignment.sigmas["position"][0] == config.INITIAL_SIGMAS["position"]
    assert s.alignment.sigmas["attitude"][2] == config.INITIAL_SIGMAS["attitude"]
    a = s.altimeter
    assert (a.noise_m, a.bias_m, a.markov_sigma_m) == (1.0, 0.0, 0.0)
    assert s.map_error.kind == "none"


def test_realistic_differs_only_by_the_sources():
    """The shipped pair builds every sensitivity row (a stray difference would be refused),
    and each source row differs from the paper in its own keys only."""
    base = config.load("liverpool_toulouse")
    real = config.load("liverpool_toulouse_realistic")
    rows = {r.name: r for r in sensitivity.build_rows(base, real)}
    assert list(rows) == ["paper", *sensitivity.SOURCES, "all"]
    assert all(rows[n].same_as is None for n in sensitivity.SOURCES)
    assert set(rows["imu_gravity"].overrides) == {"world.imu_gravity"}
    assert set(rows["attitude"].overrides) == {"world.attitude"}
    assert {k.split(".")[0] for k in rows["alignment"].overrides} == {"alignment"}
    assert {k.split(".")[0] for k in rows["altimeter"].overrides} == {"altimeter"}
    assert rows["map"].overrides == {"map_error.kind": "egm2008_error"}


def _sim(overrides, db, flight=0):
    s = config.load("liverpool_toulouse", {**SHORT, **overrides})
    return runner.simulate_flight(s, flight, db)


def test_each_source_changes_what_it_should(db):
    """One source at a time, against the paper's flight: the data that must change do, and the
    others are bit-identical (each source has its own place in the simulation)."""
    t0, d0 = _sim({}, db)
    same = lambda a, b: np.array_equal(a, b)  # noqa: E731

    # alignment: only the initial state
    _, d = _sim({"alignment.draw_error": True, "alignment.heading_urad": 1150.0}, db)
    assert not same(d.x0, d0.x0) and same(d.f_ib_b, d0.f_ib_b) and same(d.alt_h, d0.alt_h)
    assert same(d.shots.s1, d0.shots.s1)
    # altimeter: only the readings, by the bias and the Gauss-Markov error (white unchanged)
    _, d = _sim({"altimeter.bias_m": 15.0, "altimeter.markov_sigma_m": 10.0}, db)
    assert not same(d.alt_h, d0.alt_h) and same(d.f_ib_b, d0.f_ib_b) and same(d.x0, d0.x0)
    # felt gravity: the accelerometers only (20-50 mGal), not the gyros, not the position
    t, d = _sim({"world.imu_gravity": "full"}, db)
    df = np.abs(d.f_ib_b - d0.f_ib_b).max()
    assert 1e-5 < df < 1e-3 and same(d.omega_ib_b, d0.omega_ib_b)
    assert same(t.lla, t0.lla) and same(d.shots.s1, d0.shots.s1)
    # coordinated: the bank (about 0.07 deg) changes the attitude and the IMU, not the track
    t, d = _sim({"world.attitude": "coordinated"}, db)
    roll = np.degrees(np.arctan2(t.C_nb[:, 2, 1], t.C_nb[:, 2, 2]))
    assert 0.05 < np.abs(roll).max() < 0.08 and same(t.lla, t0.lla)
    # map error: only the shots (what the gradiometer measures)
    _, d = _sim({"map_error.kind": "egm2008_error"}, db)
    assert not same(d.shots.s1, d0.shots.s1) and same(d.f_ib_b, d0.f_ib_b)  # s1 holds dgz
    _, d1 = _sim({"map_error.kind": "egm2008_error"}, db, flight=1)
    _, d1b = _sim({"map_error.kind": "egm2008_error"}, db, flight=1)
    assert same(d1.shots.s1, d1b.shots.s1)  # reproducible per flight


def test_realistic_simulate_then_smooth_equals_run(tmp_path, db, monkeypatch):
    """The issue's target: a recorded realistic flight (its drawn initial state, told sigmas,
    barometric errors, felt gravity, bank and per-flight map error all in the log) smoothed from
    the log gives run's per-epoch results bit for bit."""
    monkeypatch.setattr(diagnostics, "land_along_route", lambda lla: None)
    est = ["ins", "pf", "batch"]
    flight = 2
    path = tmp_path / "f.nc"
    argv = ["simulate", "liverpool_toulouse_realistic", "--flight", str(flight)]
    assert cli.main([*argv, "--set", "route.duration_s=300", "--out", str(path), "--quiet"]) == 0
    out = tmp_path / "out"
    assert cli.main(["smooth", str(path), "--estimators", ",".join(est), "--out", str(out),
                     "--quiet"]) == 0  # fmt: skip
    s = config.load("liverpool_toulouse_realistic", SHORT)
    expected = runner.run_flight(s, flight, est, db)
    got = xr.open_dataset(out / "flights.nc").isel(flight=0)
    names = sorted(v for v in expected.data_vars if not v.endswith(("_wall_s", "_ms")))
    assert names == sorted(v for v in got.data_vars if not v.endswith(("_wall_s", "_ms")))
    for v in names:
        assert np.array_equal(expected[v].values, got[v].values, equal_nan=True), v


def test_commission_level_reaches_the_field(db):
    """[map_error] commission_rms_mGal sets the field's commission part, whose variance scales
    with the level squared (3.32 E RMS at 3 mGal and 3000 m, so 6.64 E at 6 mGal): along the
    route, the error variance at 6 mGal minus that at 0 is 6.64^2 E^2. Tolerance 35 %: one route
    holds few independent samples of the commission's 100 km waves."""
    from gravfg.sim.maperror import truth_field
    from gravfg.sim.trajectory import generate

    s0 = config.load("liverpool_toulouse", {"map_error.kind": "egm2008_error",
                                            "map_error.commission_rms_mGal": 0.0})  # fmt: skip
    s6 = s0.with_overrides({"map_error.commission_rms_mGal": 6.0})
    t = generate(s0.route, s0.ins)
    lat, lon, h = t.lla[:, 0], t.lla[:, 1], t.lla[:, 2]
    base = db.evaluate(lat, lon, h, gradient=False).dgz_dz
    var = {}
    for name, s in (("0", s0), ("6", s6)):
        f = truth_field(s, db, t, instrument=False, flight_index=3)
        var[name] = np.var((f.evaluate(lat, lon, h, gradient=False).dgz_dz - base) * 1e9)
    assert var["6"] - var["0"] == pytest.approx((2 * 3.32) ** 2, rel=0.35)


def test_map_error_interpolation_against_a_cubic_spline():
    """The per-flight field is read by Catmull-Rom (no global fit): against scipy's bicubic
    spline of the same grid it differs by under 0.01 E RMS and 0.05 E at most on a ~4 E field
    (the gradiometer's own noise is ~1 E per shot), returns the nodes exactly, and NaN off it."""
    from scipy.interpolate import RectBivariateSpline

    from gravfg.sim.maperror import CatmullRomGrid, egm2008_error_field

    n, e, f = egm2008_error_field(200, 200, 3000.0, np.random.default_rng(0), omission_scale=0.05)
    cr, sp = CatmullRomGrid(n, e, f), RectBivariateSpline(n, e, f, kx=3, ky=3)
    rng = np.random.default_rng(1)
    pn, pe = rng.uniform(n[5], n[-5], 20000), rng.uniform(e[5], e[-5], 20000)
    d = (cr.ev(pn, pe) - sp.ev(pn, pe)) * 1e9
    assert np.sqrt(np.mean(d**2)) < 0.01 and np.abs(d).max() < 0.05
    k = np.arange(10, 20)
    np.testing.assert_array_equal(cr.ev(n[k], e[k]), f[k, k])
    assert np.isnan(cr.ev(np.array([n[0] - 1e3]), np.array([e[10]])))[0]
