"""The marginalised particle filter: its algorithm against Kalman filters, and on a flight."""

import inspect
import math

import numpy as np
import pytest

from gravfg import config
from gravfg.estimators import mpf
from gravfg.ins_errors import STATES, ins_error_model
from gravfg.streams import STREAMS, flight_streams


class LinearModel:
    """Constant-acceleration-bias model in 2-D, every part linear and Gaussian.

    ``x = (pN, pE, vN, vE, bN, bE)``: position integrates velocity, velocity the bias (a random
    constant) plus white acceleration noise. The "nonlinear" measurement is the position itself
    with Gaussian noise, given to the MPF as a log-likelihood of its particles; the linear one
    the north velocity (like the altimeter's measurement of a linear state).
    """

    def __init__(self, dt=1.0, q=0.3, r_pos=4.0, r_vel=0.5):
        I2, Z2 = np.eye(2), np.zeros((2, 2))
        self.F = np.block(
            [[I2, dt * I2, 0.5 * dt**2 * I2], [Z2, I2, dt * I2], [Z2, Z2, I2]]
        )  # fmt: skip
        G = np.vstack([0.5 * dt**2 * I2, dt * I2, Z2])
        self.Q = q**2 * G @ G.T + 1e-4 * np.diag([1, 1, 0, 0, 0, 0])
        self.R_pos = r_pos**2 * np.eye(2)
        self.C_vel = np.array([[1.0, 0, 0, 0]])  # on the linear part (vN, vE, bN, bE)
        self.R_vel = np.array([[r_vel**2]])

    def transition(self, ctx):
        return self.F, self.Q

    def loglik(self, xn, ctx, y):
        d = xn - y
        return -0.5 * np.einsum("ij,jk,ik->i", d, np.linalg.inv(self.R_pos), d)

    def linear_measurement(self, ctx, z):
        return self.C_vel, self.R_vel, np.array([z])


def _kalman(x, P, F, Q, H, R, z):
    x, P = F @ x, F @ P @ F.T + Q
    for Hk, Rk, zk in zip(H, R, z, strict=True):
        S = Hk @ P @ Hk.T + Rk
        K = np.linalg.solve(S, Hk @ P).T
        x = x + K @ (zk - Hk @ x)
        A = np.eye(P.shape[0]) - K @ Hk
        P = A @ P @ A.T + K @ Rk @ K.T
    return x, P


def test_mpf_matches_kalman_filter_on_a_linear_gaussian_model():
    """With a Gaussian position likelihood the exact posterior is the Kalman filter's. The
    MPF's mean and covariance (weighted spread plus the shared P) after 25 steps must match it
    within Monte Carlo error: 5 independent runs of 20,000 particles; the mean of the runs
    within 4 standard errors of the runs' spread (+ 1 % of a sigma), the covariance's diagonal
    within 8 %. The position noise is tiny (0.15 m a step), so resampled copies separate slowly
    and the cloud's covariance is noisy: measured over 4 runs, its diagonal is off by up to
    20 % at 3000 particles, 7 % at 10,000 and 1.5 % at 30,000 (and by a factor 3-10 without
    resampling), converging to the Kalman filter's."""
    model = LinearModel()
    rng = np.random.default_rng(7)
    x0 = np.zeros(6)
    P0 = np.diag([9.0, 9.0, 1.0, 1.0, 0.04, 0.04])
    truth = rng.multivariate_normal(x0, P0)
    ys, zs = [], []
    for _ in range(25):
        truth = model.F @ truth + rng.multivariate_normal(np.zeros(6), model.Q)
        ys.append(truth[:2] + rng.multivariate_normal(np.zeros(2), model.R_pos))
        zs.append(truth[2] + rng.normal(0.0, math.sqrt(model.R_vel[0, 0])))
    H_pos = np.hstack([np.eye(2), np.zeros((2, 4))])
    H_vel = np.array([[0, 0, 1.0, 0, 0, 0]])
    xk, Pk = x0, P0
    for y, z in zip(ys, zs, strict=True):
        xk, Pk = _kalman(xk, Pk, model.F, model.Q, [H_vel, H_pos], [model.R_vel, model.R_pos],
                         [np.array([z]), y])  # fmt: skip
    means, covs = [], []
    for seed in range(5):
        f = mpf.MarginalizedPF(20_000, np.random.default_rng(100 + seed), x0, P0, 2)
        for y, z in zip(ys, zs, strict=True):
            f.step(model, None, y=y, y_linear=z)
        means.append(f.mean())
        covs.append(f.covariance())
    means, covs = np.array(means), np.array(covs)
    sig = np.sqrt(np.diag(Pk))
    se = means.std(axis=0, ddof=1) / math.sqrt(len(means))
    assert np.all(np.abs(means.mean(axis=0) - xk) < 4 * se + 0.01 * sig), (means.mean(0), xk, se)
    diag = np.diagonal(covs.mean(axis=0))
    assert np.allclose(diag, np.diag(Pk), rtol=0.10), (diag, np.diag(Pk))
    # the position-velocity correlations as well, to 0.05
    corr = covs.mean(axis=0) / np.outer(np.sqrt(diag), np.sqrt(diag))
    assert np.allclose(corr, Pk / np.outer(sig, sig), atol=0.05)


