"""The INS error model along a running solution: the free-inertial 3-D psi-angle equations.

The one linear model of how a local-level INS's errors grow (Groves 2013, section 14.2.2):
used by the posterior Cramér-Rao bound (:mod:`gravfg.analysis.bound`, through
:mod:`gravfg.analysis.error_models`, which re-exports it) and by the marginalised particle
filter (:mod:`gravfg.estimators.mpf`), whose Kalman part runs on it. It sits beside
:mod:`gravfg.strapdown` (rank 2) so that estimators may use it without importing the analysis.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from gravfg import earth

#: Error-state order of :func:`ins_error_model` (NED position, velocity, psi angles, NED biases).
STATES = ("dN", "dE", "dD", "dvN", "dvE", "dvD", "psiN", "psiE", "psiD",
          "baN", "baE", "baD", "bgN", "bgE", "bgD")  # fmt: skip


def _psi_matrices(lat, v_n, g, r):
    """Continuous-time system matrix A (15 x 15) of the 3-D psi-angle error model."""
    w_ie = earth.earth_rate_n(lat)
    w_en = earth.transport_rate_n(np.array([lat, 0.0, 0.0]), v_n)
    w_in = w_ie + w_en
    w_c = 2 * w_ie + w_en

    def skew(w):
        return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])

    A = np.zeros((15, 15))
    A[0:3, 3:6] = np.eye(3)
    # gravity error of a position error: Schuler (-g/R) horizontally, +2g/R down (unstable)
    A[3, 0] = A[4, 1] = -g / r
    A[5, 2] = 2.0 * g / r
    # -psi x f = f x psi with f = (0, 0, -g): (g psiE, -g psiN, 0)
    A[3:6, 6:9] = skew(np.array([0.0, 0.0, -g]))
    A[3:6, 3:6] = -skew(w_c)  # Coriolis and transport: the Eotvos term couples dvE into dvD
    A[3:6, 9:12] = np.eye(3)
    A[6:9, 6:9] = -skew(w_in)
    A[6:9, 12:15] = np.eye(3)
    return A


def ins_error_model(
    dt: float,
    lat: float | np.ndarray,
    accel_noise: float,
    gyro_noise: float,
    v_n: np.ndarray | None = None,
    g: float | None = None,
    C_nb: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete free-inertial INS error model (3-D psi-angle form), steps of ``dt``.

    The psi-angle error equations of a local-level INS (Groves 2013, section 14.2.2) in NED,
    vertical channel included and *free* (no altimeter loop: the altimeter enters the bound as a
    measurement, see :func:`route_bound`)::

        d(dr)/dt   = dv
        d(dv)/dt   = -psi x f_n + dg(dr) - (2 w_ie + w_en) x dv + ba + w_a
        d(psi)/dt  = -(w_ie + w_en) x psi + bg + w_g
        biases constant

    with ``f_n = (0, 0, -g)`` (level flight) and ``dg(dr) = (-g/R dN, -g/R dE, 2g/R dD)``: the
    Schuler loop closes horizontally through the gravity error of the position error, the
    vertical channel diverges (time constant ``sqrt(R / 2g)``, 9.5 min) unless measured. The
    Coriolis term couples the east velocity error into the vertical channel
    (``2 w_ie cos(lat) + v_E / R``, ~9e-5 s^-1), so an altimeter observes it.

    Parameters
    ----------
    dt : float
        Step, s.
    lat : float or ndarray, shape (m,)
        Latitude for g, R and the Earth rate, rad; an array gives one step per entry
        (time-varying coefficients along a route).
    accel_noise, gyro_noise : float
        White-noise densities, m/s^2/sqrt(Hz) and rad/s/sqrt(Hz).
    v_n : ndarray, shape (3,) or (m, 3), optional
        Velocity for the transport rate, m/s (default: at rest).
    g : float, optional
        Gravity, m/s^2 (default: normal gravity at ``lat``).
    C_nb : ndarray, shape (3, 3) or (m, 3, 3), optional
        Attitude: when given, the bias states are *body-frame* accelerometer and gyro biases
        (their columns of the system matrix rotated by ``C_nb``, constant over the step), as
        an IMU's are; default: NED biases (the bound's form).

    Returns
    -------
    F, Q : ndarray, shape (15, 15), or (m, 15, 15) for an array ``lat``
        Transition matrix and process-noise covariance (Van Loan).
    """
    lats = np.atleast_1d(np.asarray(lat, float))
    vs = np.zeros((lats.size, 3)) if v_n is None else np.broadcast_to(v_n, (lats.size, 3))
    n = len(STATES)
    G = np.zeros((n, 6))
    G[3:6, 0:3] = np.eye(3)
    G[6:9, 3:6] = np.eye(3)
    GQG = G @ np.diag([accel_noise**2] * 3 + [gyro_noise**2] * 3) @ G.T
    M = np.zeros((lats.size, 2 * n, 2 * n))
    Cs = None if C_nb is None else np.broadcast_to(C_nb, (lats.size, 3, 3))
    for i, (la, v) in enumerate(zip(lats, vs, strict=True)):
        gi = float(earth.normal_gravity(la, 0.0)) if g is None else g
        r_n, r_e = earth.radii(la)
        A = _psi_matrices(float(la), np.asarray(v, float), gi, math.sqrt(float(r_n * r_e)))
        if Cs is not None:
            A[3:6, 9:12] = A[3:6, 9:12] @ Cs[i]
            A[6:9, 12:15] = A[6:9, 12:15] @ Cs[i]
        M[i, :n, :n] = -A
        M[i, :n, n:] = GQG
        M[i, n:, n:] = A.T
    E = expm(M * dt)
    F = np.swapaxes(E[:, n:, n:], 1, 2)
    Q = F @ E[:, :n, n:]
    Q = 0.5 * (Q + np.swapaxes(Q, 1, 2))
    if np.ndim(lat) == 0:
        return F[0], Q[0]
    return F, Q


def level_rotation(lat: float, h: float) -> np.ndarray:
    """``J = d theta_n / d p_n``: how a NED position error rotates the local level, rad/m.

    The computed navigation frame at the INS's position is rotated from the one at the truth by
    ``theta_n = J dp_n = (dE / (R_E + h), -dN / (R_N + h), -dE tan(lat) / (R_E + h))``, and the
    psi angle is the attitude error relative to the computed frame: ``psi = phi - J dp`` with
    ``phi`` the local-level attitude error. An INS whose level is right (``phi = 0``) but whose
    position is 10 km off has ``psi`` = 1.6 mrad, which cancels the position error's Schuler
    term exactly (no acceleration error). The MPF's prior and feedback, the bound's initial
    covariance (:mod:`gravfg.analysis.bound`) and the smoothers' initial priors
    (``smoother.imu_model.prior_covariances``, tested against finite differences of ``C_en`` in
    tests/test_cold_start.py) all take it from here.

    Parameters
    ----------
    lat : float
        Geodetic latitude, rad.
    h : float
        Height, m.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    r_n, r_e = (float(r) for r in earth.radii(lat))
    return np.array(
        [[0.0, 1.0 / (r_e + h), 0.0], [-1.0 / (r_n + h), 0.0, 0.0],
         [0.0, -math.tan(lat) / (r_e + h), 0.0]]
    )  # fmt: skip
