"""The online smoother's bank of hypotheses against independent references.

- The evidence a window gives a keyframe's measurements (:func:`log_evidence`) against the
  textbook Kalman filter's innovation log-likelihood ``log N(y; 0, H P H^T + R)`` on a linear
  chain, to rounding (relative 1e-9: the two differ only in the order of the arithmetic).
- A bank of two windows on a one-dimensional problem with two modes (``z = x^2 + v``, then an
  asymmetric term that tells them apart), weighed by that evidence, against a brute-force grid
  posterior's mass on each side. The bank is a Gaussian sum of linearised windows, the grid
  exact: they agree to 0.02 in weight (the windows' linearisation error at the 0.1-0.3 sigmas
  the shots leave, where ``h''`` is 2).
- The weights, merging, spawning test and mixture moments on hand-made cases.
- A new hypothesis's seed: the dense prior's joint marginal (GTSAM's own ``Marginals``) is the
  covariance it was given, to rounding; the seeded covariance has the component's north/east
  marginal, the parent's marginal of every other state and the parent's regression of them
  on the position (the conditional ``p(o | h)``), and is the parent's own where the component
  is the parent's marginal.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from test_sliding_window import _params  # (iSAM2 with every delta updated)

from gravfg import earth
from gravfg.estimators.smoother import hypotheses as hyp
from gravfg.estimators.smoother.solve import SlidingWindow
from gravfg.factors import GaussianMixture2D

P = gtsam.symbol_shorthand.P
H = np.array([[1.0, 0.5]])
SIG_Z, SIG_D = 0.7, 2.0
P0 = np.diag([9.0, 4.0])
Q = np.array([[0.5, 0.1], [0.1, 0.3]])


def _linear_factor(key: int, Hm: np.ndarray, z: np.ndarray, sig: float) -> gtsam.CustomFactor:
    def error(this, values, jacobians):
        if jacobians is not None:
            jacobians[0] = Hm.copy()
        return Hm @ values.atVector(this.keys()[0]) - z

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(Hm.shape[0], sig), [key], error)


def _gaussian_loglik(y: np.ndarray, S: np.ndarray) -> float:
    return float(-0.5 * (y @ np.linalg.solve(S, y) + np.linalg.slogdet(2 * np.pi * S)[1]))


def test_evidence_is_the_kalman_filters_innovation_likelihood():
    """Each keyframe's evidence from the window's joint marginal equals the Kalman filter's
    innovation log-likelihood (scalar and, every third keyframe, direct 2-D measurements)."""
    rng = np.random.default_rng(11)
    n = 12
    p = rng.multivariate_normal(np.zeros(2), P0)
    x, C = np.zeros(2), P0.copy()
    w = SlidingWindow(_params(), 3)
    q = gtsam.noiseModel.Gaussian.Covariance(Q)
    checked = 0
    for k in range(n):
        if k:
            p = p + rng.multivariate_normal(np.zeros(2), Q)
        meas = [(H, np.array([(H @ p)[0] + SIG_Z * rng.standard_normal()]), SIG_Z)]
        if k % 3 == 0:
            meas.append((np.eye(2), p + SIG_D * rng.standard_normal(2), SIG_D))
        # Kalman filter: the innovation of all this keyframe's measurements at once
        if k:
            C = C + Q
        Hs = np.vstack([m[0] for m in meas])
        zs = np.concatenate([m[1] for m in meas])
        R = np.diag(np.concatenate([np.full(m[0].shape[0], m[2] ** 2) for m in meas]))
        S = Hs @ C @ Hs.T + R
        kf_ll = _gaussian_loglik(zs - Hs @ x, S)
        K = C @ Hs.T @ np.linalg.inv(S)
        x, C = x + K @ (zs - Hs @ x), (np.eye(2) - K @ Hs) @ C
        fs = [_linear_factor(P(k), *m) for m in meas]
        vals = gtsam.Values()
        if k == 0:
            p0 = gtsam.noiseModel.Gaussian.Covariance(P0)
            motion = [gtsam.PriorFactorVector(P(0), np.zeros(2), p0)]
            vals.insert(P(0), np.array([0.3, -0.2]))  # (any point: the model is linear)
            ev = hyp.log_evidence([], np.zeros((0, 0)), motion, fs, vals)
        else:
            est = w.estimate()
            motion = [gtsam.BetweenFactorVector(P(k - 1), P(k), np.zeros(2), q)]
            vals.insert(P(k), est.atVector(P(k - 1)) + 1.0)
            both = gtsam.Values(vals)
            both.insert(P(k - 1), est.atVector(P(k - 1)))
            cov = w.isam.jointMarginalCovariance([P(k - 1)]).at(P(k - 1), P(k - 1))
            ev = hyp.log_evidence([P(k - 1)], cov, motion, fs, both)
        assert ev == pytest.approx(kf_ll, rel=1e-9, abs=1e-9)
        checked += 1
        w.add(k, motion + fs, vals)
        if k >= 4:
            w.slide(k - 3, w.estimate())
    assert checked == n and w.marginalisations > 0


# ------------------------------------------------------- two modes against a grid posterior
X0, SIG0 = 2.0, 0.3  #: the two modes' prior means (+-) and sigma
SIG_X, SIG_Y = 0.05, 0.5  #: random walk per step and measurement sigma
K_ASYM, ALPHA = 8, 1.5  #: from this step on the measurement is x^2 + ALPHA x


def _h(x, k):
    return x**2 + (ALPHA * x if k >= K_ASYM else 0.0)


def _dh(x, k):
    return 2.0 * x + (ALPHA if k >= K_ASYM else 0.0)


def _shot(key: int, z: float, k: int) -> gtsam.CustomFactor:
    def error(this, values, jacobians):
        xv = float(values.atVector(this.keys()[0])[0])
        if jacobians is not None:
            jacobians[0] = np.array([[_dh(xv, k)]])
        return np.array([_h(xv, k) - z])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, SIG_Y), [key], error)


def _grid_masses(zs) -> list[float]:
    """Posterior mass of x > 0 after each measurement: a dense grid, exact to its spacing."""
    g = np.linspace(-5.0, 5.0, 20001)
    dx = g[1] - g[0]
    dens = np.exp(-0.5 * ((g - X0) / SIG0) ** 2) + np.exp(-0.5 * ((g + X0) / SIG0) ** 2)
    kern_x = np.arange(-400, 401) * dx
    kern = np.exp(-0.5 * (kern_x / SIG_X) ** 2)
    out = []
    for k, z in enumerate(zs):
        if k:
            dens = np.convolve(dens, kern, mode="same")
        dens = dens * np.exp(-0.5 * ((z - _h(g, k)) / SIG_Y) ** 2)
        dens /= dens.sum()
        out.append(float(dens[g > 0].sum()))
    return out


def _bank_weights(zs) -> list[float]:
    """Weight of the x > 0 hypothesis of a two-window bank weighed by its evidence."""
    windows = [SlidingWindow(_params(), 1) for _ in range(2)]
    log_w = np.log([0.5, 0.5])
    walk = gtsam.noiseModel.Isotropic.Sigma(1, SIG_X)
    out = []
    for k, z in enumerate(zs):
        ev = np.zeros(2)
        for i, (w, sign) in enumerate(zip(windows, (1.0, -1.0), strict=True)):
            shot = [_shot(P(k), z, k)]
            vals = gtsam.Values()
            if k == 0:
                p0 = gtsam.noiseModel.Isotropic.Sigma(1, SIG0)
                motion = [gtsam.PriorFactorVector(P(0), np.array([sign * X0]), p0)]
                vals.insert(P(0), np.array([sign * X0]))
                ev[i] = hyp.log_evidence([], np.zeros((0, 0)), motion, shot, vals)
            else:
                est = w.estimate()
                prev = est.atVector(P(k - 1))
                motion = [gtsam.BetweenFactorVector(P(k - 1), P(k), np.zeros(1), walk)]
                vals.insert(P(k), prev)
                both = gtsam.Values(vals)
                both.insert(P(k - 1), prev)
                cov = w.isam.jointMarginalCovariance([P(k - 1)]).at(P(k - 1), P(k - 1))
                ev[i] = hyp.log_evidence([P(k - 1)], cov, motion, shot, both)
            w.add(k, motion + shot, vals)
            # (the window is nonlinear: iterate its newest estimate to convergence)
            for _ in range(3):
                w.isam.update()
        log_w = hyp.normalise(log_w + ev)
        out.append(float(np.exp(log_w[0])))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bank_weights_follow_the_grid_posterior_on_two_modes(seed):
    """Both sides weigh 0.5 while the measurement is symmetric; once it is not, the weight of
    the true side follows the grid posterior's mass there (to 0.02) and reaches it (> 0.99)."""
    rng = np.random.default_rng(seed)
    x = X0 + SIG0 * rng.standard_normal()
    zs = []
    for k in range(20):
        if k:
            x += SIG_X * rng.standard_normal()
        zs.append(float(_h(x, k) + SIG_Y * rng.standard_normal()))
    grid, bank = _grid_masses(zs), _bank_weights(zs)
    np.testing.assert_allclose(bank[:K_ASYM], 0.5, atol=1e-9)
    np.testing.assert_allclose(grid[:K_ASYM], 0.5, atol=1e-6)
    np.testing.assert_allclose(bank, grid, atol=0.02)
    assert bank[-1] > 0.99 and grid[-1] > 0.99