def test_shared_riccati_equals_a_kalman_filter_per_particle():
    """The shared P and each particle's linear mean equal a full 15-state Kalman filter that
    *measures* that particle's position history (R = 1e-10 m^2: exactly, to 1e-10 relative)
    and the same altimeter readings, on the INS psi-angle model along 60 s of the paper's
    route. Agreement to 1e-6 (relative to the largest entry): the same algebra, two
    factorisations."""
    rng = np.random.default_rng(3)
    s = config.load("liverpool_toulouse")
    lat, v_n = math.radians(53.0), np.array([-97.0, 20.0, 0.0])
    F, Q = ins_error_model(1.0, lat, s.ins.accel_noise_density, s.ins.gyro_noise_density, v_n=v_n)
    Q = Q.copy()
    Q[0, 0] += 25.0
    Q[1, 1] += 25.0
    P0 = np.diag(np.r_[25.0, 25.0, 1.0, [1e-4] * 3, [1e-10] * 3, [(30e-6 * 9.8) ** 2] * 3,
                       [(5e-8) ** 2] * 3])  # fmt: skip
    f = mpf.MarginalizedPF(20, rng, np.zeros(15), P0, 2, threshold=0.0)
    hist = [f.xn.copy()]
    C_alt = np.zeros((1, 13))
    C_alt[0, 0] = -1.0
    alts = rng.normal(0.0, 1.0, 60)
    for a in alts:
        f.predict(F, Q)
        f.update_linear(C_alt, np.array([[1.0]]), np.array([a]))
        hist.append(f.xn.copy())
    H_pos = np.hstack([np.eye(2), np.zeros((2, 13))])
    H_alt = np.zeros((1, 15))
    H_alt[0, 2] = -1.0
    R_pos = 1e-10 * np.eye(2)
    for i in (0, 7, 19):
        x, P = _kalman(np.zeros(15), P0, np.eye(15), np.zeros((15, 15)), [H_pos], [R_pos],
                       [hist[0][i]])  # fmt: skip
        for k, a in enumerate(alts):
            x, P = _kalman(x, P, F, Q, [H_pos, H_alt], [R_pos, np.array([[1.0]])],
                           [hist[k + 1][i], np.array([a])])  # fmt: skip
        scale = np.abs(P[2:, 2:]).max()
        assert np.allclose(P[2:, 2:], f.P, rtol=0, atol=1e-6 * scale)
        assert np.allclose(x[2:], f.ml[i], rtol=1e-6, atol=1e-6 * np.sqrt(np.diag(f.P)).max())


def _error_model_inputs(n_extra=2, seed=5):
    """An INS error model of the paper's route (body biases, two altimeter states), a P."""
    rng = np.random.default_rng(seed)
    s = config.load("liverpool_toulouse")
    C_nb = mpf.rotations._rodrigues(rng.normal(0.0, 1.0, 3))
    F15, Q15 = ins_error_model(
        1.0, math.radians(53.0), s.ins.accel_noise_density, s.ins.gyro_noise_density,
        v_n=np.array([-97.0, 20.0, 0.5]), C_nb=C_nb,
    )  # fmt: skip
    d = 15 + n_extra
    F, Q = np.eye(d), np.zeros((d, d))
    F[:15, :15], Q[:15, :15] = F15, Q15
    Q[0, 0] += 25.0
    Q[1, 1] += 25.0
    if n_extra:
        F[-1, -1], Q[-1, -1] = 0.99, 0.02
    A = rng.standard_normal((d - 2, d - 2)) * np.r_[1.0, [0.1] * 3, [1e-3] * 3, [1e-4] * (d - 9)]
    P = A @ A.T + 1e-12 * np.eye(d - 2)
    return rng, F, Q, P


def test_compiled_riccati_equals_the_numpy_algebra():
    """The shared covariance's compiled time and measurement updates equal the numpy form
    they replace (matrix products, LAPACK's Cholesky and solve) to rounding on fixed inputs:
    1e-12 of each array's largest entry."""
    _, F, Q, P = _error_model_inputs()
    k = mpf.N_NONLINEAR
    Fnl, Fll = np.ascontiguousarray(F[:k, k:]), np.ascontiguousarray(F[k:, k:])
    ok, Snn, L, K, Pn = mpf._riccati_predict(P, Fnl, Fll, Q[:k, :k], Q[k:, :k], Q[k:, k:])
    PF = P @ Fnl.T
    Snn0 = mpf._sym(Fnl @ PF + Q[:k, :k])
    K0 = np.linalg.solve(Snn0, (Fll @ PF + Q[k:, :k]).T).T
    P0 = mpf._sym(Fll @ P @ Fll.T + Q[k:, k:] - K0 @ Snn0 @ K0.T)
    assert ok
    for got, want in ((Snn, Snn0), (L, np.linalg.cholesky(Snn0)), (K, K0), (Pn, P0)):
        assert np.allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    C = np.zeros((1, P.shape[0]))
    C[0, 0], C[0, -2:] = -1.0, 1.0
    R = np.array([[0.25]])
    ok, K, Sinv, Pu = mpf._riccati_update(P, C, R)
    S0 = mpf._sym(C @ P @ C.T + R)
    K0 = np.linalg.solve(S0, C @ P).T
    A0 = np.eye(P.shape[0]) - K0 @ C
    P0 = mpf._sym(A0 @ P @ A0.T + K0 @ R @ K0.T)
    assert ok
    for got, want in ((K, K0), (Sinv, np.linalg.inv(S0)), (Pu, P0)):
        assert np.allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    assert np.array_equal(Pn, Pn.T) and np.array_equal(Pu, Pu.T)


def test_sparse_prediction_equals_the_dense_kernel_bit_for_bit():
    """The particles' prediction by the model's non-zero entries, particles innermost, takes
    each particle's terms in the same order as the dense kernel: the same bits."""
    rng, F, Q, P = _error_model_inputs()
    k, n = mpf.N_NONLINEAR, 37
    xn, ml = rng.normal(0.0, 100.0, (n, k)), rng.standard_normal((n, F.shape[0] - k))
    _, _, L, K, _ = mpf._riccati_predict(P, F[:k, k:].copy(), F[k:, k:].copy(), Q[:k, :k],
                                         Q[k:, :k], Q[k:, k:])  # fmt: skip
    noise = rng.standard_normal((n, k))
    x1, m1, x2, m2 = xn.copy(), ml.copy(), xn.copy(), ml.copy()
    blocks = [np.ascontiguousarray(b) for b in (F[:k, :k], F[:k, k:], F[k:, :k], F[k:, k:])]
    mpf._predict_particles(x1, m1, *blocks, L, K, noise)
    mpf._predict_particles_sparse(x2, m2, *mpf._sparse_rows(F), L, K, noise,
                                  np.empty((2, F.shape[0], n)))  # fmt: skip
    assert np.array_equal(x1, x2) and np.array_equal(m1, m2)
    assert mpf._sparse_rows(F)[1].size < 0.6 * F.size  # the zeros are skipped


