"""The paper's bootstrap PF: resampling, reweighting, failed shots, re-centring, no truth."""

import math

import numpy as np
import pytest

from gravfg.estimators import pf, resampling
from gravfg.instrument import ellipse_distance, phase_scale, sigma_s
from gravfg.maps.database import MapValues
from gravfg.runs import runner
from gravfg.sim import trajectory
from gravfg.sim.sensors import simulate


class PlaneMap:
    """Analytic map: dg_z/dz = g0 + a (north metres from lat0) + b (east metres from lon0)."""

    def __init__(self, lat0, lon0, a=2e-12, b=-1e-12, g0=3.08e-6):
        self.lat0, self.lon0, self.a, self.b, self.g0 = lat0, lon0, a, b, g0
        self.layer_names = ["plane"]

    def evaluate(self, lat, lon, h, gradient=True, strict=True):
        lat, lon = np.asarray(lat, float), np.asarray(lon, float)
        n = (lat - self.lat0) * 6.37e6
        e = (lon - self.lon0) * 6.37e6 * math.cos(self.lat0)
        dist = self.a * n + self.b * e
        z = np.zeros_like(dist)
        return MapValues(
            self.g0 + dist,
            dist,
            z + self.a if gradient else None,
            z + self.b if gradient else None,
            z.astype(np.int64),
        )


@pytest.mark.parametrize("scheme", sorted(resampling.SCHEMES))
def test_resampling_unbiased(scheme):
    """Mean copies of each particle equal n w_i (4000 repeats: within 5 standard errors)."""
    rng = np.random.default_rng(3)
    w = rng.random(50) ** 3
    w /= w.sum()
    counts = np.zeros(50)
    reps = 4000
    for _ in range(reps):
        counts += np.bincount(resampling.resample(w, rng, scheme), minlength=50)
    mean = counts / reps
    se = np.sqrt(50 * w * (1 - w) / reps) + 1e-3
    assert np.all(np.abs(mean - 50 * w) < 5 * se)


def test_resampling_bad_name():
    with pytest.raises(ValueError, match="systematic"):
        resampling.resample(np.ones(3) / 3, np.random.default_rng(), "best")


def test_low_variance_schemes():
    """Systematic resampling keeps floor(n w) or ceil(n w) copies; residual at least floor."""
    rng = np.random.default_rng(5)
    w = rng.random(200)
    w /= w.sum()
    c = np.bincount(resampling.resample(w, rng, "systematic"), minlength=200)
    assert np.all(c >= np.floor(200 * w)) and np.all(c <= np.ceil(200 * w))
    c = np.bincount(resampling.resample(w, rng, "residual"), minlength=200)
    assert np.all(c >= np.floor(200 * w))


def _filter(s, db, n=500, seed=0):
    model = pf.CorrectionModel(s, db)
    return model, pf.BootstrapPF(
        model, n, np.random.default_rng(seed), "systematic", 0.5, s.pf.gain, s.pf.feedback
    )


def test_reweighting_is_the_papers_gaussian(paper, paper_truth):
    """One update multiplies weights by exp(-d^2 / (2 sigma_S^2)) of the exact ellipse distance."""
    x = paper_truth.initial_state.copy()
    db = PlaneMap(x[0], x[1])
    model, f = _filter(paper, db)
    f.threshold = 0.0  # no resampling, to compare weights
    zero = np.zeros((f.n, pf.N_STATE))
    predicted = f.p.copy()
    model.predict(predicted, x, 1.0, zero)
    dphi0 = phase_scale(paper.gradiometer) * db.g0
    s0, s1 = math.sin(1.0), math.sin(1.0 - dphi0) + 0.002  # near the ellipse at the INS position
    before = f.weights
    f.step(x.copy(), 1.0, (s0, s1), zero)
    lat, lon = model.candidates(predicted, x)
    dphi = phase_scale(paper.gradiometer) * db.evaluate(lat, lon, x[2]).dgz_dz
    d = ellipse_distance(s0, s1, dphi).distance
    expect = before * np.exp(-0.5 * (d / sigma_s(paper.gradiometer)) ** 2)
    expect /= expect.sum()
    assert np.allclose(f.weights, expect, rtol=1e-9, atol=1e-15)


def test_failed_shot_leaves_weights(paper, paper_truth):
    x = paper_truth.initial_state.copy()
    _, f = _filter(paper, PlaneMap(x[0], x[1]))
    f.threshold = 0.0
    f.logw = np.log(np.random.default_rng(1).dirichlet(np.ones(f.n)))
    w0 = f.weights
    st = f.step(x, 1.0, None, np.zeros((f.n, pf.N_STATE)))
    assert not st.updated
    assert np.allclose(f.weights, w0)


