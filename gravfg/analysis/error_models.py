"""Linear INS error models along a trajectory, for the posterior Cramér-Rao bound.

The free-inertial 3-D psi-angle model (:func:`ins_error_model`) and our own strapdown step
differentiated numerically along the truth (:func:`linearised_ins_model`): two derivations of
the same error dynamics, tested to agree.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import expm

from gravfg import earth
from gravfg.earth.rotations import _rodrigues_into
from gravfg.strapdown import _step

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
    for i, (la, v) in enumerate(zip(lats, vs, strict=True)):
        gi = float(earth.normal_gravity(la, 0.0)) if g is None else g
        r_n, r_e = earth.radii(la)
        A = _psi_matrices(float(la), np.asarray(v, float), gi, math.sqrt(float(r_n * r_e)))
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


#: Error-state order of :func:`linearised_ins_model` (body-frame biases).
LIN_STATES = ("dN", "dE", "dh", "dvN", "dvE", "dvD", "thN", "thE", "thD",
              "bax", "bay", "baz", "bgx", "bgy", "bgz")  # fmt: skip
_STEP = np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-6,
                  1e-5, 1e-5, 1e-5, 1e-8, 1e-8, 1e-8])  # fmt: skip


@njit(cache=True)
def _perturbed_steps(x0, f, w, dt, pert, out):
    """Propagate the truth state and its perturbations over one free-inertial interval (numba).

    ``pert[j]`` holds (dN m, dE m, dh m, dv NED m/s, dtheta rad, b_a, b_g); the result
    ``out[j]`` is the packed state at the end of the interval.
    """
    work = np.empty((4, 3, 3))
    n = f.shape[0]
    for j in range(pert.shape[0]):
        x = x0.copy()
        r_n, r_e = earth.radii_kernel(x[0])
        x[0] += pert[j, 0] / (r_n + x[2])
        x[1] += pert[j, 1] / ((r_e + x[2]) * math.cos(x[0]))
        x[2] += pert[j, 2]
        x[3:6] += pert[j, 3:6]
        R = np.empty((3, 3))
        _rodrigues_into(pert[j, 6], pert[j, 7], pert[j, 8], R)
        C = R @ x[6:15].reshape(3, 3)
        x[6:15] = C.ravel()
        fb = np.empty(3)
        wb = np.empty(3)
        for i in range(n):
            for c in range(3):
                fb[c] = f[i, c] + pert[j, 9 + c]
                wb[c] = w[i, c] + pert[j, 12 + c]
            _step(x, fb, wb, dt, work)
        out[j] = x


def _state_error(x, x_ref):
    """Error-state (first 9 components) of packed state x relative to x_ref."""
    r_n, r_e = earth.radii(x_ref[0])
    e = np.empty(9)
    e[0] = (x[0] - x_ref[0]) * (r_n + x_ref[2])
    e[1] = (x[1] - x_ref[1]) * (r_e + x_ref[2]) * math.cos(x_ref[0])
    e[2] = x[2] - x_ref[2]
    e[3:6] = x[3:6] - x_ref[3:6]
    d = x[6:15].reshape(3, 3) @ x_ref[6:15].reshape(3, 3).T
    e[6:9] = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return e


def linearised_ins_model(scenario, truth) -> tuple[np.ndarray, np.ndarray]:
    """Error dynamics of *our own* INS along the truth, by numerical differentiation.

    Each 1 s step of the free-inertial strapdown step of :mod:`gravfg.strapdown` (without its
    altimeter loop: the bound takes the altimeter as a measurement) is differentiated by forward
    differences about the truth for a 15-state error: position, velocity, attitude and the
    body-frame accelerometer and gyro biases (constant). Process noise per step: the IMU white
    noise integrated over the step (velocity and attitude).

    Returns
    -------
    F, Q : ndarray, shape (m, 15, 15)
    """
    ins_cfg = scenario.ins
    n = len(LIN_STATES)
    spe = truth.steps_per_epoch
    m = truth.t.size - 1
    pert = np.zeros((n + 1, n))
    for j in range(n):
        pert[j + 1, j] = _STEP[j]
    F = np.zeros((m, n, n))
    F[:, 9:, 9:] = np.eye(6)
    out = np.empty((n + 1, 15))
    states = truth.packed_states
    for k in range(m):
        sl = slice(k * spe, (k + 1) * spe)
        _perturbed_steps(states[k], truth.f_ib_b[sl], truth.omega_ib_b[sl], truth.dt, pert, out)
        ref = out[0]
        for j in range(n):
            F[k, :9, j] = (_state_error(out[j + 1], ref)) / _STEP[j]
    dt = float(truth.t[1] - truth.t[0])
    q = np.zeros(n)
    q[3:6] = ins_cfg.accel_noise_density**2 * dt
    q[6:9] = ins_cfg.gyro_noise_density**2 * dt
    Q = np.broadcast_to(np.diag(q), (m, n, n)).copy()
    return F, Q