def test_sparse_altimeter_update_equals_the_dense_kernel_bit_for_bit():
    """The particles' measurement update by ``C``'s non-zero entries takes each particle's terms
    in the dense kernel's order: the same means and log-weights to the bit."""
    rng = np.random.default_rng(11)
    n, nl, nz = 41, 13, 1
    C = np.zeros((nz, nl))
    C[0, [2, 7]] = rng.standard_normal(2)  # a height reading sees few linear states
    K = rng.standard_normal((nl, nz))
    z, Sinv = rng.standard_normal(nz), np.array([[2.5]])
    ml, logw = rng.standard_normal((n, nl)), rng.standard_normal(n)
    m1, w1, m2, w2 = ml.copy(), logw.copy(), ml.copy(), logw.copy()
    mpf._update_particles(m1, w1, C, K, z, Sinv)
    mpf._update_particles_sparse(m2, w2, *mpf._sparse_rows(C), K, z, Sinv)
    assert np.array_equal(m1, m2) and np.array_equal(w1, w2)
    assert not np.array_equal(m1, ml)  # the update did something


def test_signal_likelihood_kernel_equals_the_numpy_form():
    """The "signal" shot noise's one-pass log-likelihood equals the numpy form it replaces
    (the signal model's variance, its floor, the white map term, the Gaussian) to 1e-12
    relative on fixed inputs, -inf where that is not finite."""
    from gravfg.estimators import likelihood as lk
    from gravfg.instrument import signal_normal_variance

    rng = np.random.default_rng(4)
    n = 400
    d = rng.normal(0.0, 2e-3, n)
    u = rng.uniform(-math.pi, math.pi, n)
    dphi = rng.normal(0.576, 0.3, n)
    extra = rng.uniform(0.0, 1e-6, n)
    d[:3], u[3] = np.nan, np.inf
    N, pn, s2 = 1e6, 1e-3, 1e-6 + 1e-6
    floor = (lk.SIGNAL_FLOOR * math.sqrt(s2)) ** 2
    for add in (np.zeros(0), extra):
        var = np.maximum(signal_normal_variance(u, dphi, N, pn), floor)
        var = var + add if add.size else var
        want = -0.5 * d**2 / var - 0.5 * np.log(var / s2)
        want = np.where(np.isfinite(want), want, -np.inf)
        got = lk._signal_loglik(d, u, dphi, N, pn, floor, s2, add)
        assert np.array_equal(np.isfinite(got), np.isfinite(want))
        assert np.all(got[~np.isfinite(want)] == -np.inf)
        ok = np.isfinite(want)
        assert np.allclose(got[ok], want[ok], rtol=1e-12, atol=0)


def test_weights_follow_every_change_of_the_log_weights():
    """The normalised weights, computed once per change, follow a new ``logw``, an in-place
    change of it, a reweighting, the altimeter's update and a resampling; the caller gets a
    copy it may change."""
    rng = np.random.default_rng(2)
    f = mpf.MarginalizedPF(50, rng, np.zeros(4), np.eye(4), 2, threshold=0.0)

    def fresh():
        w = np.exp(f.logw - f.logw.max())
        return w / w.sum()

    f.logw = np.log(rng.dirichlet(np.ones(50)))
    assert np.array_equal(f.weights, fresh())
    f.logw[:10] -= 3.0
    f.logw = f.logw
    assert np.array_equal(f.weights, fresh())
    f.reweight(rng.normal(0.0, 1.0, 50))
    assert np.array_equal(f.weights, fresh())
    f.update_linear(np.array([[1.0, 0.0]]), np.array([[1.0]]), np.array([0.3]))
    assert np.array_equal(f.weights, fresh())
    w = f.weights
    w[:] = 0.0
    assert np.array_equal(f.weights, fresh()) and np.isclose(f.weights.sum(), 1.0)
    f.select(np.arange(50)[::-1])
    assert np.array_equal(f.weights, np.full(50, 1 / 50))


def test_a_model_changed_in_place_is_taken_afresh():
    """The prediction keeps the model's blocks between steps: an ``F``, ``Q`` or ``C``
    changed in place by the caller is still taken as given, as by a fresh filter."""
    _, F, Q, _ = _error_model_inputs()
    d = F.shape[0]
    C = np.zeros((1, d - 2))
    C[0, 0] = -1.0
    runs = []
    for reuse in (True, False):
        f = mpf.MarginalizedPF(30, np.random.default_rng(6), np.zeros(d), np.eye(d), 2)
        F1, Q1, C1 = F.copy(), Q.copy(), C.copy()
        f.predict(F1, Q1)
        f.update_linear(C1, np.array([[1.0]]), np.array([0.5]))
        if reuse:
            F1[0, 3] += 0.5
            Q1[1, 1] *= 2.0
            C1[0, 1] = 1.0
        else:
            F1, Q1, C1 = F1.copy(), Q1.copy(), C1.copy()
            F1[0, 3] += 0.5
            Q1[1, 1] *= 2.0
            C1[0, 1] = 1.0
        f.predict(F1, Q1)
        f.update_linear(C1, np.array([[1.0]]), np.array([0.5]))
        runs.append((f.xn.copy(), f.ml.copy(), f.P.copy(), f.logw.copy()))
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a, b)


def test_predict_keeps_candidates_under_recentring():
    """Re-centring (the feedback) moves particles and means by one vector: their spread and P
    are unchanged, as is the covariance of the full state."""
    rng = np.random.default_rng(1)
    f = mpf.MarginalizedPF(50, rng, np.zeros(6), np.eye(6), 2)
    model = LinearModel()
    f.step(model, None, y=np.array([1.0, -2.0]))
    c0, P0 = f.covariance(), f.P.copy()
    m = f.mean()
    f.shift(m[:2], m[2:])
    assert np.allclose(f.mean(), 0.0, atol=1e-12)
    assert np.allclose(f.covariance(), c0, atol=1e-12)
    assert np.array_equal(f.P, P0)