def test_correction_recentres_particles(paper, paper_truth):
    """Applying alpha * mean to the INS and subtracting it from the particles leaves every
    candidate position where it was (to 1 mm)."""
    x = paper_truth.initial_state.copy()
    model, f = _filter(paper, PlaneMap(x[0], x[1]))
    f.p[:, 0] += 300.0  # a clear mean offset north
    zero = np.zeros((f.n, pf.N_STATE))
    model.predict(f.p, x, 1.0, zero)
    lat0, lon0 = model.candidates(f.p, x)
    f.model.predict = lambda *a: None  # predict already done
    x1 = x.copy()
    f.step(x1, 1.0, None, zero)
    lat1, lon1 = model.candidates(f.p, x1)
    assert np.max(np.abs(lat1 - lat0)) * 6.4e6 < 1e-3
    assert np.max(np.abs(lon1 - lon0)) * 6.4e6 < 1e-3
    # the INS moved north by alpha x 300 m
    assert (x1[0] - x[0]) * 6.37e6 == pytest.approx(paper.pf.gain * 300.0, rel=0.01)


def test_process_noise_spread(paper, paper_truth):
    """Without measurements the position cloud spreads as sigma_pos sqrt(k) (2 % at 500
    particles x 100 steps); velocity corrections add their integral."""
    s = paper.with_overrides(
        {"pf.sigma_vel_mps": 0.0, "pf.initial_sigma_pos_m": 0.0, "pf.gain": 1e-6}
    )
    x = paper_truth.initial_state.copy()
    _, f = _filter(s, PlaneMap(x[0], x[1]), n=4000)
    f.threshold = 0.0
    rng = np.random.default_rng(2)
    for _ in range(100):
        f.step(x, 1.0, None, rng.standard_normal((f.n, pf.N_STATE)))
    assert f.p[:, 0].std() == pytest.approx(25.0 * 10, rel=0.05)
    assert f.p[:, 5:].std() == pytest.approx(math.radians(0.005) * 10, rel=0.05)


def test_pf_error_matches_information_balance(paper):
    """On a planar map with a 25 E/km gradient and ideal IMU, the cloud's spread along the
    gradient settles where the 25 m/shot random walk balances the per-shot Fisher information
    I = E_u[(dd/ddphi)^2] (k |grad g|)^2 / sigma_S^2: the Kalman steady state of a random walk,
    sigma_ss = (sigma_pos^2 / I)^(1/4), about 110 m. The PF's reported spread must match it
    within 30 % (the particle approximation of that posterior), and its error must be below
    it (the true correction does not random-walk, so the filter is conservative)."""
    from gravfg.sim.imu import ERROR_FREE_OVERRIDES as ideal

    s = paper.with_overrides({"route.duration_s": 600.0, "pf.sigma_vel_mps": 0.0, **ideal})
    tr = trajectory.generate(s.route, s.ins)
    a, b = 2e-11, 1.5e-11  # s^-2 per metre north / east: |grad| = 25 E/km
    db = PlaneMap(tr.lla[0, 0], tr.lla[0, 1], a=a, b=b)
    data = simulate(s, tr, 0, database=db, gradiometer=True)
    est = pf.run_pf(s, data, db, np.random.default_rng(4))
    from gravfg.earth.geodesy import horizontal_error_ne

    ne = horizontal_error_ne(est.lla, tr.lla)
    along = ne @ np.array([a, b]) / math.hypot(a, b)
    k = phase_scale(s.gradiometer)
    u = np.linspace(0, 2 * math.pi, 721)[:-1]
    dphi = k * db.g0
    der = ellipse_distance(np.sin(u), np.sin(u - dphi), dphi).d_signed_d_dphi
    info = np.mean(der**2) * (k * math.hypot(a, b)) ** 2 / sigma_s(s.gradiometer) ** 2
    sigma_ss = (s.pf.sigma_pos_m**2 / info) ** 0.25
    g = np.array([a, b]) / math.hypot(a, b)
    spread = np.sqrt(np.einsum("i,kij,j->k", g, est.cov_ne[-200:], g))
    assert 0.7 * sigma_ss < np.mean(spread) < 1.3 * sigma_ss, (np.mean(spread), sigma_ss)
    assert math.sqrt(np.mean(along[-200:] ** 2)) < sigma_ss


