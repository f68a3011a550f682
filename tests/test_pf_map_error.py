"""The PF's map-error options (``pf.map_error``): ignore (the paper), white, markov."""

import math

import numpy as np
import pytest

from gravfg.earth.geodesy import horizontal_error_ne
from gravfg.estimators import pf
from gravfg.instrument import ellipse_distance, phase_scale, sigma_s
from gravfg.maps.accuracy import GradientErrorModel
from gravfg.sim import trajectory
from gravfg.sim.imu import ERROR_FREE_OVERRIDES
from gravfg.sim.sensors import simulate
from gravfg.units import EOTVOS
from tests.test_pf import PlaneMap  # the PF tests' analytic plane map


def _map_model(rms_E=5.0, half_value_km=4.4):
    return GradientErrorModel(
        rms_E=rms_E, half_value_km=half_value_km, top_degree=2190, omission_scale=1.0
    )


def _x_north(paper_truth, speed=100.0):
    """The paper's initial state flying north at ``speed`` m/s (the map error's clock)."""
    x = paper_truth.initial_state.copy()
    x[3:6] = (speed, 0.0, 0.0)
    return x


def test_ignore_is_the_default_and_never_reads_the_map_statement(paper, monkeypatch):
    """Explicit "ignore" gives the default filter bit for bit, 8 columns, and never asks for
    the map's stated error (its random draws are the paper's)."""
    assert paper.pf.map_error == "ignore"

    def refuse(*a, **k):
        raise AssertionError("ignore must not consult the map's stated error")

    monkeypatch.setattr(pf, "route_map_error", refuse)
    s = paper.with_overrides({"route.duration_s": 120.0, **ERROR_FREE_OVERRIDES})
    tr = trajectory.generate(s.route, s.ins)
    db = PlaneMap(tr.lla[0, 0], tr.lla[0, 1], a=2e-11, b=1.5e-11)
    data = simulate(s, tr, 0, database=db, gradiometer=True)
    a = pf.run_pf(s, data, db, np.random.default_rng(9))
    b = pf.run_pf(s.with_overrides({"pf.map_error": "ignore"}), data, db, np.random.default_rng(9))
    assert np.array_equal(a.lla, b.lla) and np.array_equal(a.cov_ne, b.cov_ne)
    assert set(a.extra) == {"n_eff", "resampled"}
    assert pf.CorrectionModel(s, db).n_state == pf.N_STATE


def test_white_variance_matches_monte_carlo(paper, paper_truth):
    """Var(d) under shot noise sigma_S and a random map offset sigma_map at a fixed dphi is
    sigma_S^2 + (d_signed_d_dphi k sigma_map)^2, the formula of white_variance before its
    inflation N_c. 40,000 draws per laser phase: the sample variance's standard error is
    0.7 %; tolerance 4 %, which also covers the linearisation (k sigma_map = 3.75 mrad)."""
    s = paper.with_overrides({"pf.map_error": "white"})
    sig_map = _map_model(rms_E=20.0)
    x = _x_north(paper_truth)
    model = pf.CorrectionModel(s, PlaneMap(x[0], x[1]), sig_map)
    k, sig = phase_scale(s.gradiometer), sigma_s(s.gradiometer)
    dphi0 = k * 3.08e-6
    rng = np.random.default_rng(11)
    n = 40_000
    inflation = sig_map.white_inflation(math.hypot(x[3], x[4]) * model.shot_interval_s)
    for u in (0.3, 1.2, 2.5, 4.0):
        der = ellipse_distance(math.sin(u), math.sin(u - dphi0), dphi0).d_signed_d_dphi
        # the shot: on the world's ellipse (map + dm), plus isotropic noise sigma_S
        dm = rng.standard_normal(n) * sig_map.sigma
        s0 = np.sin(u) + sig * rng.standard_normal(n)
        s1 = np.sin(u - k * (3.08e-6 + dm)) + sig * rng.standard_normal(n)
        d = ellipse_distance(s0, s1, np.full(n, dphi0)).signed
        predicted = sig**2 + (der * k * sig_map.sigma) ** 2
        assert np.var(d) == pytest.approx(predicted, rel=0.04), (u, np.var(d), predicted)
        # the model's variance is that formula with the map term inflated by N_c
        got = model.white_variance(np.asarray(der), x)
        assert got == pytest.approx(sig**2 + inflation * (der * k * sig_map.sigma) ** 2, rel=1e-12)
    # N_c: the equivalent white factor (1 + phi) / (1 - phi), about 2 tau / dt
    tau = sig_map.markov_distance_m / 100.0
    assert inflation == pytest.approx(2 * tau / model.shot_interval_s, rel=0.01)


