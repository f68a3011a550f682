"""Properties earlier tests only named: estimators never read the truth, one map-error world
per seed, GTSAM's Coriolis in our ECEF convention, the summary's bound is the run's own.

Each test checks its property through the code path it depends on and carries a control that shows
the check can fail (a planted defect the earlier test let through: the PF adding ``0 * dphi_true``
(now out of its reach), the INS starting from the scenario's route, a random field per flight, a
bound that ignores the run's overrides; every one fails here). About 30 s in all.
"""

from __future__ import annotations

import json
import math
import sys

import gtsam
import numpy as np
import pytest

from gravfg import config, earth
from gravfg.estimators.registry import run_estimators
from gravfg.runs.runner import simulate_flight
from gravfg.types import Shots


@pytest.fixture(scope="module")
def scen():
    return config.load("liverpool_toulouse")


ALL = ["ins", "ellipse_fit", "pf", "isam2", "batch"]
TIMING = ("update_ms", "marginalise_ms")  # wall-clock diagnostics inside Estimate.extra


def _poison_truth_generator(monkeypatch):
    """Replace the truth generator at *every* binding inside gravfg (the module attribute and
    any ``from ... import generate`` copy), so that whatever path an estimator took to it, it
    raises. Returns the list of bindings patched."""
    from gravfg.sim import trajectory as truth_mod

    orig = truth_mod.generate

    def boom(*a, **k):
        raise AssertionError("the truth generator was called")

    patched = []
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name == "gravfg" or name.startswith("gravfg.")):
            continue
        for attr, val in list(vars(mod).items()):
            if val is orig:
                monkeypatch.setattr(mod, attr, boom)
                patched.append(f"{name}.{attr}")
    return patched


def _same_estimates(a, b):
    assert a.keys() == b.keys()
    for name in a:
        ea, eb = a[name][0], b[name][0]
        for f in ("t", "lla", "cov_ne", "dgz_dz"):
            va, vb = getattr(ea, f), getattr(eb, f)
            assert (va is None) == (vb is None), (name, f)
            if va is not None:
                np.testing.assert_array_equal(va, vb, err_msg=f"{name}.{f}")
        assert ea.extra.keys() == eb.extra.keys(), name
        for k in ea.extra:
            if k not in TIMING:
                np.testing.assert_array_equal(ea.extra[k], eb.extra[k], err_msg=f"{name}.{k}")


def test_estimators_never_read_truth(scen, db, monkeypatch):
    """Every estimator's output depends on the SensorData, the map and the estimator settings
    only: with the truth unreachable it is bit-identical.

    "Unreachable" means all three ways the truth could leak at run time: (1) the truth
    generator raises wherever it is bound in gravfg; (2) the sensor data hold no record of the
    shots' truth (true phase difference, laser phase: those travel with the Truth); (3) the
    scenario the
    estimators get describes another route and another truth field (route end point,
    ``[map_error]``), so re-deriving the truth from the scenario would give a wrong one.
    """
    s = scen.with_overrides({"route.duration_s": 300.0})
    truth, data = simulate_flight(s, 0, db)
    assert type(data.shots) is Shots and truth.shots is not None  # the record stays with truth
    ref = run_estimators(s, data, ALL, db, flight_index=0)

    wrong = s.with_overrides(
        {
            "route.end_lat_deg": 45.5,
            "route.end_lon_deg": 4.0,
            "map_error.kind": "random_field",
            "map_error.amplitude_E": 4.0,
            "map_error.gradiometer_bias_E": 30.0,
        }
    )
    assert wrong.route != s.route and wrong.map_error != s.map_error
    patched = _poison_truth_generator(monkeypatch)
    assert patched, "no binding of the truth generator found"
    # control: the poison sits on the path the simulation takes to the truth
    with pytest.raises(AssertionError, match="truth generator"):
        simulate_flight(s, 0, db)
    blind = run_estimators(wrong, data, ALL, db, flight_index=0)
    _same_estimates(ref, blind)
    # control: the comparison is sensitive (another flight's data give other estimates)
    monkeypatch.undo()
    _, other = simulate_flight(s, 1, db)
    moved = run_estimators(s, other, ["pf"], db, flight_index=0)
    assert not np.array_equal(moved["pf"][0].lla, ref["pf"][0].lla)


