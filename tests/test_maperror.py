"""Truth map != navigation map: random model-error field, bias and scale, other grid."""

import math

import numpy as np
import pytest

from gravfg.sim import maperror


def test_random_field_statistics():
    """RMS as asked (1 %) and Gaussian autocorrelation exp(-r^2 / 2L^2) at r = L and 2L
    (within 0.05 over a 2000 x 2000 km grid: about 40,000 independent cells)."""
    rng = np.random.default_rng(0)
    L = 10.0
    n, e, f = maperror.random_field(2000.0, 2000.0, 3.0, L, rng)
    assert f.std() == pytest.approx(3.0, rel=0.01)
    step = (n[1] - n[0]) / 1e3
    for r in (L, 2 * L):
        k = int(round(r / step))
        c = np.mean(f[:, :-k] * f[:, k:]) / f.var()
        assert c == pytest.approx(math.exp(-0.5 * (r / L) ** 2), abs=0.05)


def test_truth_field_none_is_the_map(paper):
    from gravfg.maps import default_database

    db = default_database()
    assert maperror.truth_field(paper, db) is db


def test_truth_database_equal_to_the_map_is_no_map_error(paper, paper_truth):
    """A world grid identical to the navigation grid gives the navigation map's field exactly,
    whatever map.disturbance_scale: the scale belongs to both (it was dropped for the world,
    which then differed from a scaled map by the scaling itself)."""
    from gravfg.maps import GravityDatabase

    s = paper.with_overrides({"map.disturbance_scale": 3.0})
    nav = GravityDatabase.from_config(s.map)
    world = s.with_overrides(
        {"map_error.kind": "truth_database", "map_error.truth_database": "default"}
    )
    tf = maperror.truth_field(world, nav)
    lla = paper_truth.lla[::500]
    a = nav.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    b = tf.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    np.testing.assert_array_equal(a, b)


def test_bias_and_scale(paper, paper_truth):
    from gravfg.maps import default_database

    db = default_database()
    s = paper.with_overrides(
        {"map_error.gradiometer_bias_E": 5.0, "map_error.gradiometer_scale_ppm": 1000.0}
    )
    tf = maperror.truth_field(s, db)
    lla = paper_truth.lla[::500]
    a = db.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    b = tf.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    assert np.allclose(b, 1.001 * a + 5e-9, rtol=0, atol=1e-15)


def test_random_field_along_route(paper, paper_truth):
    """The field seen along the route has about the requested RMS (that every flight sees the
    same one: tests/test_properties.py, through the simulator)."""
    from gravfg.maps import default_database

    db = default_database()
    s = paper.with_overrides({"map_error.kind": "random_field", "map_error.amplitude_E": 2.0})
    lla = paper_truth.lla
    tf1 = maperror.truth_field(s, db, paper_truth)
    a = db.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    d1 = tf1.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz - a
    assert 1.0e-9 < d1.std() < 3.0e-9


def test_map_error_reaches_the_gradiometer_only(paper):
    """With a gradiometer bias the simulated shots change (the measured field moved) while the
    truth, the IMU and the map the estimators use do not."""
    from gravfg.maps import default_database
    from gravfg.runs import runner

    db = default_database()
    s = paper.with_overrides({"route.duration_s": 60.0})
    biased = s.with_overrides({"map_error.gradiometer_bias_E": 50.0})
    ta, a = runner.simulate_flight(s, 0, db)
    tb, b = runner.simulate_flight(biased, 0, db)
    assert np.array_equal(a.f_ib_b, b.f_ib_b)
    k = 1.8750946e5  # rad per s^-2
    assert np.allclose(tb.shots.dphi - ta.shots.dphi, k * 50e-9, rtol=1e-4)