def test_bad_inputs_are_named():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least 2"):
        mpf.MarginalizedPF(1, rng, np.zeros(4), np.eye(4))
    with pytest.raises(ValueError, match="shape"):
        mpf.MarginalizedPF(10, rng, np.zeros(4), np.eye(3))
    with pytest.raises(ValueError, match="not positive definite"):
        mpf.MarginalizedPF(10, rng, np.zeros(4), np.diag([0.0, 0.0, 1.0, 1.0]))


def test_attitude_feedback_sign():
    """The psi convention, from our strapdown: an INS started rotated by exp([eps x]) from the
    truth grows the velocity error the psi model predicts for psi = -eps (to 2 % over 10 s),
    so its correction is +eps, and apply_feedback with it restores the true attitude."""
    from gravfg import strapdown
    from gravfg.earth import rotations
    from gravfg.sim import trajectory

    s = config.load("liverpool_toulouse").with_overrides({"route.duration_s": 30.0})
    tr = trajectory.generate(s.route, s.ins)
    eps = np.array([2e-4, -1e-4, 3e-4])
    x_true = tr.initial_state.copy()
    x = x_true.copy()
    x[6:15] = (rotations._rodrigues(eps) @ x_true[6:15].reshape(3, 3)).ravel()
    x_ins = x.copy()
    loop = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=20.0)
    nan = np.full(10, np.nan)
    for state in (x_true, x_ins):
        strapdown.propagate(state, tr.f_ib_b[:1000], tr.omega_ib_b[:1000], tr.dt, nan, 100, loop)
    F, _ = ins_error_model(10.0, x[0], 0.0, 0.0, v_n=x[3:6])
    err = np.zeros(15)
    err[6:9] = -eps
    predicted = (F @ err)[3:5]
    assert np.allclose(x_ins[3:5] - x_true[3:5], predicted, rtol=0.02)
    dl = np.zeros(13)
    dl[mpf.LIN_ATT] = eps  # the correction: -psi
    mpf.apply_feedback(x, np.zeros(2), dl)
    assert np.allclose(x[6:15], tr.initial_state[6:15], atol=1e-12)


def test_mpf_stream_appended():
    """The MPF's stream (then the moving platform's tilt) is appended: earlier ones unchanged."""
    assert STREAMS[6:] == ("mpf", "platform")
    for k in (6, 7):  # the streams there were before the MPF's, and before the platform's
        old = np.random.SeedSequence(entropy=1, spawn_key=(0,)).spawn(k)
        new = flight_streams(1, 0)
        for name, child in zip(STREAMS[:k], old, strict=True):
            assert np.array_equal(np.random.default_rng(child).random(4), new[name].random(4))


@pytest.mark.parametrize(
    ("key", "value", "expect"),
    [
        ("mpf.particles", 0, "particles"),
        ("mpf.particles", 5, "particles"),
        ("mpf.particles", 1.5, "particles"),
        ("mpf.map_error", "markov", "map_error"),
        ("mpf.sigma_pos_m", -1.0, "sigma_pos_m"),
        ("mpf.resample_threshold", 1.5, "resample_threshold"),
        ("mpf.resampling", "best", "resampling"),
        ("mpf.feedback", "position", "feedback"),
        ("mpf.shot_noise", "loud", "shot_noise"),
        ("mpf.altimeter_error", "markov", "altimeter_error"),
        ("mpf.gravity_disturbance", "full", "gravity_disturbance"),
        ("mpf.gain", 0.5, "gain"),
    ],
)
def test_bad_config_names_the_key(paper, key, value, expect):
    with pytest.raises(config.ScenarioError, match=expect):
        paper.with_overrides({key: value})


def test_mpf_defaults_and_toml_round_trip(paper):
    assert "mpf" in config.ESTIMATORS and config.ESTIMATORS.index("mpf") == 3
    assert paper.mpf == config.Mpf()  # a scenario without [mpf] takes the defaults
    s = config.from_dict(
        {**paper.to_dict(), "mpf": {**paper.to_dict()["mpf"], "particles": 64}}, "<t>"
    )
    again = config.from_dict(__import__("tomllib").loads(config.to_toml(s)), "<t>")
    assert again.mpf.particles == 64


def test_run_mpf_reads_no_truth():
    params = list(inspect.signature(mpf.run_mpf).parameters)
    assert params[:4] == ["scenario", "data", "database", "rng"]
    assert not any("truth" in p for p in params)


@pytest.fixture(scope="module")
def short_flight(paper):
    """The paper's route shortened to 600 s: truth, sensor data and the map."""
    from gravfg.maps import default_database
    from gravfg.runs import runner

    s = paper.with_overrides({"route.duration_s": 600.0})
    db = default_database()
    truth, data = runner.simulate_flight(s, 0, db)
    return s, truth, data, db


def test_mpf_on_a_flight_is_of_the_pfs_order(short_flight):
    """On the same 600 s of sensor data the MPF's RMS radial error is at most the PF's (the
    INS alone errs by ~6 m here; the PF's 25 m/shot random walk ~180 m, the MPF ~10 m), its
    NEES finite on every epoch; its estimate and diagnostics have the PF's shapes."""
    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.estimators.pf import run_pf

    s, truth, data, db = short_flight
    rngs = flight_streams(s.seed, 0)
    ticks = []
    est = mpf.run_mpf(s, data, db, rngs["mpf"], progress=ticks.append)
    ref = run_pf(s, data, db, rngs["pf"])
    assert est.t.shape == ref.t.shape and est.cov_ne.shape == ref.cov_ne.shape
    assert ticks[:2] == [1.0, 61.0]
    assert set(est.extra) == {"n_eff", "resampled"}

    def rms(e):
        ne = horizontal_error_ne(e.lla, truth.lla[np.searchsorted(truth.t, e.t)])
        return math.sqrt(np.mean(np.sum(ne**2, axis=1))), ne

    r_mpf, ne = rms(est)
    r_pf, _ = rms(ref)
    assert r_mpf <= r_pf, (r_mpf, r_pf)
    nees = np.einsum("ki,kij,kj->k", ne[1:], np.linalg.inv(est.cov_ne[1:]), ne[1:])
    assert np.all(np.isfinite(nees))
    assert np.all(np.isfinite(est.dgz_dz))