def test_estimators_are_deterministic_given_the_seed(scen, db):
    """The determinism half of the old e2e test, with its control: the same seed and flight
    give identical estimates in a second run; another flight index gives other ones."""
    s = scen.with_overrides({"route.duration_s": 300.0})
    _, data = simulate_flight(s, 0, db)
    a = run_estimators(s, data, ["pf", "batch"], db, flight_index=0)
    b = run_estimators(s, data, ["pf", "batch"], db, flight_index=0)
    _same_estimates(a, b)
    c = run_estimators(s, data, ["pf"], db, flight_index=1)  # the estimator's own stream
    assert not np.array_equal(c["pf"][0].lla, a["pf"][0].lla)


def _field_error_E(s, flight, db):
    """What the simulated gradiometer measured minus the navigation map, along the flight, E
    (from the shots' true phase difference: the simulator's own record)."""
    from gravfg.instrument import phase_scale

    truth, data = simulate_flight(s, flight, db)
    sh = truth.shots
    k = phase_scale(s.gradiometer)
    idx = np.searchsorted(truth.t, sh.t)
    lla = truth.lla[idx]
    nav = db.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    return (sh.dphi / k - nav) / 1e-9, data


def test_random_field_is_one_world_per_seed(scen, db):
    """[map_error] random_field: "one draw per scenario seed, shared by every flight". Through
    the simulator: flights 0 and 3 measure the same model-error field (bit for bit) although
    their sensor draws differ; its RMS along the route is about the requested 2 E (1-3 E);
    another scenario seed is another
    world (|correlation| with the first < 0.5).

    1.5 h of route (540 km, ~50 correlation lengths): measured along-route RMS 1.4-2.0 E and
    cross-seed correlations |r| <= 0.27 over seeds 1-5 (sd of r ~0.14). Over 20 min (12
    correlation lengths) two seeds reached r = 0.77 by chance, too few samples for the check.
    """
    dur = 5400.0
    s = scen.with_overrides(
        {"route.duration_s": dur, "map_error.kind": "random_field", "map_error.amplitude_E": 2.0}
    )
    e0, d0 = _field_error_E(s, 0, db)
    e3, d3 = _field_error_E(s, 3, db)
    assert not np.array_equal(d0.f_ib_b, d3.f_ib_b)  # control: two different flights
    np.testing.assert_array_equal(e0, e3)
    assert 1.0 < e0.std() < 3.0, e0.std()  # measured 1.75
    other, _ = _field_error_E(s.with_overrides({"seed": s.seed + 1}), 0, db)
    assert 1.0 < other.std() < 3.0
    assert abs(np.corrcoef(e0, other)[0, 1]) < 0.5
    exact, _ = _field_error_E(scen.with_overrides({"route.duration_s": dur}), 0, db)
    assert np.max(np.abs(exact)) < 1e-6  # control: without [map_error] the map is measured


def _straight_line_error(omega_coriolis, v_dir):
    """Preintegrate 10 s of the IMU of a body flying a straight line at constant ECEF velocity
    (100 m/s, body axes = ECEF axes, rotating with the Earth) and return how far GTSAM's
    prediction ends from the line, m."""
    from gravfg.estimators.smoother.imu_model import OMEGA_IE_E, ImuNoise, make_params

    lla0 = np.array([math.radians(48.0), math.radians(2.0), 3000.0])
    r0 = earth.lla_to_ecef(lla0)
    v = 100.0 * earth.C_en(lla0[0], lla0[1])[:, v_dir]
    T, dt = 10.0, 0.01
    g = earth.gravitation_e(r0 + 0.5 * T * v)  # constant over the interval, as in the graph
    p = make_params(g, ImuNoise(1e-4, 1e-6, 1e-4, 1e-7))
    if omega_coriolis is not None:
        p.setOmegaCoriolis(omega_coriolis)
    pim = gtsam.PreintegratedImuMeasurements(p)
    w = OMEGA_IE_E
    for k in range(int(T / dt)):
        r = r0 + v * (k + 0.5) * dt
        # rotating frame, zero relative acceleration: f = -g - centrifugal + 2 w x v
        f = -(g + earth.OMEGA_E**2 * np.array([r[0], r[1], 0.0])) + 2.0 * np.cross(w, v)
        pim.integrateMeasurement(f, w, dt)
    st = pim.predict(gtsam.NavState(gtsam.Rot3(), r0, v), gtsam.imuBias.ConstantBias())
    return float(np.linalg.norm(st.position() - (r0 + v * T)))