# ---------------------------------------------------------------- the bank's bookkeeping
def test_weights_normalise_in_log_space_without_overflow():
    lw = hyp.normalise(np.array([-1000.0, -1001.0, -2000.0]))
    w = np.exp(lw)
    assert w.sum() == pytest.approx(1.0, abs=1e-13)
    assert w[0] / w[1] == pytest.approx(math.e)


def test_merge_keeps_the_heavier_of_two_that_overlap():
    means = np.array([[0.0, 0.0], [50.0, 0.0], [5000.0, 0.0]])
    covs = np.array([np.eye(2) * 100.0**2] * 3)
    # 50 m apart with 141 m of combined sigma: one track; 5 km: another
    assert hyp.merge_pairs(np.array([0.2, 0.5, 0.3]), means, covs) == [(1, 0)]
    assert hyp.merge_pairs(np.array([0.2, 0.5, 0.3]), means * 10.0, covs) == []


def _mix(weights, means, sig):
    covs = np.array([np.eye(2) * sig**2] * len(weights))
    return GaussianMixture2D(np.array(weights), np.array(means, float), covs,
                             np.array([0.8, 0.0, 3000.0]))  # fmt: skip


def test_a_mode_outside_every_hypothesis_is_uncovered():
    mix = _mix([0.6, 0.35, 0.05], [[0.0, 0.0], [0.0, 4000.0], [0.0, -9000.0]], 500.0)
    at_first = (np.array([[100.0, 0.0]]), np.array([np.eye(2) * 300.0**2]))
    # the second mode (4 km off, 583 m combined sigma) is uncovered; the third is too light
    assert hyp.uncovered(mix, *at_first, multimodal=True) == [1]
    both = (np.array([[100.0, 0.0], [0.0, 3900.0]]), np.array([np.eye(2) * 300.0**2] * 2))
    assert hyp.uncovered(mix, *both, multimodal=True) == []
    # a unimodal cloud spawns only where it rejects the hypothesis outright
    uni = _mix([1.0], [[0.0, 1800.0]], 300.0)
    one = (np.array([[0.0, 0.0]]), np.array([np.eye(2) * 300.0**2]))
    assert hyp.uncovered(uni, *one, multimodal=True) == [0]  # (d^2 = 18 > 11.8)
    assert hyp.uncovered(uni, *one, multimodal=False) == []  # (18 < 23)


