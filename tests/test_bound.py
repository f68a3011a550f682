"""Posterior CRB: equals the Kalman filter/smoother on a linear-Gaussian model; shot information."""

import math

import numpy as np
import pytest

from gravfg.analysis import bound, error_models, information


def _linear_problem(seed=0, n=3, m=25):
    rng = np.random.default_rng(seed)
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    A = rng.normal(size=(n, n))
    Q = 0.05 * A @ A.T + 0.01 * np.eye(n)
    P0 = np.diag(rng.uniform(0.5, 2.0, n))
    H = [rng.normal(size=(1 + k % 2, n)) for k in range(m)]
    R = [np.diag(rng.uniform(0.1, 1.0, h.shape[0])) for h in H]
    infos = np.array([h.T @ np.linalg.inv(r) @ h for h, r in zip(H, R, strict=True)])
    return F, Q, P0, H, R, infos


def _kalman(F, Q, P0, H, R):
    """Covariance-form Kalman filter (Joseph update): independent of the bound's algebra."""
    P = P0
    out = [P0]
    for h, r in zip(H, R, strict=True):
        P = F @ P @ F.T + Q
        K = P @ h.T @ np.linalg.inv(h @ P @ h.T + r)
        I_KH = np.eye(P.shape[0]) - K @ h
        P = I_KH @ P @ I_KH.T + K @ r @ K.T
        out.append(P)
    return np.array(out)