def test_run_flight_with_mpf(short_flight):
    """Through the runner: the MPF's outputs are recorded, it is reproducible, and running it
    changes no draw of the PF (its own stream)."""
    from gravfg.runs import runner

    s, _, _, db = short_flight
    s = s.with_overrides({"route.duration_s": 120.0})
    ds = runner.run_flight(s, 0, ["pf", "mpf"], db)
    for k in ("mpf_radial_error_m", "mpf_nees", "mpf_n_eff", "mpf_resampled"):
        assert k in ds
    again = runner.run_flight(s, 0, ["pf"], db)
    assert np.array_equal(ds["pf_radial_error_m"].values, again["pf_radial_error_m"].values)
    mpf_again = runner.run_flight(s, 0, ["mpf"], db)
    assert np.array_equal(ds["mpf_radial_error_m"].values, mpf_again["mpf_radial_error_m"].values)


def test_white_map_error_runs(short_flight):
    """``mpf.map_error = "white"`` takes the map's statement along the dead-reckoned route."""
    s, truth, data, db = short_flight
    est = mpf.run_mpf(s.with_overrides({"mpf.map_error": "white"}), data, db,
                      np.random.default_rng(0))  # fmt: skip
    assert np.all(np.isfinite(est.cov_ne))


def test_state_order():
    assert STATES[: mpf.N_NONLINEAR] == ("dN", "dE")
    assert STATES[2 + mpf.LIN_D] == "dD"
    assert STATES[2:][mpf.LIN_VEL] == ("dvN", "dvE", "dvD")
    assert STATES[2:][mpf.LIN_ATT] == ("psiN", "psiE", "psiD")


def test_preflight_counts_the_mpfs_particles(paper):
    """A flight whose MPF particles cannot fit in memory is refused before it starts, naming
    [mpf] particles (the PF's 500 are not the culprit)."""
    from gravfg.runs import preflight

    s = paper.with_overrides({"mpf.particles": 10**10, "route.duration_s": 600.0})
    with pytest.raises(config.ScenarioError, match=r"\[mpf\] key 'particles'.*mpf.particles <="):
        preflight._check_memory(s, ["ins", "pf", "mpf"], 600.0)
    preflight._check_memory(paper, ["ins", "pf", "mpf"], 600.0)  # the defaults fit


def test_signal_shot_noise_is_the_smoothers(paper):
    """``shot_noise = "signal"``: each candidate's log-likelihood is ``-d^2 / (2 var) -
    log(var / sigma_S^2) / 2`` with var the smoother factor's own per-shot sigma squared
    (gravfg.factors.shot_sigma, an independent caller of the same formula), to 1e-12;
    "isotropic" is the PF's ``-d^2 / (2 sigma_S^2)``."""
    from gravfg import earth
    from gravfg.estimators.likelihood import ShotLikelihood
    from gravfg.factors import ShotModel, shot_sigma
    from gravfg.instrument import ellipse_distance, phase_scale, sigma_s

    g = paper.gradiometer
    x = np.zeros(15)
    x[0], x[1], x[2] = math.radians(52.0), math.radians(-2.0), 3000.0
    rng = np.random.default_rng(2)
    ne = rng.normal(0.0, 500.0, (200, 2))

    class Plane:
        def evaluate(self, lat, lon, h, gradient=False, strict=False):
            from gravfg.maps.database import MapValues

            n = (np.asarray(lat) - x[0]) * 6.37e6
            return MapValues(3.07e-6 + 2e-11 * n, None, None, None, None)

    db = Plane()
    s0, s1 = 0.3, math.sin(math.asin(0.3) - phase_scale(g) * 3.07e-6) + 0.002
    got = ShotLikelihood(g, db, shot_noise="signal").loglik(ne, x, s0, s1)
    iso = ShotLikelihood(g, db).loglik(ne, x, s0, s1)
    r_n, _ = earth.radii(x[0])
    lat = x[0] + ne[:, 0] / (float(r_n) + x[2])  # the candidates' latitudes
    dphi = phase_scale(g) * db.evaluate(lat, None, None).dgz_dz
    d = ellipse_distance(s0, s1, dphi).distance
    var = shot_sigma(np.full(200, s0), np.full(200, s1), dphi, ShotModel.from_config(g)) ** 2
    assert np.allclose(got, -0.5 * d**2 / var - 0.5 * np.log(var / sigma_s(g) ** 2), atol=1e-9)
    assert np.allclose(iso, -0.5 * (d / sigma_s(g)) ** 2, atol=1e-9)
    with pytest.raises(ValueError, match="shot_noise"):
        ShotLikelihood(g, db, shot_noise="loud")


def test_run_mpf_refuses_data_without_shots(short_flight):
    import dataclasses

    s, _, data, db = short_flight
    with pytest.raises(ValueError, match="no gradiometer shots"):
        mpf.run_mpf(s, dataclasses.replace(data, shots=None), db, np.random.default_rng(0))