def test_run_flight_pf_outputs(paper):
    from gravfg.maps import default_database

    s = paper.with_overrides({"route.duration_s": 120.0})
    ds = runner.run_flight(s, 0, ["ins", "ellipse_fit", "pf"], default_database())
    for k in (
        "pf_radial_error_m",
        "pf_nees",
        "pf_dgz_error_E",
        "ellipse_fit_dgz_error_E",
        "pf_n_eff",
    ):
        assert k in ds
    assert np.isfinite(ds["pf_radial_error_m"].values).all()
    again = runner.run_flight(s, 0, ["pf"], default_database())
    assert np.array_equal(ds["pf_radial_error_m"].values, again["pf_radial_error_m"].values)


def test_starved_pf_shows_inconsistent(paper):
    """Ten particles and almost no process noise collapse the cloud: its NEES leaves the
    chi-square band (mean >> 2), while the paper's settings stay conservative (mean < 2)."""
    from gravfg.maps import default_database

    s = paper.with_overrides({"route.duration_s": 1200.0})
    starved = s.with_overrides({"pf.particles": 10, "pf.sigma_pos_m": 0.5, "pf.sigma_vel_mps": 0.0})
    db = default_database()
    good = runner.run_flight(s, 1, ["pf"], db)["pf_nees"].values
    bad = runner.run_flight(starved, 1, ["pf"], db)["pf_nees"].values
    assert np.nanmean(good) < 2.0
    assert np.nanmean(bad) > 20.0


@pytest.mark.parametrize("name", ["pf", "mpf"])
def test_filters_refuse_a_shot_at_negative_time(paper, db, name):
    """Both particle filters refuse a shot at a negative time (the INS starts at t = 0),
    naming the shot and its time, instead of running it with a negative interval."""
    import dataclasses

    from gravfg.estimators import mpf

    s = paper.with_overrides({"route.duration_s": 30.0})
    _, data = runner.simulate_flight(s, 0, db)
    step = data.steps_per_alt * data.dt
    t = data.shots.t - data.shots.t[0] - step  # every shot still a multiple of the interval
    data = dataclasses.replace(data, shots=dataclasses.replace(data.shots, t=t))
    run = {"pf": pf.run_pf, "mpf": mpf.run_mpf}[name]
    with pytest.raises(ValueError, match=r"shot 0 at t = -.*non-negative multiples"):
        run(s, data, db, np.random.default_rng(0))


def test_compiled_likelihood_parts_are_the_numpy_forms_bit_for_bit():
    """The candidates' positions, the isotropic log-likelihood (-inf where not finite) and
    the correction's heading/pitch matrix are the numpy forms they replace, to the bit, on
    fixed inputs: the PF's path, chaotic under rounding, is unchanged."""
    from gravfg.earth import geodesy, rotations
    from gravfg.estimators import likelihood as lk

    rng = np.random.default_rng(8)
    ne = rng.normal(0.0, 3e3, (301, 8))
    x = np.zeros(15)
    x[0:3] = math.radians(51.3), math.radians(-2.1), 3000.0
    r_n, r_e = geodesy.radii_kernel(x[0])
    lat, lon = lk.candidate_positions(ne, x)
    assert np.array_equal(lat, x[0] + ne[:, 0] / (r_n + x[2]))
    assert np.array_equal(lon, x[1] + ne[:, 1] / ((r_e + x[2]) * math.cos(x[0])))
    d = rng.normal(0.0, 3e-3, 301)
    d[:2] = np.nan, np.inf
    want = -0.5 * (d / 1.4e-3) ** 2
    want = np.where(np.isfinite(want), want, -np.inf)
    assert np.array_equal(lk._isotropic_loglik(d, 1.4e-3), want)
    for _ in range(200):
        C = rotations._rodrigues(rng.normal(0.0, 2.0, 3))
        yaw, pitch, _ = rotations.euler_from_C_nb(C)
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        old = np.array([[0.0, -sy, cy * cp], [0.0, cy, sy * cp], [1.0, 0.0, -sp]])
        assert np.array_equal(pf.euler_to_rotvec_matrix(C), old)


def small_error_shot(sig_s: float) -> tuple:
    """A shot pair, 50 candidates and a 0.2 mrad prediction error: where marginalising it is
    the linearised form (shared with the MPF's test)."""
    rng = np.random.default_rng(3)
    u, dt = 1.1, 0.9
    a0 = math.sin(u) + sig_s * rng.standard_normal()
    a1 = math.sin(u - dt) + sig_s * rng.standard_normal()
    return a0, a1, dt + rng.normal(0.0, 3.0 * sig_s, 50), 2e-4