def _batch_smoother(F, Q, P0, infos):
    """Smoothed covariances as the diagonal blocks of the inverse joint information matrix."""
    n, m = F.shape[0], infos.shape[0]
    N = n * (m + 1)
    Lam = np.zeros((N, N))
    Lam[:n, :n] += np.linalg.inv(P0)
    Qi = np.linalg.inv(Q)
    for k in range(m):
        a, b = slice(k * n, (k + 1) * n), slice((k + 1) * n, (k + 2) * n)
        Lam[a, a] += F.T @ Qi @ F
        Lam[a, b] -= F.T @ Qi
        Lam[b, a] -= Qi @ F
        Lam[b, b] += Qi + infos[k]
    C = np.linalg.inv(Lam)
    return np.array([C[k * n : (k + 1) * n, k * n : (k + 1) * n] for k in range(m + 1)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filter_bound_equals_kalman(seed):
    """Linear-Gaussian: the PCRB is the KF covariance (to 1e-9 relative, round-off)."""
    F, Q, P0, H, R, infos = _linear_problem(seed)
    kf = _kalman(F, Q, P0, H, R)
    assert np.allclose(bound.pcrb_filter(F, Q, P0, infos), kf, rtol=1e-9, atol=1e-12)
    assert np.allclose(bound.pcrb_filter_tichavsky(F, Q, P0, infos), kf, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 3])
def test_smoother_bound_equals_batch_inverse(seed):
    F, Q, P0, _, _, infos = _linear_problem(seed)
    assert np.allclose(
        bound.pcrb_smoother(F, Q, P0, infos),
        _batch_smoother(F, Q, P0, infos),
        rtol=1e-8,
        atol=1e-11,
    )


@pytest.mark.parametrize("lag", [0, 1, 4, 30])
def test_fixed_lag_bound_equals_truncated_batch_inverse(lag):
    """P(k | k + lag) is the k-th block of the inverse joint information of the steps up to
    k + lag (an independent computation); lag 0 is the filter, a lag past the end the smoother."""
    F, Q, P0, _, _, infos = _linear_problem(1, m=25)
    got = bound.pcrb_fixed_lag(F, Q, P0, infos, lag)
    m = infos.shape[0]
    for k in range(m + 1):
        end = min(k + lag, m)
        want = _batch_smoother(F, Q, P0, infos[:end])[k]
        assert np.allclose(got[k], want, rtol=1e-8, atol=1e-11), k
    if lag == 0:
        assert np.allclose(got, bound.pcrb_filter(F, Q, P0, infos), rtol=1e-9)
    if lag >= m:
        assert np.allclose(got, bound.pcrb_smoother(F, Q, P0, infos), rtol=1e-8)
    with pytest.raises(ValueError, match="lag"):
        bound.pcrb_fixed_lag(F, Q, P0, infos, -1)


@pytest.mark.parametrize("lag", [0, 1, 4, 30])
def test_fixed_lag_block_equals_the_full_recursion(lag):
    """The horizontal-block fixed-lag pass (products of gains, 2 rows carried) equals the
    leading 2 x 2 block of the full RTS recursion (1e-9 relative: round-off)."""
    F, Q, P0, _, _, infos = _linear_problem(2, n=5, m=25)
    Pf = bound.pcrb_filter(F, Q, P0, infos)
    gains = bound._rts_gains(F, Q, Pf)
    full = bound._fixed_lag(Pf, *gains, lag)
    np.testing.assert_allclose(
        bound._fixed_lag_block(Pf, *gains, lag), full[:, :2, :2], rtol=1e-9, atol=1e-12
    )


def test_singular_process_noise():
    """Random-constant states (singular Q) are handled; a constant observed m times with unit
    information has variance 1 / (1/P0 + m)."""
    F = np.eye(1)
    Q = np.zeros((1, 1))
    P = bound.pcrb_filter(F, Q, np.array([[4.0]]), np.ones((10, 1, 1)))
    assert P[-1, 0, 0] == pytest.approx(1.0 / (0.25 + 10))


def test_scalar_random_walk_steady_state():
    """Random walk q with information I per step: the closed-form Riccati fixed point."""
    q, info = 625.0, 5e-6
    P = bound.pcrb_filter(
        np.eye(1), np.array([[q]]), np.array([[1.0]]), np.full((5000, 1, 1), info)
    )
    pp = (q + math.sqrt(q * q + 4 * q / info)) / 2  # predicted steady state
    assert P[-1, 0, 0] == pytest.approx(pp / (1 + info * pp), rel=1e-9)


def test_schuler_model_oscillates():
    """Without measurements the horizontal error model is the Schuler loop: a velocity error
    returns after 84.4 min (to 1 %)."""
    F, _ = error_models.ins_error_model(1.0, 0.0, 0.0, 0.0)  # equator: no Foucault rotation
    x = np.zeros(len(error_models.STATES))
    x[error_models.STATES.index("dvN")] = 1.0
    v = []
    for _ in range(12000):
        x = F @ x
        v.append(x[error_models.STATES.index("dvN")])
    v = np.array(v)
    up = np.flatnonzero((v[:-1] < 0) & (v[1:] >= 0))
    assert (up[1] - up[0]) / 60 == pytest.approx(84.4, rel=0.01)


def test_free_vertical_channel_diverges():
    """A height error of the free-inertial vertical channel grows like cosh(t / tau) with
    tau = sqrt(R / 2g) (9.5 min): to 0.01 % over 20 min at the pole, where the Earth rate is
    vertical and does not couple the vertical channel to the horizontal ones."""
    from gravfg import earth

    lat = math.pi / 2
    F, _ = error_models.ins_error_model(1.0, lat, 0.0, 0.0)
    g = float(earth.normal_gravity(lat, 0.0))
    r_n, r_e = earth.radii(lat)
    tau = math.sqrt(math.sqrt(float(r_n * r_e)) / (2 * g))
    x = np.zeros(len(error_models.STATES))
    x[error_models.STATES.index("dD")] = 1.0
    x = np.linalg.matrix_power(F, 1200) @ x
    assert x[error_models.STATES.index("dD")] == pytest.approx(math.cosh(1200 / tau), rel=1e-4)


def test_coriolis_couples_east_velocity_into_vertical():
    """An east velocity error dvE makes the vertical acceleration error -2 w_ie cos(lat) dvE
    (the Eotvos term), which is how an altimeter observes dvE; a north one does not (at rest).
    Checked over 1 s against the closed form 0.5 a t^2 to 1 %."""
    from gravfg import earth

    lat = math.radians(48.0)
    F, _ = error_models.ins_error_model(1.0, lat, 0.0, 0.0)
    iD, iE, iN = (error_models.STATES.index(k) for k in ("dD", "dvE", "dvN"))
    assert F[iD, iE] == pytest.approx(-0.5 * 2 * earth.OMEGA_E * math.cos(lat), rel=0.01)
    assert abs(F[iD, iN]) < 1e-3 * abs(F[iD, iE])


def test_shot_information_is_a_schur_complement():
    """i(dphi) from the closed form equals, at each laser phase, the Schur complement of the
    2x2 Fisher matrix of (dphi, u) built by finite differences of the signal means and the
    simulator's noise covariance (mean term)."""
    N, sphi, dphi = 1e6, 0.002, 0.576
    us = np.linspace(0.1, 6.2, 40)
    vals = []
    for u in us:

        def mean(dp, uu):
            return np.array([math.sin(uu), math.sin(uu - dp)])

        e = 1e-6
        J = np.column_stack(
            [
                (mean(dphi + e, u) - mean(dphi - e, u)) / (2 * e),
                (mean(dphi, u + e) - mean(dphi, u - e)) / (2 * e),
            ]
        )
        S = np.diag(
            [math.sin(u) ** 2 / N, math.sin(u - dphi) ** 2 / N + sphi**2 * math.cos(u - dphi) ** 2]
        )
        Fm = J.T @ np.linalg.inv(S) @ J
        vals.append(Fm[0, 0] - Fm[0, 1] ** 2 / Fm[1, 1])
    c0, c1, s0, s1 = np.cos(us), np.cos(us - dphi), np.sin(us), np.sin(us - dphi)
    closed = c0**2 * c1**2 / ((c1**2 * s0**2 + c0**2 * s1**2) / N + sphi**2 * c0**2 * c1**2)
    assert np.allclose(vals, closed, rtol=1e-5)
    # the isotropic likelihood of the paper assumes less information than the simulator has
    assert information.shot_information(dphi, N, 0.0) > information.isotropic_shot_information(
        dphi, 1e-3
    )


def test_route_bound_below_unaided(paper, paper_truth):
    """Shots can only add information: smoothing <= filtering <= the bound without shots
    (its speed, at most 10 s per flight, is measured in bench/bench_bound.py)."""
    from gravfg.maps import default_database

    db = default_database()
    b = bound.route_bound(paper, paper_truth, db, lag_s=60.0)
    assert b["lag_s"] == 60.0
    assert np.all(b["smoother_sigma_m"] <= b["fixed_lag_sigma_m"] + 1e-6)
    assert np.all(b["fixed_lag_sigma_m"] <= b["filter_sigma_m"] + 1e-6)
    none = bound.route_bound(paper, paper_truth, db, valid=np.zeros(paper_truth.t.size - 1, bool))
    assert b["smoother_rms_m"] < b["filter_rms_m"] < none["filter_rms_m"]
    assert np.all(b["smoother_sigma_m"] <= b["filter_sigma_m"] + 1e-6)


def test_psi_model_agrees_with_our_linearised_ins(paper):
    """The textbook psi-angle error model and our own strapdown step differentiated along the
    truth give the same bound over 20 min of the route (unaided and aided, within 3 %): two
    derivations of the same free-inertial error dynamics, vertical channel and Coriolis
    coupling included."""
    from gravfg.maps import default_database
    from gravfg.sim import trajectory

    s = paper.with_overrides({"route.duration_s": 1200.0})
    tr = trajectory.generate(s.route, s.ins)
    db = default_database()
    none = np.zeros(tr.t.size - 1, bool)
    for valid in (none, None):
        a = bound.route_bound(s, tr, db, valid=valid, model="psi")
        b = bound.route_bound(s, tr, db, valid=valid, model="linearised")
        assert b["filter_rms_m"] == pytest.approx(a["filter_rms_m"], rel=0.03)
        assert b["smoother_rms_m"] == pytest.approx(a["smoother_rms_m"], rel=0.03)


def test_bound_equals_smoother_marginals_on_a_short_flight(paper):
    """The GTSAM batch smoother without PF priors (ECEF preintegration, altimeter and shot
    factors: code independent of the bound's) is an efficient estimator of a nearly linear
    problem, so its marginal horizontal sigma must equal the smoothing bound: within 5 % along
    20 min, with and without gradiometer shots. Before the bound took the altimeter as a
    measurement, the smoother's east sigma was half the bound's (the Coriolis term)."""
    import dataclasses

    from gravfg.estimators.smoother.graph import Problem
    from gravfg.estimators.smoother.solve import solve_batch
    from gravfg.maps import default_database
    from gravfg.runs import runner

    # 1 s keyframes: the marginals are compared with the 1 Hz bound epoch by epoch
    s = paper.with_overrides({"route.duration_s": 1200.0, "smoother.keyframe_interval_s": 1.0})
    db = default_database()
    truth, data = runner.simulate_flight(s, 0, db)
    no_shots = dataclasses.replace(
        data, shots=dataclasses.replace(data.shots, failed=np.ones_like(data.shots.failed))
    )
    for d in (no_shots, data):
        prob = Problem(s, d, db, None)
        vals = prob.initial_values(truth.packed_states)
        res = solve_batch(prob, vals)
        sm = np.sqrt(res.cov_ne[:, 0, 0] + res.cov_ne[:, 1, 1])
        b = bound.route_bound(s, truth, db, valid=~d.shots.failed)["smoother_sigma_m"][: prob.n]
        assert np.allclose(sm[60:], b[60:], rtol=0.05)
        # the east channel too, not only the trace
        assert np.sqrt(res.cov_ne[-1, 1, 1]) < 0.7 * np.sqrt(res.cov_ne[-1, 0, 0])


def test_bound_follows_the_sensor_rates(paper):
    """Shots every 2 s give the bound of 1 Hz shots with every other one missing, and a 4 Hz
    altimeter of sigma 2 m the bound of a 1 Hz one of sigma 1 m (the same information per
    second): exact, since the bound places each reading at the epoch that ends its step."""
    from gravfg.maps import default_database
    from gravfg.sim import trajectory

    s = paper.with_overrides({"route.duration_s": 600.0})
    tr = trajectory.generate(s.route, s.ins)
    db = default_database()
    every_other = np.arange(1, 601) % 2 == 0
    ref = bound.route_bound(s, tr, db, valid=every_other)
    half = s.with_overrides({"gradiometer.rate_hz": 0.5})
    got = bound.route_bound(half, tr, db, valid=np.ones(300, bool))
    np.testing.assert_allclose(got["filter_sigma_m"], ref["filter_sigma_m"], rtol=1e-12)
    fast = s.with_overrides({"altimeter.rate_hz": 4.0, "altimeter.noise_m": 2.0})
    a = bound.route_bound(s, tr, db)
    b = bound.route_bound(fast, tr, db)
    np.testing.assert_allclose(b["smoother_sigma_m"], a["smoother_sigma_m"], rtol=1e-9)
    with pytest.raises(ValueError, match=r"valid has shape \(600,\): expected \(300,\)"):
        bound.route_bound(half, tr, db, valid=np.ones(600, bool))