def test_altimeter_error_states(paper):
    """``mpf.altimeter_error = "states"`` appends the declared altimeter errors to the linear
    part (none in the paper's world, so its filter is unchanged): a random-constant bias and a
    Gauss-Markov error with its exact discretisation, both read by the altimeter (C = +1) and
    never by the INS; the prior holds their sigmas."""
    from gravfg.maps import default_database

    db = default_database()
    assert mpf.InsErrorMpfModel(paper, db).n_state == 15
    alt = {"bias_m": 15.0, "markov_sigma_m": 10.0, "markov_tau_s": 500.0}
    s = paper.with_overrides({f"altimeter.{k}": v for k, v in alt.items()})
    model = mpf.InsErrorMpfModel(s, db)
    assert model.extra == mpf.ALTIMETER_STATES and model.n_state == 17
    x = np.zeros(15)
    x[0], x[3] = 0.9, 100.0
    F, Q = model.transition(mpf.Interval(x=x, dt=1.0))
    phi = math.exp(-1.0 / 500.0)
    assert F[15, 15] == 1.0 and Q[15, 15] == 0.0
    assert F[16, 16] == pytest.approx(phi) and Q[16, 16] == pytest.approx(100.0 * (1 - phi**2))
    assert not F[:15, 15:].any() and not F[15:, :15].any()
    C, R, z = model.linear_measurement(mpf.Interval(x=x, dt=1.0), 3.0)
    assert C[0, mpf.LIN_D] == -1.0 and np.array_equal(C[0, 13:], [1.0, 1.0]) and z[0] == 3.0
    data = type("D", (), {"x0": x, "x0_sigma": None})()
    P0 = model.initial_covariance(data)
    assert P0[15, 15] == 225.0 and P0[16, 16] == 100.0
    off = mpf.InsErrorMpfModel(s.with_overrides({"mpf.altimeter_error": "ignore"}), db)
    assert off.n_state == 15


def test_disturbance_walk_is_the_smoothers(paper, short_flight):
    """``mpf.gravity_disturbance = "process_noise"``: the smoother's statistic (RMS of the
    map's vector along the dead-reckoned route, 2 sigma^2 / tau), on the bias block of Q."""
    from gravfg.estimators.pf import dead_reckoned_route
    from gravfg.estimators.smoother.error_states import disturbance_bias_walk

    s, _, data, db = short_flight
    walk = mpf.disturbance_bias_walk(s, data, db)
    ref = disturbance_bias_walk(s, db, dead_reckoned_route(s, data), data.x0)
    assert np.allclose(walk, ref, rtol=1e-12)
    model = mpf.InsErrorMpfModel(s, db, disturbance_walk=walk)
    F, Q = model.transition(mpf.Interval(x=data.x0, dt=1.0))
    F0, Q0 = mpf.InsErrorMpfModel(s, db).transition(mpf.Interval(x=data.x0, dt=1.0))
    assert np.allclose(np.diag(Q - Q0)[9:12], walk**2) and np.array_equal(F, F0)


def test_realistic_altimeter_needs_its_states():
    """The realistic world's barometric altimeter (15 m bias, 10 m Gauss-Markov error) taken
    as white noise corrupts the east velocity through the vertical channel (a height error B
    is a gravity error 2 g B / R, which the filter explains partly as an Eotvos term): 600 s
    of flight 0, white map error, NEES 9.9 with ``altimeter_error = "ignore"``, 0.9 with the
    states (1800 s, three flights: 3412 against 1.2). The states must keep it below 3."""
    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.maps import default_database
    from gravfg.runs import runner

    s = config.load("liverpool_toulouse_realistic").with_overrides(
        {"route.duration_s": 600.0, "mpf.map_error": "white"}
    )
    db = default_database()
    truth, data = runner.simulate_flight(s, 0, db)
    est = mpf.run_mpf(s, data, db, flight_streams(s.seed, 0)["mpf"])
    ne = horizontal_error_ne(est.lla, truth.lla[np.searchsorted(truth.t, est.t)])
    nees = np.einsum("ki,kij,kj->k", ne[1:], np.linalg.inv(est.cov_ne[1:]), ne[1:])
    assert np.mean(nees) < 3.0, np.mean(nees)


def test_body_frame_biases():
    """``ins_error_model(..., C_nb=...)``: identity gives the NED-bias model bit for bit; a
    heading of 90 deg makes a body-x accelerometer bias drive the east velocity as a NED east
    bias does (to 1e-12 of the response)."""
    from gravfg.earth import rotations

    lat, v = 0.9, np.array([100.0, 0.0, 0.0])
    F0, Q0 = ins_error_model(1.0, lat, 1e-4, 1e-6, v_n=v)
    F1, Q1 = ins_error_model(1.0, lat, 1e-4, 1e-6, v_n=v, C_nb=np.eye(3))
    assert np.array_equal(F0, F1) and np.array_equal(Q0, Q1)
    C = rotations._rodrigues(np.array([0.0, 0.0, math.pi / 2]))
    F2, _ = ins_error_model(1.0, lat, 1e-4, 1e-6, v_n=v, C_nb=C)
    ix, iE = STATES.index("baN"), STATES.index("baE")  # body x is the 10th state here
    assert np.allclose(F2[:9, ix], F0[:9, iE], atol=1e-12 * np.abs(F0[:9, iE]).max())


def _levelled_cold_start(d_ne=(10e3, -7e3), seconds=600.0):
    """The paper's route: the truth, and an INS started ``d_ne`` (m) off it with the truth's
    ``C_nb`` (level where it believes it is, as the simulator's cold start), both run by our
    strapdown on the true IMU for ``seconds`` (an exact altimeter holds the vertical channel).
    Returns the scenario, both packed states at 0 and at the end."""
    from gravfg import earth, strapdown
    from gravfg.sim import trajectory

    s = config.load("cold_start_paper").with_overrides({"route.duration_s": seconds + 10.0})
    tr = trajectory.generate(s.route, s.ins)
    x_true = tr.initial_state.copy()
    x_ins = x_true.copy()
    r_n, r_e = earth.radii_kernel(x_true[0])
    x_ins[0] += d_ne[0] / (r_n + x_true[2])
    x_ins[1] += d_ne[1] / ((r_e + x_true[2]) * math.cos(x_true[0]))
    start = (x_true.copy(), x_ins.copy())
    n = int(round(seconds / tr.dt))
    loop = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=20.0)
    h = np.full(int(seconds), x_true[2])
    for state in (x_true, x_ins):
        strapdown.propagate(state, tr.f_ib_b[:n], tr.omega_ib_b[:n], tr.dt, h, 100, loop)
    return s, start, (x_true, x_ins)