def marginal_by_quadrature(s0, s1, dphi, sig_s, sig_phi, var_lin=0.0, noise=None):
    """``log int exp(-d^2 / 2 v - log(v / sig_s^2) / 2) N(e; sig_phi) de`` on a dense grid.

    ``v`` the shot noise (``noise(ed, dphi)``, default ``sig_s^2``) plus the linearised
    ``var_lin`` (shared with the MPF's test, whose noise is the signal's).
    """
    e = np.linspace(-8.0 * sig_phi, 8.0 * sig_phi, 40001)
    pe = np.exp(-0.5 * (e / sig_phi) ** 2)
    pe /= pe.sum()
    out = []
    for p in dphi:
        ed = ellipse_distance(s0, s1, p + e)
        v = (sig_s**2 if noise is None else noise(ed, p + e)) + ed.d_signed_d_dphi**2 * var_lin
        f = np.exp(-0.5 * ed.distance**2 / v - 0.5 * np.log(v / sig_s**2))
        out.append(math.log(np.sum(f * pe)))
    return np.array(out)


def test_moving_axis_likelihood_marginalises_the_prediction_error():
    """A strapdown shot in a gust: its prediction's error (850 E, 0.16 rad) is marginalised.

    The pair and phase of the shot on which flight 2 of manoeuvres (strapdown) lost its cloud:
    150 mrad below the true phase the distance has a maximum in dphi (13 sigma_S), so the
    linearised variance there is sigma_S^2 alone and the candidate is killed (-90 nats) although
    the pair lies on an ellipse a fraction of the error away. The marginal likelihood agrees
    with a dense quadrature to 0.01 nats over +-2 sigma of candidates (and with the shared
    errors' linearised excess), and its best candidate is within the error of the truth; with
    the error small it is the linearised form.
    """
    from gravfg.estimators.likelihood import marginal_loglik

    s0, s1, true = -0.98637, 0.62858, 1296.7493
    sig_s, sig_phi = 1e-3, 0.16
    cand = true + np.linspace(-2.0, 2.0, 41) * sig_phi
    got = marginal_loglik(s0, s1, cand, 0.0, 0.0, sig_s, sig_phi)
    np.testing.assert_allclose(got, marginal_by_quadrature(s0, s1, cand, sig_s, sig_phi),
                               atol=0.01)  # fmt: skip
    scan = true - np.linspace(0.0, 0.3, 3001)
    at_max = scan[np.argmax(ellipse_distance(s0, s1, scan).distance)]  # ~150 mrad below
    ed = ellipse_distance(s0, s1, np.array([at_max]))
    var = sig_s**2 + (ed.d_signed_d_dphi * sig_phi) ** 2
    linearised = float(-0.5 * ed.distance[0] ** 2 / var[0] - 0.5 * math.log(var[0] / sig_s**2))
    marginal = float(marginal_loglik(s0, s1, np.array([at_max]), 0.0, 0.0, sig_s, sig_phi)[0])
    assert linearised < -50.0 < -5.0 < marginal
    assert abs(cand[np.argmax(got)] - true) < sig_phi
    # with the shared errors' excess linearised inside the convolution
    got = marginal_loglik(s0, s1, cand, 0.0, 0.0, sig_s, sig_phi, var_lin=0.05**2)
    np.testing.assert_allclose(got, marginal_by_quadrature(s0, s1, cand, sig_s, sig_phi,
                                                            0.05**2), atol=0.01)  # fmt: skip
    # a small error: the linearised form (to the interpolation's few millinats)
    a0, a1, cand, small = small_error_shot(sig_s)
    ed = ellipse_distance(a0, a1, cand)
    var = sig_s**2 + (ed.d_signed_d_dphi * small) ** 2
    lin = -0.5 * ed.distance**2 / var - 0.5 * np.log(var / sig_s**2)
    np.testing.assert_allclose(marginal_loglik(a0, a1, cand, 0.0, 0.0, sig_s, small), lin,
                               atol=0.01)  # fmt: skip
    # off the map (NaN prediction): -inf, the rest unchanged
    cand[3] = np.nan
    out = marginal_loglik(a0, a1, cand, 0.0, 0.0, sig_s, small)
    assert out[3] == -np.inf and np.all(np.isfinite(np.delete(out, 3)))
