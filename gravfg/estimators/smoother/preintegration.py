"""GTSAM's IMU preintegration of a whole flight in one compiled call, and its hand-over to GTSAM.

Model (GTSAM 4.3 ``TangentPreintegration`` with ``PreintegratedImuMeasurements``)
    Per interval the state is the 9-vector ``zeta = [theta, p, v]`` (``theta`` the rotation
    vector of ``R = exp(theta)``), with its bias Jacobians ``H_a = d zeta / d b_a`` and
    ``H_w = d zeta / d b_w`` (9 x 3 each) and its covariance ``P`` (9 x 9). A sample
    ``(a, omega)`` held for ``dt`` (zero bias estimate, no ``body_P_sensor``) updates, with
    ``Jr`` the right Jacobian of ``exp`` at ``theta`` and ``R = exp(theta)`` before the step::

        theta' = theta + Jr^-1 omega dt
        p'     = p + v dt + R a dt^2 / 2
        v'     = v + R a dt
        A = [[I + d(Jr^-1 omega)/d theta dt, 0, 0], [M dt^2 / 2, I, I dt], [M dt, 0, I]],
        M = R [-a]x Jr,  B = [0; R dt^2 / 2; R dt],  C = [Jr^-1 dt; 0; 0]
        H_a' = A H_a - B,  H_w' = A H_w - C
        P' = A P A^T + B (Q_a / dt) B^T + C (Q_w / dt) C^T + [0, Q_i dt, 0] (position block)

    with ``Q_a``, ``Q_w``, ``Q_i`` the params' accelerometer, gyro and integration
    covariances. :func:`preintegrate` runs this for every interval of a flight; the tests
    compare every quantity with GTSAM's own sample-by-sample PIM to rounding. The
    coefficients of ``exp``, ``Jr`` and ``Jr^-1`` switch to their Taylor series below
    ``|theta|^2 = 1e-4`` (where the closed forms cancel; the series' first omitted term is
    below 1e-16 there).
Hand-over (:func:`synthetic_path`)
    The Python wrapper cannot set a PIM's state, and a PIM rebuilt from text (``deserialize``)
    carries its own copy of the params, whose gravity :class:`ImuChain.anchor
    <gravfg.estimators.smoother.imu_model.ImuChain>` could no longer move. So each interval's
    PIM is integrated in GTSAM from a short synthetic path that lands on the same ``zeta``.
    :func:`preintegrate` records ``theta`` and ``v`` at ``K + 1`` knots ``t_j = j h``,
    ``h = T / K`` (``K`` the largest divisor of the interval's samples up to
    :data:`SYNTHETIC_KNOTS`); the path has ``K + 1`` steps of ``h / 2, h, ..., h, h / 2``.
    Step ``j`` starts at knot ``j``'s rotation and turns at ``omega_j = Jr(theta_j)
    (theta_{j+1} - theta_j) / dt_j``, so GTSAM's update lands on knot ``j + 1`` (to rounding; the
    last step holds ``theta``). Its body acceleration is ``a_j = R_j^T u_j``, with ``u_j``
    the knots' velocity slope plus a constant and a linear-in-time correction solved so that
    the path's ``v`` and ``p`` are the interval's. GTSAM's own update then gives ``zeta`` to
    rounding (tests). The factor's noise model is then replaced by the
    exact noise (next), with ``cloneWithNewNoiseModel``, which keeps the factor's type.
Noise model (:func:`residual_covariance`)
    GTSAM 4.3's ``ImuFactor``/``ImuFactor2`` do not whiten with ``preintMeasCov()`` (the
    covariance of ``zeta``) but with ``residualCovariance()``: ``P`` carried to the error's
    coordinates (``NavState.localCoordinates`` at the prediction,
    ``D = diag(Jr(theta), R^T, R^T)``) and lifted into the rotating frame
    (``L = I`` but ``L[v, p] = -A^T [omega_c]x A``, ``A`` the attitude the PIM predicts from
    the identity state): ``L D P D^T L^T``. With the Earth rate as ``omegaCoriolis`` this
    differs from ``P`` by 2e-4 in correlation units (position-velocity terms). The chain's
    factors get it from the exact ``P``; the tests compare it with the noise model of
    GTSAM's own factor on the sample-by-sample PIM (to 1e-14 in correlation units).
Bias Jacobians
    What the synthetic path cannot reproduce is ``H_a``, ``H_w``: they are those of the
    synthetic path (its rotation and accelerations sampled at ``K + 1`` steps), not of the
    flown one. ``H_a`` agrees to about 3e-7 of its size, ``H_w`` to about 5 % (its position
    rows are quadratures of the rotation's gyro-bias Jacobian weighted by the specific
    force, first-order in the step ``T / K``). At zero bias the factor's error and its state
    Jacobians are the exact path's to rounding; its bias Jacobians, and so its error at a
    non-zero bias, are off by the difference. Measured (tests/test_preintegration.py) at a
    3-sigma Table 1 bias (31.6 micro-g, 0.05 micro-rad/s on every axis), 5 s keyframes: the
    whitened error moves by 1.9e-3 of a factor sigma on the paper's level flight and by
    3.4e-3 in a 3 deg/s banked turn with a climb; the bias Jacobians by 6.5e-4 and 1.2e-3
    sigma per bias sigma.
"""