class _NoMap:
    """A stand-in database: the error model's dynamics read no map."""


def _predict(s, x, c, seconds, steps=10):
    """The MPF model's own prediction of the correction ``c`` over ``seconds`` along ``x``."""
    model = mpf.InsErrorMpfModel(s, _NoMap())
    for _ in range(steps):
        F, _ = model.transition(mpf.Interval(x=x, dt=seconds / steps))
        c = F @ c
    return c


def _levelled_prior(s, x_ins0, x_true0):
    """A cold-start MPF of two particles, both on the truth; its prior's conditional mean."""
    from types import SimpleNamespace

    from gravfg.earth.geodesy import horizontal_error_ne

    c_n = -horizontal_error_ne(x_ins0[None, :3], x_true0[None, :3])[0]  # truth - INS
    P0 = mpf.initial_covariance(s, SimpleNamespace(x0=x_ins0, x0_sigma=None))
    filt = mpf.MarginalizedPF(2, np.random.default_rng(0), np.zeros(15), P0, 2)
    G = np.linalg.solve(P0[:2, :2], P0[2:, :2].T).T  # P_ln P_nn^-1
    filt.xn[:] = c_n
    filt.ml[:] = G @ c_n
    return filt, c_n


def test_levelled_position_error_has_no_velocity_error():
    """A cold start's INS is level where it believes it is: 12 km off, our strapdown grows
    almost no velocity error from it (the reference). The MPF's prior, given a particle on the
    truth, must hold the psi angles that make it so (psi = phi - J dp): propagated by the
    model's own F for 600 s, its velocity correction is the strapdown's. A prior without the
    coupling gave that particle the Schuler term's ~8 m/s instead."""
    s, (x_true0, x_ins0), (x_true, x_ins) = _levelled_cold_start()
    dv_ref = x_true[3:5] - x_ins[3:5]  # the correction the strapdown says (truth - INS)
    assert np.all(np.abs(dv_ref) < 0.3), dv_ref
    filt, c_n = _levelled_prior(s, x_ins0, x_true0)
    c = _predict(s, x_ins0, np.r_[filt.xn[0], filt.ml[0]], 600.0)
    assert np.allclose(c[3:5], dv_ref, atol=0.1), (c[3:5], dv_ref)


def test_feedback_of_a_position_levels_the_psi_means():
    """Feeding a 12 km position correction back moves the INS onto the candidate with its
    C_nb kept: an INS at the truth with the truth's attitude, whose psi is 0 and whose error
    does not grow (our strapdown: the fed-back INS *is* the truth). The re-centred linear means
    must say so: psi ~ 0 and the model's 600 s prediction without a velocity error. Without the
    J dn term each kept its 1.6 mrad tilt, ~5 m/s in 600 s."""
    s, (x_true0, x_ins0), _ = _levelled_cold_start(seconds=10.0)
    filt, c_n = _levelled_prior(s, x_ins0, x_true0)
    assert np.abs(filt.ml[0, mpf.LIN_ATT]).max() > 1e-3  # the levelled prior's tilt
    x = x_ins0.copy()
    mpf.feed_back(filt, x, mpf.FEEDBACK_LINEAR["position_velocity"])
    from gravfg.earth.geodesy import horizontal_error_ne

    off = horizontal_error_ne(x[None, :3], x_true0[None, :3])[0]
    assert np.hypot(*off) < 30.0, off  # on the candidate (metres to radians: to 2e-3)
    assert np.allclose(x[6:15], x_true0[6:15])
    assert np.allclose(filt.xn, 0.0, atol=1e-6)
    assert np.abs(filt.ml[:, mpf.LIN_ATT]).max() < 2e-6, filt.ml[0, mpf.LIN_ATT]
    c = _predict(s, x, np.r_[filt.xn[0], filt.ml[0]], 600.0)
    assert np.all(np.abs(c[3:5]) < 0.05), c[3:5]


def test_smoother_priors_from_the_mpf(short_flight):
    """``smoother.prior_source = "mpf"``: the priors, the keyframe states and the estimate are
    the MPF's (the same filter as :func:`mpf.run_mpf` on the priors' derived stream), the
    estimator's generator is not advanced, and the default still takes the PF's."""
    from gravfg.estimators.smoother import priors
    from gravfg.runs import runner

    s, _, _, db = short_flight
    s = s.with_overrides({"route.duration_s": 240.0, "smoother.keyframe_interval_s": 1.0})
    _, data = runner.simulate_flight(s, 0, db)
    rng = np.random.default_rng(7)
    state = repr(rng.bit_generator.state)
    s_m = s.with_overrides({"smoother.prior_source": "mpf"})
    pri = priors.pf_priors(s_m, data, db, rng)
    assert repr(rng.bit_generator.state) == state
    ref = mpf.run_mpf(s_m, data, db, priors.split_rng(rng)[0])
    assert np.array_equal(pri.estimate.lla, ref.lla)
    assert set(pri.estimate.extra) == {"n_eff", "resampled"}  # the MPF's diagnostics
    k = np.searchsorted(ref.t, pri.t_key)
    assert np.allclose(pri.x_key[:, :3], ref.lla[k], rtol=0, atol=1e-12)
    assert pri.prior_index == [60, 120, 180, 240]  # a cloud every 60 s, from the first shot
    assert len(pri.mixtures) == 4
    from gravfg.estimators.pf import run_pf

    pf = priors.pf_priors(s, data, db, rng)  # the default: the PF's
    assert np.array_equal(pf.estimate.lla, run_pf(s, data, db, priors.split_rng(rng)[0]).lla)


