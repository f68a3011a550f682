"""The online solver's sliding iSAM2 window against independent linear-Gaussian references.

On a linear-Gaussian chain, marginalising old keyframes is exact, so the window's newest
state must be the Kalman filter's estimate and covariance, and its oldest (lagged) state the
least-squares solution of the whole chain so far (numpy, dense) with its covariance block,
whatever the window's length and however often it slid. The model: a 2-D random walk ``p(k)``
observed through a scalar ``z = H p + v`` (a Python ``CustomFactor``, so the window's
nonlinear-factor path is exercised) and, every third keyframe, directly in 2-D.
Tolerances: relative 1e-8 (rounding: the states are O(1-100) and the QR and Cholesky paths
differ only by round-off; iSAM2's wildfire threshold is set to zero so that every delta is
updated).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gravfg.estimators.smoother.solve import SlidingWindow

P = gtsam.symbol_shorthand.P
H = np.array([[1.0, 0.5]])
SIG_Z, SIG_D = 0.7, 2.0  #: scalar and direct measurement sigmas
P0 = np.diag([9.0, 4.0])  #: prior covariance of p(0)
Q = np.array([[0.5, 0.1], [0.1, 0.3]])  #: random-walk covariance per keyframe


def _params() -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setFactorization("QR")
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(0.0)
    p.setOptimizationParams(gn)
    return p


def _scalar_factor(key: int, z: float) -> gtsam.CustomFactor:
    def error(this, values, jacobians):
        if jacobians is not None:
            jacobians[0] = H.copy()
        return H @ values.atVector(this.keys()[0]) - z

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, SIG_Z), [key], error)


def _data(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    p = rng.multivariate_normal(np.zeros(2), P0)
    z, d = [], {}
    for k in range(n):
        if k:
            p = p + rng.multivariate_normal(np.zeros(2), Q)
        z.append(float((H @ p)[0] + SIG_Z * rng.standard_normal()))
        if k % 3 == 0:
            d[k] = p + SIG_D * rng.standard_normal(2)
    return np.array(z), d


def _kalman(z, d, skip=()):
    """Textbook Kalman filter: filtered means and covariances of p(k) (no update at ``skip``)."""
    x, C = np.zeros(2), P0.copy()
    out = []
    for k in range(z.size):
        if k:
            C = C + Q
        if k in skip:
            out.append((x.copy(), C.copy()))
            continue
        for Hm, zm, R in [(H, np.array([z[k]]), np.array([[SIG_Z**2]]))] + (
            [(np.eye(2), d[k], SIG_D**2 * np.eye(2))] if k in d else []
        ):
            S = Hm @ C @ Hm.T + R
            K = C @ Hm.T @ np.linalg.inv(S)
            x = x + K @ (zm - Hm @ x)
            C = (np.eye(2) - K @ Hm) @ C
        out.append((x.copy(), C.copy()))
    return out


def _least_squares(z, d, k_last: int, j: int):
    """Dense weighted least squares over p(0..k_last): mean and covariance of p(j)."""
    m = k_last + 1
    rows, rhs = [], []

    def add(A_blocks, b, cov):
        W = np.linalg.inv(np.linalg.cholesky(cov))
        A = np.zeros((b.size, 2 * m))
        for i, Ai in A_blocks:
            A[:, 2 * i : 2 * i + 2] = Ai
        rows.append(W @ A)
        rhs.append(W @ b)

    add([(0, np.eye(2))], np.zeros(2), P0)
    for k in range(m):
        if k:
            add([(k, np.eye(2)), (k - 1, -np.eye(2))], np.zeros(2), Q)
        add([(k, H)], np.array([z[k]]), np.array([[SIG_Z**2]]))
        if k in d:
            add([(k, np.eye(2))], d[k], SIG_D**2 * np.eye(2))
    A, b = np.vstack(rows), np.concatenate(rhs)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    C = np.linalg.inv(A.T @ A)
    return x[2 * j : 2 * j + 2], C[2 * j : 2 * j + 2, 2 * j : 2 * j + 2]


def _window_run(n: int, lag: int, slack: int, z, d):
    """Feed the chain to a window; yield (k, window, estimate) after each update and slide."""
    w = SlidingWindow(_params(), slack)
    est_prev = np.zeros(2)
    for k in range(n):
        vals = gtsam.Values()
        vals.insert(P(k), est_prev)
        fs = [_scalar_factor(P(k), z[k])]
        if k == 0:
            fs.append(
                gtsam.PriorFactorVector(P(0), np.zeros(2), gtsam.noiseModel.Gaussian.Covariance(P0))
            )
        else:
            q = gtsam.noiseModel.Gaussian.Covariance(Q)
            fs.append(gtsam.BetweenFactorVector(P(k - 1), P(k), np.zeros(2), q))
        if k in d:
            fs.append(
                gtsam.PriorFactorVector(P(k), d[k], gtsam.noiseModel.Isotropic.Sigma(2, SIG_D))
            )
        w.add(k, fs, vals)
        est = w.estimate()
        yield k, w, est
        est_prev = est.atVector(P(k))
        if k - lag + 1 >= 0:
            w.slide(k - lag + 1, est)


@pytest.mark.parametrize("lag, slack", [(4, 1), (6, 3), (5, 7)])
def test_window_matches_kalman_filter_and_least_squares(lag, slack):
    n = 40
    z, d = _data(n)
    kf = _kalman(z, d)
    for k, w, est in _window_run(n, lag, slack, z, d):
        x, C = kf[k]
        np.testing.assert_allclose(est.atVector(P(k)), x, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(w.isam.marginalCovariance(P(k)), C, rtol=1e-8, atol=1e-10)
        j = max(0, k - lag + 1)
        xs, Cs = _least_squares(z, d, k, j)
        np.testing.assert_allclose(est.atVector(P(j)), xs, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(w.isam.marginalCovariance(P(j)), Cs, rtol=1e-8, atol=1e-10)
    # it did slide (else the test would not test marginalisation), and kept what it should
    assert w.marginalisations >= (n - lag) // max(slack, 1) - 1 > 0
    assert w.start >= n - lag - slack
    assert sorted(w.keys) == list(range(w.start, n))


def test_window_refuses_bad_arguments():
    with pytest.raises(ValueError, match="slack = 0"):
        SlidingWindow(_params(), 0)
    z, d = _data(3)
    run = _window_run(3, 10, 1, z, d)
    _, w, est = next(run)
    with pytest.raises(ValueError, match="window ends at 0"):
        w.slide(2, est)


def test_window_rebuilt_after_a_failed_update_continues_exactly():
    """An update that throws leaves iSAM2 holding the keyframe ("key already exists" on a
    retry); :meth:`SlidingWindow.rebuild` at the last estimate lets the keyframe be added
    again, here with its random-walk factor only, and the window is then the Kalman filter
    without that keyframe's measurements (relative 1e-8, as above)."""
    n, lag, slack, bad = 30, 5, 2, 17
    z, d = _data(n)
    d.pop(bad, None)
    kf = _kalman(z, d, skip={bad})
    w = SlidingWindow(_params(), slack)
    est = None
    for k in range(n):
        vals = gtsam.Values()
        vals.insert(P(k), est.atVector(P(k - 1)) if k else np.zeros(2))
        if k == 0:
            p0 = gtsam.noiseModel.Gaussian.Covariance(P0)
            motion = [gtsam.PriorFactorVector(P(0), np.zeros(2), p0)]
        else:
            q = gtsam.noiseModel.Gaussian.Covariance(Q)
            motion = [gtsam.BetweenFactorVector(P(k - 1), P(k), np.zeros(2), q)]
        meas = [_scalar_factor(P(k), z[k])]
        if k in d:
            meas.append(
                gtsam.PriorFactorVector(P(k), d[k], gtsam.noiseModel.Isotropic.Sigma(2, SIG_D))
            )
        if k == bad:

            def boom(this, values, jacobians):
                raise RuntimeError("a measurement that cannot be evaluated")

            meas = [gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1.0), [P(k)], boom)]
            with pytest.raises(RuntimeError):
                w.add(k, motion + meas, vals)
            with pytest.raises(RuntimeError, match="already exists"):
                w.add(k, motion, vals)  # what the solver did before
            w.rebuild(est)
            w.add(k, motion, vals)
        else:
            w.add(k, motion + meas, vals)
        est = w.estimate()
        x, C = kf[k]
        np.testing.assert_allclose(est.atVector(P(k)), x, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(w.isam.marginalCovariance(P(k)), C, rtol=1e-8, atol=1e-10)
        if k - lag + 1 >= 0:
            w.slide(k - lag + 1, est)