@pytest.mark.parametrize("v_dir", [0, 1], ids=["north", "east"])
def test_preintegration_applies_the_earth_rate_coriolis(v_dir):
    """The smoother's preintegration params model the rotating ECEF frame: a body moving at
    constant ECEF velocity (its IMU measuring the Coriolis and centrifugal terms) is predicted
    on its straight line to < 5 mm over 10 s and 1 km (measured 0.12 mm). Controls, same
    samples: no Coriolis rate, 1.2-1.9 m off; the rate with the wrong sign, 0.9-1.5 m off
    (|w x v| T^2 = 0.54-0.73 m)."""
    from gravfg.estimators.smoother.imu_model import OMEGA_IE_E

    assert OMEGA_IE_E[2] == pytest.approx(7.292115e-5)  # WGS84, a literal: not self-referential
    assert _straight_line_error(None, v_dir) < 5e-3  # make_params' own setting
    assert _straight_line_error(np.zeros(3), v_dir) > 0.3
    assert _straight_line_error(-OMEGA_IE_E, v_dir) > 0.3


def test_summary_bound_is_the_route_bound_of_the_run(tmp_path, db):
    """summary.json's ``bound_m`` must be the PCRB of the run's own scenario (overrides
    applied, the route flown, iSAM2's lag), and each ``rms_over_*`` the RMS of flights.nc over
    that bound: recomputed here from route_bound and numpy, not from the summary's own
    numbers. Control: the override changes the bound 2.7 x (filtering 10.5 -> 28.4 m over
    300 s; measured), so a summary computed for the shipped scenario instead would fail.
    (Over 300 s the bound hardly depends on the gradiometer: 5 mrad of phase noise moves it
    by 0.01 %, so an INS error is the override that shows.)"""
    import xarray as xr

    from gravfg.analysis.bound import route_bound
    from gravfg.cli import main
    from gravfg.sim.trajectory import generate

    over = {"route.duration_s": 300.0, "ins.accel_bias_ug": 100.0}
    out = tmp_path / "run"
    argv = ["run", "liverpool_toulouse", "--estimators", "ins,pf,isam2", "--flights", "2",
            "--quiet", "--workers", "1", "--out", str(out)]  # fmt: skip
    for k, v in over.items():
        argv += ["--set", f"{k}={v}"]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())

    s = config.load("liverpool_toulouse").with_overrides(over)
    truth = generate(s.route, s.ins)
    b = route_bound(s, truth, db, lag_s=s.smoother.lag_s)
    got = summary["bound_m"]
    assert got["filtering"] == pytest.approx(b["filter_rms_m"], rel=1e-9)
    assert got["smoothing"] == pytest.approx(b["smoother_rms_m"], rel=1e-9)
    assert got["fixed_lag"] == pytest.approx(b["fixed_lag_rms_m"], rel=1e-9)
    assert got["fixed_lag_s"] == s.smoother.lag_s == 60.0
    plain = route_bound(s.with_overrides({"ins.accel_bias_ug": 30.0}), truth, db)
    assert b["filter_rms_m"] > 2.0 * plain["filter_rms_m"]  # control: the override matters

    with xr.open_dataset(out / "flights.nc") as ds:
        assert ds.sizes["flight"] == 2 and ds.sizes["time"] == truth.t.size
        for name, entry in summary["estimators"].items():
            e = ds[f"{name}_radial_error_m"].values
            rms = float(np.sqrt(np.nanmean(e**2)))  # pooled over flights and epochs
            assert entry["radial_error_m"]["rms"] == pytest.approx(rms, rel=1e-9), name
            assert entry["rms_over_filtering_bound"] == pytest.approx(
                rms / b["filter_rms_m"], rel=1e-9
            )
            assert entry["rms_over_smoothing_bound"] == pytest.approx(
                rms / b["smoother_rms_m"], rel=1e-9
            )
            if name == "isam2":
                assert entry["rms_over_fixed_lag_bound"] == pytest.approx(
                    rms / b["fixed_lag_rms_m"], rel=1e-9
                )
            else:
                assert "rms_over_fixed_lag_bound" not in entry