def test_mixture_moments_are_the_mean_and_covariance_of_the_sum():
    lla = np.array([[0.9, 0.1, 3000.0], [0.9, 0.1, 3000.0]])
    r0 = earth.lla_to_ecef(lla)
    c_en = earth.C_en(0.9, 0.1)
    r = r0 + np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0]]) @ c_en.T  # 1 km north
    covs = np.array([np.diag([100.0, 200.0]), np.diag([300.0, 400.0])])
    mean, cov = hyp.mixture_moments(np.array([1.0, 3.0]), r, covs)
    np.testing.assert_allclose(mean, 0.25 * r[0] + 0.75 * r[1], rtol=0, atol=1e-6)
    # north spread: 0.25 * 0.75 * 1000^2; east none (to 0.5 m^2, 3 ppm of the spread: the
    # offsets are measured along the ellipsoid at the mean's height, the points placed 1 km
    # along the first point's tangent plane)
    expect = 0.25 * covs[0] + 0.75 * covs[1] + np.diag([0.1875e6, 0.0])
    np.testing.assert_allclose(cov, expect, rtol=0, atol=0.5)


def _pose_values(n_e: int = 2):
    from gtsam.symbol_shorthand import B, E, V, X

    v = gtsam.Values()
    lla = np.array([math.radians(44.2), math.radians(1.0), 3000.0])
    r = earth.lla_to_ecef(lla[None])[0]
    v.insert(X(3), gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.02, -0.01), r))
    v.insert(V(3), np.array([-70.0, -1.4, 72.1]))
    v.insert(B(3), gtsam.imuBias.ConstantBias(np.full(3, 3e-4), np.full(3, 5e-8)))
    v.insert(E(3), np.arange(1.0, n_e + 1.0))
    return [X(3), V(3), B(3), E(3)], v, lla


