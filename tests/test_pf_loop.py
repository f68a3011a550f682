"""The PF's compiled loop over shots against the reference loop (``driver.run_shots``).

Both draw the same random stream, so on the same data the compiled loop must give the
reference's trajectory, weights, diagnostics and clouds: bit for bit under ``map_error =
"ignore"`` (the same kernels and the same BLAS calls), to rounding under ``"white"`` and
``feedback = "all"`` (the C library's log, hypot, atan2 and asin against numpy's and
Python's: see :mod:`gravfg.estimators.pf_loop`). The short flight has resamplings, failed
shots (a 20 s outage) and shots with every particle off the map (the INS lifted out of the
map's height band by a false altimeter), crosses a noise block and a progress report.
"""

import dataclasses

import numpy as np
import pytest

from gravfg.estimators import pf, pf_loop
from gravfg.maps.accuracy import GradientErrorModel
from gravfg.runs.runner import simulate_flight
from gravfg.types import Shots
from tests.test_pf import PlaneMap

DURATION_S = 300.0
FAILED = slice(40, 60)  # shots without a signal
OFF_MAP_S = (150.0, 200.0)  # the altimeter reads 2 km high: the INS leaves the map's band
#: The map's stated error for "white" and "markov" (the route's own statement is not defined
#: where the false altimeter lifts the dead-reckoned route out of the map).
MAP_MODEL = GradientErrorModel(rms_E=5.0, half_value_km=4.4, top_degree=2190, omission_scale=1.0)


@pytest.fixture(scope="module")
def flight(paper, db):
    # a 3 km initial cloud, resampled at N_eff < 0.9 Np: the paper's 25 m cloud and 0.5 do
    # not resample in the first 300 s
    s = paper.with_overrides(
        {"route.duration_s": DURATION_S, "pf.initial_sigma_pos_m": 3000.0,
         "pf.resample_threshold": 0.9}
    )  # fmt: skip
    _, data = simulate_flight(s, 3, db)
    sh = data.shots
    failed = sh.failed.copy()
    failed[FAILED] = True
    # the failed shots keep finite signals: a loop that weighed them would show
    s0, s1 = sh.s0.copy(), sh.s1.copy()
    assert np.isfinite(s0[FAILED]).all()
    t_alt = (np.arange(data.alt_h.size) + 1) * data.dt * data.steps_per_alt
    alt = data.alt_h.copy()
    alt[(t_alt > OFF_MAP_S[0]) & (t_alt < OFF_MAP_S[1])] += 2000.0
    data = dataclasses.replace(data, shots=Shots(sh.t, s0, s1, failed), alt_h=alt)
    return s, data


def _run(s, data, db, compiled, seed=11, **kw):
    rng = np.random.default_rng(seed)
    ticks = []
    est, clouds = pf.run_pf_with_clouds(
        s, data, db, rng, every_s=10.0, full_every_s=30.0, progress=ticks.append,
        compiled=compiled, map_model=MAP_MODEL, **kw,
    )  # fmt: skip
    return est, clouds, ticks, rng.random()  # the stream's next draw: as many were used


def _assert_same(a, b, rtol=0.0, atol_m=0.0):
    """The two runs agree: exactly (defaults) or to ``atol_m`` metres / ``rtol``."""
    (ea, ca, ta, ua), (eb, cb, tb, ub) = a, b
    assert ta == tb and ua == ub
    lat_m = 6.37e6  # metres per radian: positions compared in metres
    np.testing.assert_allclose(eb.lla[:, :2] * lat_m, ea.lla[:, :2] * lat_m, rtol=0, atol=atol_m)
    np.testing.assert_allclose(eb.lla[:, 2], ea.lla[:, 2], rtol=0, atol=atol_m)
    np.testing.assert_allclose(eb.cov_ne, ea.cov_ne, rtol=rtol, atol=0)
    np.testing.assert_allclose(eb.extra["n_eff"], ea.extra["n_eff"], rtol=rtol, atol=0)
    assert np.array_equal(eb.extra["resampled"], ea.extra["resampled"])
    assert set(ea.extra) == set(eb.extra)
    assert len(ca) == len(cb)
    for x, y in zip(ca, cb, strict=True):
        assert x.t == y.t and (x.lla is None) == (y.lla is None)
        np.testing.assert_allclose(y.x_ins[:2] * lat_m, x.x_ins[:2] * lat_m, rtol=0, atol=atol_m)
        if x.lla is not None:
            np.testing.assert_allclose(y.lla[:, :2] * lat_m, x.lla[:, :2] * lat_m, atol=atol_m)
            np.testing.assert_allclose(y.weights, x.weights, rtol=rtol, atol=1e-300)
    if rtol == 0.0 and atol_m == 0.0:
        assert np.array_equal(ea.lla, eb.lla) and np.array_equal(ea.cov_ne, eb.cov_ne)