def test_markov_state_stationary_variance_and_correlation(paper, paper_truth):
    """The map offset alone: 2000 particles x 2000 steps from the stationary start keep
    variance sigma_map^2 and lag-1 correlation phi = exp(-v dt / D). The sample variance's
    standard error with AR(1) samples is sigma^2 sqrt(2 (1 + phi^2) / ((1 - phi^2) N)) (0.5 %
    here): tolerance 3 %; the lag-1 correlation's is sqrt((1 - phi^2) / N) (1e-4): 1e-3."""
    s = paper.with_overrides({"pf.map_error": "markov"})
    mm = _map_model(rms_E=4.2, half_value_km=4.4)
    x = _x_north(paper_truth)
    model = pf.CorrectionModel(s, PlaneMap(x[0], x[1]), mm)
    n, steps = 2000, 2000
    rng = np.random.default_rng(5)
    p = model.initial(n, rng)
    assert p.shape == (n, pf.N_STATE + 1)
    m = np.empty((steps, n))
    for j in range(steps):
        model.predict(p, x, 1.0, rng.standard_normal((n, model.n_state)))
        m[j] = p[:, pf.MAP]
    phi = math.exp(-100.0 / mm.markov_distance_m)
    assert model.phi(x, 1.0) == pytest.approx(phi, rel=1e-12)
    assert np.var(m) == pytest.approx(mm.sigma**2, rel=0.03)
    r1 = np.sum(m[1:] * m[:-1]) / np.sum(m[:-1] ** 2)
    assert r1 == pytest.approx(phi, abs=1e-3)


def test_resampling_carries_the_map_offset(paper, paper_truth):
    """A resampled particle keeps its own map offset; the offset is never fed back."""
    s = paper.with_overrides({"pf.map_error": "markov"})
    x = _x_north(paper_truth)
    model = pf.CorrectionModel(s, PlaneMap(x[0], x[1]), _map_model())
    f = pf.BootstrapPF(model, 300, np.random.default_rng(2), "systematic", 1.1, 0.05)
    f.p[:, pf.MAP] = f.p[:, 0] * 1e-12  # a row's tag
    f.logw = np.log(np.random.default_rng(3).dirichlet(np.ones(f.n) * 0.3))
    model.predict = lambda *a: None
    before = f.p[:, pf.MAP].copy()
    st = f.step(x, 1.0, None, np.zeros((f.n, model.n_state)))
    assert st.resampled
    dx0 = (f.p[:, 0] * 1e-12 - f.p[:, pf.MAP])[0]  # the re-centring moved position only
    assert np.allclose(f.p[:, 0] * 1e-12 - f.p[:, pf.MAP], dx0, atol=1e-18)
    assert np.isin(f.p[:, pf.MAP], before).all()
    assert f.mask[pf.MAP] == 0.0


def _nees(est, tr, last=300):
    ne = horizontal_error_ne(est.lla, tr.lla)
    inv = np.linalg.inv(est.cov_ne)
    return float(np.mean(np.einsum("ki,kij,kj->k", ne, inv, ne)[-last:]))


class BiasedMap(PlaneMap):
    """The world: the plane map plus a constant gradient bias."""

    def __init__(self, *a, bias=0.0, **k):
        super().__init__(*a, **k)
        self.g0 += bias


def test_markov_absorbs_a_constant_map_bias(paper):
    """600 s, ideal IMU, a 25 E/km plane map and a world 8 E above it (320 m along the
    gradient): "ignore" sits 320 m off with a ~110 m cloud (NEES >> 2); "markov", told an
    8 E / 50 km map error, spreads its cloud over the bias it cannot tell from position and
    has a much smaller NEES."""
    s = paper.with_overrides(
        {"route.duration_s": 600.0, "pf.sigma_vel_mps": 0.0, **ERROR_FREE_OVERRIDES}
    )
    tr = trajectory.generate(s.route, s.ins)
    a, b = 2e-11, 1.5e-11
    nav = PlaneMap(tr.lla[0, 0], tr.lla[0, 1], a=a, b=b)
    world = BiasedMap(tr.lla[0, 0], tr.lla[0, 1], a=a, b=b, bias=8.0 * EOTVOS)
    data = simulate(s, tr, 0, database=world, gradiometer=True)
    mm = _map_model(rms_E=8.0, half_value_km=50.0)
    ignore = pf.run_pf(s, data, nav, np.random.default_rng(4))
    markov = pf.run_pf(
        s.with_overrides({"pf.map_error": "markov"}),
        data,
        nav,
        np.random.default_rng(4),
        map_model=mm,
    )
    n_ignore, n_markov = _nees(ignore, tr), _nees(markov, tr)
    assert n_ignore > 5.0, n_ignore
    assert n_markov < 0.5 * n_ignore, (n_markov, n_ignore)
    assert "map_offset_E" in markov.extra