def test_dense_prior_holds_the_covariance_it_is_given():
    """Its joint marginal from ``gtsam.Marginals`` is the covariance, to 1e-12 relative."""
    keys, v, _ = _pose_values()
    rng = np.random.default_rng(4)
    A = rng.normal(size=(17, 17))
    cov = A @ A.T + 17.0 * np.eye(17)
    g = gtsam.NonlinearFactorGraph()
    f = hyp.dense_prior(keys, v, cov)
    g.add(f)
    jm = gtsam.Marginals(g, v).jointMarginalCovariance(gtsam.KeyVector(keys))
    got = np.block([[jm.at(a, b) for b in keys] for a in keys])
    np.testing.assert_allclose(got, cov, rtol=0, atol=1e-12 * np.abs(cov).max())
    assert f.error(v) == pytest.approx(0.0, abs=1e-12)


def test_seeded_covariance_replaces_the_position_and_keeps_the_regression():
    keys, v, lla = _pose_values()
    rng = np.random.default_rng(8)
    A = rng.normal(size=(17, 17)) * np.r_[np.full(3, 1e-4), np.full(3, 300.0), np.ones(11)]
    cov = A @ A.T + np.diag(np.r_[np.full(3, 1e-8), np.full(3, 1e2), np.full(11, 0.1)])
    R = v.atPose3(keys[0]).rotation().matrix()
    C_ne = earth.C_en(lla[0], lla[1]).T
    T = np.eye(17)
    T[3:6, 3:6] = C_ne @ R
    P = T @ cov @ T.T
    h = [3, 4]
    o = [i for i in range(17) if i not in h]
    # the parent's own marginal: the parent's covariance
    same = hyp.seeded_covariance(cov, R, C_ne, P[np.ix_(h, h)])
    np.testing.assert_allclose(same, cov, rtol=0, atol=1e-9 * np.abs(cov).max())
    comp = np.array([[4.0e6, 1.0e5], [1.0e5, 1.5e4]])
    Q = T @ hyp.seeded_covariance(cov, R, C_ne, comp) @ T.T
    np.testing.assert_allclose(Q[np.ix_(h, h)], comp, rtol=1e-9)

    # the other states given the position: the parent's conditional (gain and covariance)
    def conditional(M):
        L = np.linalg.solve(M[np.ix_(h, h)], M[np.ix_(o, h)].T).T
        return L, M[np.ix_(o, o)] - L @ M[np.ix_(h, o)]

    for a, b in zip(conditional(P), conditional(Q), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-7, atol=1e-9 * np.abs(a).max())
    assert np.linalg.eigvalsh(Q).min() > 0.0