def test_the_flight_exercises_resampling_failed_and_off_map_shots(flight, db):
    """The data hold what the comparisons below must survive."""
    s, data = flight
    est, _, ticks, _ = _run(s, data, db, compiled=True)
    assert data.shots.failed.sum() == FAILED.stop - FAILED.start
    assert est.extra["resampled"].sum() >= 5
    assert len(ticks) == -(-data.shots.t.size // 60)
    off = np.isnan(est.dgz_dz)  # the estimate itself outside the map's height band
    assert off.sum() >= 10


@pytest.mark.parametrize(
    "overrides",
    [{}, {"pf.feedback": "position"}, {"pf.mode_diagnostics_s": 30.0}],
    ids=["paper", "feedback-position", "mode-fits"],
)
def test_compiled_loop_is_the_reference_bit_for_bit(flight, db, overrides):
    s, data = flight
    s = s.with_overrides(overrides)
    ref = _run(s, data, db, compiled=False)
    out = _run(s, data, db, compiled=True)
    assert pf_loop.reference_reason(_pf_flight(s, data, db), db) is None
    _assert_same(ref, out)
    for k in ("n_modes", "lead_mode_weight"):
        if k in ref[0].extra:
            assert np.array_equal(ref[0].extra[k], out[0].extra[k], equal_nan=True)


@pytest.mark.parametrize(
    "overrides",
    [{"pf.map_error": "white"}, {"pf.feedback": "all"}],
    ids=["white", "feedback-all"],
)
def test_compiled_loop_is_the_reference_to_rounding(flight, db, overrides):
    """Last-bit differences of log/hypot/atan2 stay last-bit over 300 shots: positions to a
    micrometre (the filter's spread is tens of metres), covariances and N_eff to 1e-9."""
    s, data = flight
    s = s.with_overrides(overrides)
    _assert_same(_run(s, data, db, compiled=False), _run(s, data, db, compiled=True), 1e-9, 1e-6)


def _pf_flight(s, data, db):
    """The :class:`pf.PfFlight` :func:`pf.run_pf_with_clouds` builds (for the routing rule)."""
    model = pf.CorrectionModel(s, db, MAP_MODEL)
    model.shot.axes = None
    filt = pf.BootstrapPF(
        model,
        s.pf.particles,
        np.random.default_rng(0),
        s.pf.resampling,
        kld=pf.KldRule.from_config(s.pf),
    )
    return pf.PfFlight(filt, data, None, data.shots.t.size)


@pytest.mark.parametrize(
    "overrides, reason",
    [
        ({"pf.resampling": "stratified"}, "pf.resampling"),
        ({"pf.resampling": "residual"}, "pf.resampling"),
        ({"pf.map_error": "markov"}, "pf.map_error"),
        ({"pf.adaptive": True, "pf.particles": 200, "pf.particles_max": 400}, "pf.adaptive"),
    ],
    ids=["stratified", "residual", "markov", "adaptive"],
)
def test_other_options_take_the_reference_path(flight, db, monkeypatch, overrides, reason):
    s, data = flight
    s = s.with_overrides(overrides)
    assert reason in pf_loop.reference_reason(_pf_flight(s, data, db), db)
    ref = _run(s, data, db, compiled=False)

    def refuse(*a, **k):
        raise AssertionError("the compiled loop ran for a configuration it does not serve")

    monkeypatch.setattr(pf_loop, "run_compiled", refuse)
    _assert_same(ref, _run(s, data, db, compiled=True))


def test_a_moving_axis_and_a_foreign_map_take_the_reference_path(flight, db):
    s, data = flight
    f = _pf_flight(s, data, db)
    f.filt.model.shot.axes = object()
    assert "axis" in pf_loop.reference_reason(f, db)
    f.filt.model.shot.axes = None
    assert "PlaneMap" in pf_loop.reference_reason(f, PlaneMap(0.9, -0.05))


def test_compiled_loop_refuses_a_stream_drawn_from_within_a_block(flight, db):
    """The loop draws a block's resampling uniforms ahead and puts the stream back after the
    block: a draw from the filter's stream in between (here a progress hook) would be undone
    silently, so the loop stops with an error instead."""
    s, data = flight
    rng = np.random.default_rng(11)
    with pytest.raises(RuntimeError, match="drawn from within a block"):
        pf.run_pf_with_clouds(s, data, db, rng, progress=lambda t: rng.random(),
                              compiled=True, map_model=MAP_MODEL)  # fmt: skip