from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np
from numba import njit

#: Knots of the synthetic path that hands a preintegrated interval to GTSAM (its steps are
#: one more), at most: the largest divisor of the interval's samples up to this.
SYNTHETIC_KNOTS = 25

#: Below this |theta|^2 the rotation coefficients use their Taylor series.
_TAYLOR_THETA2 = 1e-4


@njit(cache=True, inline="always")
def _coefficients(x: float) -> tuple:  # pragma: no cover - compiled
    """sin(t)/t, (1-cos t)/t^2, (1-A)/t^2, Jr^-1's, and the derivative ones, at t^2 = x."""
    if x < _TAYLOR_THETA2:
        a = 1.0 - x / 6.0 * (1.0 - x / 20.0 * (1.0 - x / 42.0))
        b = 0.5 - x / 24.0 * (1.0 - x / 30.0 * (1.0 - x / 56.0))
        c = 1.0 / 6.0 - x / 120.0 * (1.0 - x / 42.0 * (1.0 - x / 72.0))
        d = 1.0 / 12.0 + x / 720.0 + x * x / 30240.0 + x * x * x / 1209600.0
        e = 1.0 / 12.0 - x / 180.0 + x * x / 6720.0 - x * x * x / 453600.0
        f = 1.0 / 60.0 - x / 1260.0 + x * x / 60480.0 - x * x * x / 4989600.0
    else:
        t = np.sqrt(x)
        s2 = np.sin(0.5 * t)
        a = np.sin(t) / t
        b = 2.0 * s2 * s2 / x
        c = (1.0 - a) / x
        d = (1.0 - a / (2.0 * b)) / x
        e = (2.0 * b - a) / x
        f = (3.0 * c - b) / x
    return a, b, c, d, e, f