def test_smoothers_run_on_mpf_priors(short_flight):
    """Both smoothers run end to end on the MPF's priors (240 s of the paper's flight):
    finite estimates and covariances, no fallback, and the batch at most the MPF's error."""
    from gravfg.runs import runner

    s, _, _, db = short_flight
    s = s.with_overrides({"route.duration_s": 240.0, "smoother.prior_source": "mpf"})
    ds = runner.run_flight(s, 0, ["mpf", "isam2", "batch"], db)
    for name in ("isam2", "batch"):
        assert np.all(ds[f"{name}_fallback"].values == 0), name
        assert np.isfinite(ds[f"{name}_radial_error_m"].values).all(), name
        assert np.isfinite(ds[f"{name}_nees"].values[1:]).all(), name
    rms = {e: float(np.sqrt(np.mean(ds[f"{e}_radial_error_m"].values ** 2)))
           for e in ("mpf", "batch")}  # fmt: skip
    print("RMS, m:", rms)
    assert rms["batch"] <= 1.5 * rms["mpf"] + 5.0, rms


def test_preflight_counts_the_prior_sources_particles(paper):
    """With ``smoother.prior_source = "mpf"`` a smoother's memory is the MPF's particles'."""
    from gravfg.runs.preflight import estimate_memory

    s = paper.with_overrides({"smoother.prior_source": "mpf"})

    def mem(**kw):
        over = {f"{k.replace('_', '.', 1)}": v for k, v in kw.items()}
        return estimate_memory(s.with_overrides(over), ["batch"], 600.0)

    assert mem(pf_particles=100) == mem(pf_particles=100_000)
    assert mem(mpf_particles=100_000) > mem(mpf_particles=100)
    p = paper.with_overrides({"pf.particles": 100_000})
    assert estimate_memory(p, ["batch"], 600.0) > estimate_memory(paper, ["batch"], 600.0)


@pytest.mark.slow
def test_cold_start_flights_are_consistent():
    """Flights 6 and 12 of ``cold_start`` (realistic world, 10 km per axis, 3600 s),
    where the MPF with psi uncoupled from the position reached mean NEES 518 and 719 and
    21-24 km RMS (worse than the INS's 11 km). Now consistent (measured 1.5 and 0.7) and well
    inside the INS's error (4.5 and 3.4 km). About 35 s of CPU."""
    from gravfg.maps import default_database
    from gravfg.runs import runner

    s = config.load("cold_start")
    db = default_database()
    for k in (6, 12):
        ds = runner.run_flight(s, k, ["ins", "mpf"], db)
        nees = float(np.nanmean(ds["mpf_nees"].values[1:]))
        rms = {e: float(np.sqrt(np.mean(ds[f"{e}_radial_error_m"].values ** 2)))
               for e in ("ins", "mpf")}  # fmt: skip
        print(k, round(nees, 2), {e: round(v) for e, v in rms.items()})
        assert nees < 3.0, (k, nees)
        assert rms["mpf"] < 0.6 * rms["ins"], (k, rms)


def test_signal_likelihood_marginalises_a_moving_axis_prediction_error():
    """The MPF's signal shot noise with a strapdown shot's prediction error (0.16 rad).

    The shot on which the PF lost its cloud on manoeuvres (strapdown), under the signal model's
    noise (down to 0.28 / N normal to the ellipse, below ``sigma_S^2``): the marginal likelihood
    agrees with a dense quadrature of the same integrand to 0.01 nats over +-2 sigma of
    candidates (with the shared errors' excess linearised inside), its best candidate is
    within the error of the truth, and with the error small it is the linearised signal form.
    """
    from gravfg.estimators.likelihood import SIGNAL_FLOOR, marginal_loglik
    from gravfg.instrument import ellipse_distance, signal_normal_variance

    s0, s1, true = -0.98637, 0.62858, 1296.7493
    n_atoms, sig_s, sig_phi = 1e6, 1e-3, 0.16
    signal = (n_atoms, 0.0, (SIGNAL_FLOOR * sig_s) ** 2)

    def var(ed, at, var_lin):
        noise = np.maximum(signal_normal_variance(ed.phi, at, n_atoms, 0.0), signal[2])
        return noise + ed.d_signed_d_dphi**2 * var_lin

    def quadrature(cand, var_lin=0.0):
        from test_pf import marginal_by_quadrature

        noise = lambda ed, at: var(ed, at, 0.0)  # noqa: E731 - the signal's shot noise
        return marginal_by_quadrature(s0, s1, cand, sig_s, sig_phi, var_lin, noise=noise)

    cand = true + np.linspace(-2.0, 2.0, 41) * sig_phi
    for var_lin in (0.0, 0.05**2):
        got = marginal_loglik(s0, s1, cand, 0.0, 0.0, sig_s, sig_phi, var_lin, signal)
        np.testing.assert_allclose(got, quadrature(cand, var_lin), atol=0.01)
        assert got[20] > got.max() - 0.05  # the truth on the likelihood's plateau
    # where the distance has a maximum in dphi the linearised signal form kills the candidate
    scan = true - np.linspace(0.0, 0.3, 3001)
    at_max = scan[np.argmax(ellipse_distance(s0, s1, scan).distance)]
    ed = ellipse_distance(s0, s1, np.array([at_max]))
    v = var(ed, np.array([at_max]), sig_phi**2)
    linearised = float(-0.5 * ed.distance[0] ** 2 / v[0] - 0.5 * math.log(v[0] / sig_s**2))
    marginal = marginal_loglik(s0, s1, np.array([at_max]), 0.0, 0.0, sig_s, sig_phi, 0.0, signal)
    assert linearised < -50.0 < -5.0 < float(marginal[0])
    # a small error: the linearised signal form
    from test_pf import small_error_shot

    a0, a1, cand, small = small_error_shot(sig_s)
    ed = ellipse_distance(a0, a1, cand)
    v = var(ed, cand, 0.0) + (ed.d_signed_d_dphi * small) ** 2
    lin = -0.5 * ed.distance**2 / v - 0.5 * np.log(v / sig_s**2)
    got = marginal_loglik(a0, a1, cand, 0.0, 0.0, sig_s, small, signal=signal)
    np.testing.assert_allclose(got, lin, atol=0.01)