@njit(cache=True, inline="always")
def _step(  # noqa: C901 - one flat compiled update, as GTSAM writes it
    a_b, w_b, dt, qa, qw, qi, z, Ha, Hw, P, R, Ji, Hf, M, T, AP, tmp, m3, v3
):  # pragma: no cover - compiled
    th0, th1, th2 = z[0], z[1], z[2]
    x = th0 * th0 + th1 * th1 + th2 * th2
    ca, cb, cc, cd, ce, cf = _coefficients(x)
    # W = [theta]x, WW = theta theta^T - x I
    W = m3[0]
    W[0, 0], W[0, 1], W[0, 2] = 0.0, -th2, th1
    W[1, 0], W[1, 1], W[1, 2] = th2, 0.0, -th0
    W[2, 0], W[2, 1], W[2, 2] = -th1, th0, 0.0
    th = z[0:3]
    Jr = m3[1]
    for i in range(3):
        for j in range(3):
            ww = th[i] * th[j] - (x if i == j else 0.0)
            one = 1.0 if i == j else 0.0
            R[i, j] = one + ca * W[i, j] + cb * ww
            Jr[i, j] = one - cb * W[i, j] + cc * ww
            Ji[i, j] = one + 0.5 * W[i, j] + cd * ww
    wt = v3[0]
    an = v3[1]
    for i in range(3):
        wt[i] = Ji[i, 0] * w_b[0] + Ji[i, 1] * w_b[1] + Ji[i, 2] * w_b[2]
        an[i] = R[i, 0] * a_b[0] + R[i, 1] * a_b[1] + R[i, 2] * a_b[2]
    # d(Jr c)/d theta at c = Jr^-1 omega, then d(Jr^-1 omega)/d theta = -Jr^-1 that
    c0, c1, c2 = wt[0], wt[1], wt[2]
    wc = v3[2]
    wc[0], wc[1], wc[2] = th1 * c2 - th2 * c1, th2 * c0 - th0 * c2, th0 * c1 - th1 * c0
    tc = th0 * c0 + th1 * c1 + th2 * c2
    wwc = v3[3]
    for i in range(3):
        wwc[i] = th[i] * tc - x * wt[i]
    Cx = m3[2]
    Cx[0, 0], Cx[0, 1], Cx[0, 2] = 0.0, -c2, c1
    Cx[1, 0], Cx[1, 1], Cx[1, 2] = c2, 0.0, -c0
    Cx[2, 0], Cx[2, 1], Cx[2, 2] = -c1, c0, 0.0
    for i in range(3):
        for j in range(3):
            h = cb * Cx[i, j] + ce * wc[i] * th[j] - cf * wwc[i] * th[j]
            h += cc * ((tc if i == j else 0.0) + th[i] * wt[j] - 2.0 * wt[i] * th[j])
            Hf[i, j] = h
    for i in range(3):
        for j in range(3):
            T[i, j] = (1.0 if i == j else 0.0) - dt * (
                Ji[i, 0] * Hf[0, j] + Ji[i, 1] * Hf[1, j] + Ji[i, 2] * Hf[2, j]
            )
    # M = R [-a]x Jr
    Ax = m3[3]
    Ax[0, 0], Ax[0, 1], Ax[0, 2] = 0.0, a_b[2], -a_b[1]
    Ax[1, 0], Ax[1, 1], Ax[1, 2] = -a_b[2], 0.0, a_b[0]
    Ax[2, 0], Ax[2, 1], Ax[2, 2] = a_b[1], -a_b[0], 0.0
    for i in range(3):
        for j in range(3):
            tmp[i, j] = R[i, 0] * Ax[0, j] + R[i, 1] * Ax[1, j] + R[i, 2] * Ax[2, j]
    for i in range(3):
        for j in range(3):
            M[i, j] = tmp[i, 0] * Jr[0, j] + tmp[i, 1] * Jr[1, j] + tmp[i, 2] * Jr[2, j]
    h2 = 0.5 * dt * dt
    # state
    for i in range(3):
        z[i] += wt[i] * dt
        z[3 + i] += z[6 + i] * dt + an[i] * h2
        z[6 + i] += an[i] * dt
    # bias Jacobians: H_a's rotation rows stay zero (B has none, A's rotation rows see only
    # them); rows [theta, p, v] of A H: [T H0, Mh2 H0 + Hp + dt Hv, Mdt H0 + Hv]
    for j in range(3):
        for i in range(3):
            Ha[3 + i, j] += dt * Ha[6 + i, j] - R[i, j] * h2
            Ha[6 + i, j] -= R[i, j] * dt
        for i in range(3):
            m0 = M[i, 0] * Hw[0, j] + M[i, 1] * Hw[1, j] + M[i, 2] * Hw[2, j]
            Hw[3 + i, j] += m0 * h2 + dt * Hw[6 + i, j]
            Hw[6 + i, j] += m0 * dt
        for i in range(3):
            tmp[i, j] = T[i, 0] * Hw[0, j] + T[i, 1] * Hw[1, j] + T[i, 2] * Hw[2, j]
        for i in range(3):
            Hw[i, j] = tmp[i, j] - Ji[i, j] * dt
    # covariance: AP = A P (row blocks), then P = AP A^T (column blocks)
    for j in range(9):
        for i in range(3):
            t0 = T[i, 0] * P[0, j] + T[i, 1] * P[1, j] + T[i, 2] * P[2, j]
            m0 = M[i, 0] * P[0, j] + M[i, 1] * P[1, j] + M[i, 2] * P[2, j]
            AP[i, j] = t0
            AP[3 + i, j] = m0 * h2 + P[3 + i, j] + dt * P[6 + i, j]
            AP[6 + i, j] = m0 * dt + P[6 + i, j]
    for i in range(9):
        for j in range(3):
            t0 = AP[i, 0] * T[j, 0] + AP[i, 1] * T[j, 1] + AP[i, 2] * T[j, 2]
            m0 = AP[i, 0] * M[j, 0] + AP[i, 1] * M[j, 1] + AP[i, 2] * M[j, 2]
            P[i, j] = t0
            P[i, 3 + j] = m0 * h2 + AP[i, 3 + j] + dt * AP[i, 6 + j]
            P[i, 6 + j] = m0 * dt + AP[i, 6 + j]
    # noise: R Qa R^T / dt into [p, v] x [p, v], Jr^-1 Qw Jr^-T dt into theta, Qi dt into p
    for i in range(3):
        for j in range(3):
            tmp[i, j] = R[i, 0] * qa[0, j] + R[i, 1] * qa[1, j] + R[i, 2] * qa[2, j]
            Hf[i, j] = Ji[i, 0] * qw[0, j] + Ji[i, 1] * qw[1, j] + Ji[i, 2] * qw[2, j]
    for i in range(3):
        for j in range(3):
            ra = (tmp[i, 0] * R[j, 0] + tmp[i, 1] * R[j, 1] + tmp[i, 2] * R[j, 2]) / dt
            jw = (Hf[i, 0] * Ji[j, 0] + Hf[i, 1] * Ji[j, 1] + Hf[i, 2] * Ji[j, 2]) * dt
            P[i, j] += jw
            P[3 + i, 3 + j] += ra * h2 * h2 + qi[i, j] * dt
            P[3 + i, 6 + j] += ra * h2 * dt
            P[6 + i, 3 + j] += ra * dt * h2
            P[6 + i, 6 + j] += ra * dt * dt


@njit(cache=True)
def _preintegrate(
    f, w, dt, steps, qa, qw, qi, pre, h_acc, h_gyro, cov, knot_every, knot_th, knot_v
):  # pragma: no cover - compiled
    R = np.empty((3, 3))
    Ji = np.empty((3, 3))
    Hf = np.empty((3, 3))
    M = np.empty((3, 3))
    T = np.empty((3, 3))
    tmp = np.empty((3, 3))
    AP = np.empty((9, 9))
    m3 = np.empty((4, 3, 3))
    v3 = np.empty((4, 3))
    nk = knot_th.shape[1] - 1
    for k in range(pre.shape[0]):
        z = pre[k]
        Ha = h_acc[k]
        Hw = h_gyro[k]
        P = cov[k]
        for s in range(steps):
            if s % knot_every == 0:
                for j in range(3):
                    knot_th[k, s // knot_every, j] = z[j]
                    knot_v[k, s // knot_every, j] = z[6 + j]
            i = k * steps + s
            _step(f[i], w[i], dt, qa, qw, qi, z, Ha, Hw, P, R, Ji, Hf, M, T, AP, tmp, m3, v3)
        for j in range(3):
            knot_th[k, nk, j] = z[j]
            knot_v[k, nk, j] = z[6 + j]


class Preintegrated(NamedTuple):
    """Every interval of a flight preintegrated (:func:`preintegrate`); ``n`` intervals."""

    #: ``[theta, p, v]`` per interval (rad, m, m/s), GTSAM's ``preintegrated()``, (n, 9).
    preintegrated: np.ndarray
    #: Its Jacobians with respect to the accelerometer and gyro biases, (n, 9, 3) each.
    h_acc: np.ndarray
    h_gyro: np.ndarray
    #: GTSAM's ``preintMeasCov()``, (n, 9, 9).
    cov: np.ndarray
    #: ``theta`` and ``v`` at the knots, every ``T / K`` s from 0 to ``T``, (n, K + 1, 3).
    knot_theta: np.ndarray
    knot_v: np.ndarray


def knots_for(steps: int, target: int = SYNTHETIC_KNOTS) -> int:
    """The knots ``K`` of an interval of ``steps`` samples: its largest divisor <= ``target``."""
    return max(d for d in range(1, min(steps, target) + 1) if steps % d == 0)


def preintegrate(
    f_b: np.ndarray,
    omega_b: np.ndarray,
    dt: float,
    steps: int,
    accel_cov: np.ndarray,
    gyro_cov: np.ndarray,
    integration_cov: np.ndarray,
    knots: int | None = None,
) -> Preintegrated:
    """Preintegrate every interval of ``steps`` samples as GTSAM's PIM does (module doc).

    Parameters
    ----------
    f_b, omega_b : ndarray, shape (n * steps, 3)
        Specific force (m/s^2, as GTSAM integrates it: resolved at the start of each step,
        :func:`~gravfg.estimators.smoother.imu_model.mid_step_to_start`) and angular rate
        (rad/s) samples.
    dt : float
        Sample interval, s.
    steps : int
        Samples per interval.
    accel_cov, gyro_cov, integration_cov : ndarray, shape (3, 3)
        The params' continuous-time covariances ((m/s^2)^2/Hz, (rad/s)^2/Hz, (m/s)^2/Hz).
    knots : int, optional
        Knots ``K`` recorded per interval (a divisor of ``steps``; default
        :func:`knots_for`).

    Returns
    -------
    Preintegrated
    """
    f = np.ascontiguousarray(f_b, dtype=float)
    w = np.ascontiguousarray(omega_b, dtype=float)
    steps = int(steps)
    if f.ndim != 2 or f.shape[1] != 3 or w.shape != f.shape:
        raise ValueError(f"f_b {f.shape}, omega_b {w.shape}: expected two (n, 3) arrays")
    if steps < 1 or f.shape[0] % steps:
        raise ValueError(f"steps = {steps}: expected a divisor of the {f.shape[0]} samples")
    if not dt > 0 or not np.isfinite(dt):
        raise ValueError(f"dt = {dt}: expected a sample interval > 0 s")
    for name, a in (("f_b", f), ("omega_b", w)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}: non-finite sample at index {int(np.argmax(bad))}")
    knots = knots_for(steps) if knots is None else int(knots)
    if knots < 1 or steps % knots:
        raise ValueError(f"knots = {knots}: expected a divisor of steps = {steps}")
    covs = []
    for name, c in (
        ("accel_cov", accel_cov),
        ("gyro_cov", gyro_cov),
        ("integration_cov", integration_cov),
    ):
        c = np.ascontiguousarray(c, dtype=float)
        if c.shape != (3, 3):
            raise ValueError(f"{name} has shape {c.shape}: expected (3, 3)")
        if not np.isfinite(c).all():
            raise ValueError(f"{name}: non-finite covariance {c.tolist()}")
        covs.append(c)
    n = f.shape[0] // steps
    out = Preintegrated(
        np.zeros((n, 9)),
        np.zeros((n, 9, 3)),
        np.zeros((n, 9, 3)),
        np.zeros((n, 9, 9)),
        np.zeros((n, knots + 1, 3)),
        np.zeros((n, knots + 1, 3)),
    )
    _preintegrate(f, w, float(dt), steps, *covs, *out[:4], steps // knots, *out[4:])
    return out


@njit(cache=True)
def _exp_and_jr_kernel(v, R, Jr):  # pragma: no cover - compiled
    for m in range(v.shape[0]):
        th0, th1, th2 = v[m, 0], v[m, 1], v[m, 2]
        x = th0 * th0 + th1 * th1 + th2 * th2
        ca, cb, cc, _, _, _ = _coefficients(x)
        W = np.array([[0.0, -th2, th1], [th2, 0.0, -th0], [-th1, th0, 0.0]])
        for i in range(3):
            for j in range(3):
                ww = v[m, i] * v[m, j] - (x if i == j else 0.0)  # ([v]x)^2
                one = 1.0 if i == j else 0.0
                R[m, i, j] = one + ca * W[i, j] + cb * ww
                Jr[m, i, j] = one - cb * W[i, j] + cc * ww


def _exp_and_jr(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """exp([v]x) and its right Jacobian ``Jr`` of rotation vectors (..., 3).

    The update's own coefficients (:func:`_coefficients`), as :func:`_step` builds them.
    """
    v = np.asarray(v, float)
    flat = np.ascontiguousarray(v.reshape(-1, 3))
    R = np.empty((flat.shape[0], 3, 3))
    Jr = np.empty((flat.shape[0], 3, 3))
    _exp_and_jr_kernel(flat, R, Jr)
    return R.reshape(v.shape[:-1] + (3, 3)), Jr.reshape(v.shape[:-1] + (3, 3))


def synthetic_path(
    pre: Preintegrated, interval: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples whose GTSAM preintegration lands on ``pre`` (module doc, Hand-over).

    ``K + 1`` steps: the knots' rotations held for ``h / 2, h, ..., h, h / 2``
    (``h = T / K``), each step rotating to the next knot, and accelerations from the knots'
    velocities corrected to land on the interval's velocity and position.

    Parameters
    ----------
    pre : Preintegrated
    interval : float
        The intervals' duration ``T``, s.

    Returns
    -------
    acc, omega : ndarray, shape (n, K + 1, 3)
        Body-frame specific force (m/s^2) and rate (rad/s) of each step.
    dts : ndarray, shape (K + 1,)
        The steps' durations, s.
    """
    T = float(interval)
    if not (T > 0 and np.isfinite(T)):
        raise ValueError(f"interval = {interval}: expected the intervals' duration > 0 s")
    th, kv = pre.knot_theta, pre.knot_v
    K = th.shape[1] - 1
    h = T / K
    dts = np.full(K + 1, h)
    dts[0] = dts[-1] = 0.5 * h
    t0 = np.r_[0.0, (np.arange(1, K + 1) - 0.5) * h]  # the steps' start times
    R, Jr = _exp_and_jr(th)
    omega = np.zeros_like(th)
    dth = np.diff(th, axis=1) / dts[:-1, None]
    omega[:, :-1] = np.einsum("nkij,nkj->nki", Jr[:, :-1], dth)
    # each step's preintegration-frame acceleration: the knots' velocity slope, then a
    # constant and a linear-in-time correction that land on v and p exactly
    u = np.empty_like(kv)
    if K == 1:
        u[:] = (kv[:, 1:2] - kv[:, 0:1]) / h
    else:
        u[:, 0] = (kv[:, 1] - kv[:, 0]) / h
        u[:, -1] = (kv[:, -1] - kv[:, -2]) / h
        u[:, 1:-1] = (kv[:, 2:] - kv[:, :-2]) / (2.0 * h)
    wv = dts
    wp = dts * (T - t0 - 0.5 * dts)
    c = t0 + 0.5 * dts - 0.5 * T
    A = np.array([[wv.sum(), wv @ c], [wp.sum(), wp @ c]])
    rhs_v = pre.preintegrated[:, 6:9] - np.einsum("k,nki->ni", wv, u)
    rhs_p = pre.preintegrated[:, 3:6] - np.einsum("k,nki->ni", wp, u)
    d = np.linalg.solve(A, np.stack([rhs_v, rhs_p], axis=1))  # (n, 2, 3)
    u += d[:, 0:1, :] + c[None, :, None] * d[:, 1:2, :]
    acc = np.einsum("nkji,nkj->nki", R, u)  # R_j^T u_j
    return acc, omega, dts


def residual_covariance(
    cov: np.ndarray, theta: np.ndarray, attitude: np.ndarray, omega_coriolis: np.ndarray
) -> np.ndarray:
    """GTSAM 4.3's factor noise (``residualCovariance()``) of preintegrated covariances.

    The factor's error is ``NavState.localCoordinates`` at the prediction, so ``P`` (on
    ``zeta``) maps through ``D = diag(Jr(theta), R^T, R^T)`` (``R = exp(theta)``), and the
    rotating frame lifts the velocity by ``-A^T [omega]x A`` of the position (``A`` the
    attitude predicted from the identity): ``L D P D^T L^T`` (module doc, Noise model).

    Parameters
    ----------
    cov : ndarray, shape (n, 9, 9)
        ``preintMeasCov()`` per interval.
    theta : ndarray, shape (n, 3)
        The intervals' preintegrated rotation vectors, rad.
    attitude : ndarray, shape (n, 3, 3)
        The attitude each interval's PIM predicts from the identity state (``predict``).
    omega_coriolis : ndarray, shape (3,)
        The params' ``omegaCoriolis``, rad/s.

    Returns
    -------
    ndarray, shape (n, 9, 9)
    """
    R, Jr = _exp_and_jr(np.asarray(theta, float))
    n = R.shape[0]
    D = np.zeros((n, 9, 9))
    D[:, 0:3, 0:3] = Jr
    D[:, 3:6, 3:6] = np.swapaxes(R, 1, 2)
    D[:, 6:9, 6:9] = np.swapaxes(R, 1, 2)
    w = np.asarray(omega_coriolis, float)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    A = np.asarray(attitude, float)
    L = np.broadcast_to(np.eye(9), (n, 9, 9)).copy()
    L[:, 6:9, 3:6] = -np.swapaxes(A, 1, 2) @ W @ A
    G = L @ D
    out = G @ np.asarray(cov, float) @ np.swapaxes(G, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def handed_over_pim(
    params: gtsam.PreintegrationParams, acc: np.ndarray, omega: np.ndarray, dts: np.ndarray
) -> gtsam.PreintegratedImuMeasurements:
    """A PIM on ``params`` integrated from one interval's synthetic path.

    Parameters
    ----------
    params : gtsam.PreintegrationParams
        The params the PIM points to (its gravity can be moved afterwards).
    acc, omega : ndarray, shape (K + 1, 3)
        One interval's rows of :func:`synthetic_path`'s ``acc`` (m/s^2), ``omega`` (rad/s).
    dts : ndarray, shape (K + 1,)
        The steps' durations, s.

    Returns
    -------
    gtsam.PreintegratedImuMeasurements
    """
    acc, omega, dts = (np.asarray(x, float) for x in (acc, omega, dts))
    if not (acc.ndim == 2 and acc.shape[1] == 3 and omega.shape == acc.shape
            and dts.shape == acc.shape[:1]):  # fmt: skip
        raise ValueError(
            f"acc {acc.shape}, omega {omega.shape}, dts {dts.shape}: expected (K + 1, 3), "
            "(K + 1, 3), (K + 1,)"
        )
    pim = gtsam.PreintegratedImuMeasurements(params)
    for a, w, h in zip(acc, omega, dts, strict=True):
        pim.integrateMeasurement(a, w, h)
    return pim
