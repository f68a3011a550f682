"""Posterior Cramér–Rao bound of the horizontal position (Tichavský, Muravchik & Nehorai 1998).

The bound answers "how well could any estimator do, given this INS, this gradiometer and this
map?". It uses

- a linear free-inertial INS error model in 3-D (the Schuler loop in each horizontal channel,
  the unstable vertical channel, Coriolis coupling between them, the Table 1 accelerometer and
  gyro biases as random constants and their white noise), discretised at the truth's 1 s
  epochs (shots and altimeter readings at their own rates);
- the altimeter as a *measurement* of the height (``1 / sigma_alt^2`` per reading), not as the
  INS's damping loop: through the Coriolis (Eötvös) term ``(2 w_ie cos(lat) + v_E / R) dv_E``
  in the vertical acceleration, a precise altimeter observes the east velocity error, which
  halves the unaided east-position error over 20 min. An estimator that uses the altimeter as
  a measurement (the smoother) has this information; a bound that held the vertical channel
  fixed did not, and was exceeded by the smoother (0.69 x) on the paper's route;
- the expected Fisher information of one gradiometer shot about the horizontal position at the
  true position: ``I = i(dphi) k^2 grad g grad g^T`` with ``k`` the phase scale and ``grad g``
  the map's horizontal gradient of dg_z/dz. ``i(dphi)`` is the shot's information about dphi
  once the unknown laser phase ``u`` (uniform) is accounted for: the Schur complement of the
  2-D Gaussian shot's information, averaged over ``u``, with the simulator's *own* noise (eqs.
  1-2 of the paper: atom-number noise multiplies each signal, so its variance is
  ``sin^2 / N``; phase noise adds ``sigma_phi^2 cos^2`` on interferometer 1). With
  ``c0 = cos u``, ``c1 = cos(u - dphi)``, ``s0 = sin u``, ``s1 = sin(u - dphi)``::

      i(dphi) = E_u[ c0^2 c1^2 / (c1^2 s0^2 / N + c0^2 s1^2 / N + sigma_phi^2 c0^2 c1^2) ]

  This is larger than the isotropic ``E_u[(dd/d dphi)^2] / sigma_S^2`` the paper's filter
  assumes (the multiplicative noise vanishes where a signal crosses zero).

Tichavský's recursion is ``J+ = D22 - D21 (J + D11)^-1 D12`` with ``D11 = F^T Q^-1 F``,
``D12 = -F^T Q^-1``, ``D22 = Q^-1 + I``. For additive Gaussian dynamics it reduces (matrix
inversion lemma) to ``J+ = (F J^-1 F^T + Q)^-1 + I``, which needs no ``Q^-1`` (the biases are
random constants, so ``Q`` is singular): :func:`pcrb_filter` uses that form and
:func:`pcrb_filter_tichavsky` the general one (they agree where both apply, tested). The
smoothing bound is the Rauch–Tung–Striebel pass over the same model. For a linear-Gaussian
model both equal the Kalman filter's and smoother's covariances (tested).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import expm

from gravfg import earth
from gravfg.gradiometer import ellipse_distance, phase_scale
from gravfg.ins import _rodrigues_into, _step
from gravfg.sensors import altimeter_times, shot_epochs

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


def shot_information(dphi: float, atom_number: float, phase_noise: float, n_phase=4096) -> float:
    """Expected Fisher information of one shot about dphi, rad^-2 (see the module docstring).

    Parameters
    ----------
    dphi : float
        Phase difference, rad.
    atom_number : float
        Mean atom number N (shot-noise variance 1/N on the normalised signals).
    phase_noise : float
        sigma_phi, rad.
    n_phase : int
        Quadrature points over the laser phase.
    """
    u = (np.arange(n_phase) + 0.5) * (2 * math.pi / n_phase)
    c0, c1 = np.cos(u), np.cos(u - dphi)
    s0, s1 = np.sin(u), np.sin(u - dphi)
    num = c0**2 * c1**2
    den = (c1**2 * s0**2 + c0**2 * s1**2) / atom_number + phase_noise**2 * c0**2 * c1**2
    return float(np.mean(np.where(num > 0, num / np.maximum(den, 1e-300), 0.0)))


def isotropic_shot_information(dphi: float, sigma: float, n_phase: int = 720) -> float:
    """E_u[(dd/d dphi)^2] / sigma^2: the information the paper's isotropic likelihood assumes."""
    u = (np.arange(n_phase) + 0.5) * (2 * math.pi / n_phase)
    der = ellipse_distance(np.sin(u), np.sin(u - dphi), dphi).d_signed_d_dphi
    return float(np.mean(der**2)) / sigma**2


def position_information(
    grad_ne: np.ndarray, dphi: np.ndarray, cfg, valid: np.ndarray | None = None
) -> np.ndarray:
    """Per-shot Fisher information about the horizontal position.

    Parameters
    ----------
    grad_ne : ndarray, shape (m, 2)
        Map gradient of dg_z/dz at the true positions, s^-2 per metre (north, east).
    dphi : ndarray, shape (m,)
        True phase differences, rad.
    cfg : gravfg.scenario.Gradiometer
    valid : ndarray of bool, shape (m,), optional
        Shots that were taken (failed shots carry no information).

    Returns
    -------
    ndarray, shape (m, 2, 2)
        m^-2.
    """
    k = phase_scale(cfg)
    # E_u depends on dphi only through the ellipse's shape; dphi varies by < 1e-4 rad along a
    # route, so evaluate it on a grid and interpolate.
    grid = np.linspace(float(np.min(dphi)) - 1e-6, float(np.max(dphi)) + 1e-6, 5)
    info = [shot_information(d, cfg.atom_number, cfg.phase_noise_rad) for d in grid]
    scale = np.interp(dphi, grid, info) * k**2
    if valid is not None:
        scale = np.where(valid, scale, 0.0)
    return scale[:, None, None] * np.einsum("mi,mj->mij", grad_ne, grad_ne)


def pcrb_filter(F: np.ndarray, Q: np.ndarray, P0: np.ndarray, infos: np.ndarray) -> np.ndarray:
    """Filtering PCRB for additive Gaussian dynamics: ``J+ = (F J^-1 F^T + Q)^-1 + I``.

    Parameters and returns as :func:`pcrb_filter_tichavsky`; ``Q`` may be singular, and ``F``
    and ``Q`` may vary per step (shape (m, n, n): step k maps state k to k+1).
    """
    out = np.empty((infos.shape[0] + 1,) + P0.shape)
    out[0] = P = P0
    n = P0.shape[0]
    eye = np.eye(n)
    for k, info in enumerate(infos):
        Fk = F[k] if F.ndim == 3 else F
        Pp = Fk @ P @ Fk.T + (Q[k] if Q.ndim == 3 else Q)
        # P+ = (Pp^-1 + I)^-1 = Pp (I + I_k Pp)^-1, stable when Pp is singular
        P = np.linalg.solve((eye + info @ Pp).T, Pp.T).T
        P = 0.5 * (P + P.T)
        out[k + 1] = P
    return out


def pcrb_filter_tichavsky(
    F: np.ndarray, Q: np.ndarray, P0: np.ndarray, infos: np.ndarray
) -> np.ndarray:
    """Filtering PCRB by Tichavský's general recursion (needs an invertible ``Q``).

    Parameters
    ----------
    F, Q : ndarray, shape (n, n)
        Transition and process-noise covariance (constant).
    P0 : ndarray, shape (n, n)
        Prior covariance at step 0 (before any measurement).
    infos : ndarray, shape (m, n, n)
        Measurement information at steps 1..m (after each transition).

    Returns
    -------
    ndarray, shape (m + 1, n, n)
        Bound on the covariance at steps 0..m.
    """
    Qi = np.linalg.inv(Q)
    D11 = F.T @ Qi @ F
    D12 = -F.T @ Qi
    D21 = D12.T
    J = np.linalg.inv(P0)
    out = np.empty((infos.shape[0] + 1,) + P0.shape)
    out[0] = P0
    for k, info in enumerate(infos):
        J = Qi + info - D21 @ np.linalg.solve(J + D11, D12)
        J = 0.5 * (J + J.T)
        out[k + 1] = np.linalg.inv(J)
    return out


def _rts_gains(F: np.ndarray, Q: np.ndarray, Pf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted covariances and RTS gains of every step at once.

    ``Pp[j] = P(j+1 | j)`` and ``C[j] = Pf_j F_j^T Pp[j]^-1``, shapes (m, n, n).
    """
    m = Pf.shape[0] - 1
    Fk = F if F.ndim == 3 else np.broadcast_to(F, (m,) + F.shape)
    Qk = Q if Q.ndim == 3 else np.broadcast_to(Q, (m,) + Q.shape)
    Pp = Fk @ Pf[:-1] @ np.swapaxes(Fk, 1, 2) + Qk
    C = np.swapaxes(np.linalg.solve(Pp, Fk @ Pf[:-1]), 1, 2)
    return Pp, C


def _smoothed(Pf: np.ndarray, Pp: np.ndarray, C: np.ndarray) -> np.ndarray:
    """RTS backward pass from the filtered covariances and :func:`_rts_gains`."""
    out = Pf.copy()
    for k in range(Pf.shape[0] - 2, -1, -1):
        out[k] = Pf[k] + C[k] @ (out[k + 1] - Pp[k]) @ C[k].T
        out[k] = 0.5 * (out[k] + out[k].T)
    return out


def _fixed_lag(Pf: np.ndarray, Pp: np.ndarray, C: np.ndarray, lag: int) -> np.ndarray:
    """``lag`` RTS steps back from each ``P(k + lag | k + lag)``, vectorised over ``k``.

    At step ``i`` the states ``k < m - i`` take the gain of step ``k + i`` (contiguous slices).
    """
    m = Pf.shape[0] - 1
    S = Pf[np.minimum(np.arange(m + 1) + lag, m)].copy()
    for i in range(min(lag, m) - 1, -1, -1):
        Ci = C[i:m]
        S[: m - i] = Pf[i:m] + Ci @ (S[: m - i] - Pp[i:m]) @ np.swapaxes(Ci, 1, 2)
    return 0.5 * (S + np.swapaxes(S, 1, 2))


def _check_lag(lag) -> int:
    if int(lag) != lag or lag < 0:
        raise ValueError(f"pcrb_fixed_lag: lag = {lag!r}: expected a whole number of steps >= 0")
    return int(lag)


def pcrb_smoother(F: np.ndarray, Q: np.ndarray, P0: np.ndarray, infos: np.ndarray) -> np.ndarray:
    """Smoothing PCRB: the RTS backward pass over the filtering bound (same arguments)."""
    Pf = pcrb_filter(F, Q, P0, infos)
    return _smoothed(Pf, *_rts_gains(F, Q, Pf))


def pcrb_fixed_lag(
    F: np.ndarray, Q: np.ndarray, P0: np.ndarray, infos: np.ndarray, lag: int
) -> np.ndarray:
    """Fixed-lag smoothing PCRB: state k given the data up to step ``k + lag``.

    The last ``lag`` states are given all the data; arguments as :func:`pcrb_smoother`.

    One RTS pass of ``lag`` steps back from each filtered ``P(k + lag | k + lag)``, vectorised
    over ``k``; ``lag = 0`` is the filtering bound, ``lag >= m`` the smoothing bound.
    """
    lag = _check_lag(lag)
    Pf = pcrb_filter(F, Q, P0, infos)
    return _fixed_lag(Pf, *_rts_gains(F, Q, Pf), lag)


def route_bound(
    scenario,
    truth,
    database,
    valid: np.ndarray | None = None,
    model: str = "psi",
    lag_s: float | None = None,
) -> dict:
    """Filtering and smoothing bounds of the horizontal position along a flight.

    Parameters
    ----------
    scenario : Scenario
    truth : Truth
        True 1 Hz positions (the map gradient is taken there).
    database : GravityDatabase
        The navigation map.
    model : str
        INS error model: ``"psi"`` (the textbook 3-D psi-angle model, coefficients along the
        route, 1.5 s per flight) or ``"linearised"`` (our own free-inertial strapdown step
        differentiated along the truth, 7.4 s per flight); on the paper's route they agree to
        0.6 %. Either way the altimeter is a measurement of the height.
    valid : ndarray of bool, shape (number of shots,), optional
        Shots taken (pass ``~shots.failed`` for one flight's failures). Default: every shot,
        each with its information scaled by ``1 - failure_probability`` (the expected
        information under random failures). Shots fall on every ``1 / rate_hz``-th epoch and
        altimeter readings at their own rate, as the simulator takes them.
    lag_s : float, optional
        Also the fixed-lag smoothing bound for this lag (the online smoother's
        ``smoother.lag_s``), rounded to whole epochs.

    Returns
    -------
    dict
        ``t`` (m+1,), ``filter_sigma_m`` and ``smoother_sigma_m`` (m+1,): the square root of the
        trace of the horizontal-position bound; ``filter_rms_m`` and ``smoother_rms_m``:
        route-averaged RMS (the ``bound_m`` of summary.json); with ``lag_s`` also
        ``fixed_lag_sigma_m``, ``fixed_lag_rms_m`` and ``lag_s`` (the lag used, s).
    """
    ins = scenario.ins
    g = scenario.gradiometer
    alt = scenario.altimeter
    if model not in ("psi", "linearised"):
        raise ValueError(f"route_bound: model = {model!r}: expected 'psi' or 'linearised'")
    lla = truth.lla
    m = lla.shape[0] - 1  # bound steps: the truth's epochs (1 s)
    dt = float(truth.t[1] - truth.t[0])
    at = shot_epochs(scenario, m + 1)  # the epochs the simulator takes shots at
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != at.shape:
            raise ValueError(
                f"route_bound: valid has shape {valid.shape}: expected ({at.size},), one entry "
                f"per shot of the {m * dt:.0f} s route at {g.rate_hz:g} Hz"
            )
    v = database.evaluate(lla[at, 0], lla[at, 1], lla[at, 2], gradient=True)
    grad = np.stack([v.d_north, v.d_east], axis=-1)
    dphi = phase_scale(g) * v.dgz_dz
    n = len(STATES)
    infos = np.zeros((m, n, n))  # infos[k]: the measurements at epoch k + 1
    shot = position_information(grad, dphi, g, valid)
    if valid is None:
        shot = shot * (1.0 - g.failure_probability)
    infos[at - 1, :2, :2] = shot
    # the altimeter measures the height: each reading's 1/sigma^2 at the epoch ending its step
    t_alt = altimeter_times(scenario, truth.f_ib_b.shape[0], truth.dt)
    k_alt = np.ceil(t_alt / dt - 1e-9).astype(np.int64) - 1
    infos[:, 2, 2] += np.bincount(k_alt, minlength=m)[:m] / max(alt.noise_m, 1e-3) ** 2
    # misalignment under 1 g acts as a further horizontal bias (10 urad -> 10 ug), the
    # vertical scale factor as a vertical one (the smoother folds them in the same way)
    g0 = float(earth.normal_gravity(lla[0, 0], lla[0, 2]))
    ba_h2 = ins.accel_bias**2 + (ins.accel_nonorthogonality_urad * 1e-6 * g0) ** 2
    ba_v2 = ins.accel_bias**2 + (ins.accel_scale_ppm * 1e-6 * g0) ** 2
    # the paper's perfect alignment, softened to 1 m, 1 cm/s and 10 urad
    P0 = np.diag([1.0] * 3 + [1e-4] * 3 + [1e-10] * 3 + [ba_h2, ba_h2, ba_v2]
                 + [ins.gyro_bias**2] * 3)  # fmt: skip
    if model == "psi":
        # coefficients along the route (latitude, velocity), one step per 1 s epoch
        F, Q = ins_error_model(
            dt,
            lla[:-1, 0],
            ins.accel_noise_density,
            ins.gyro_noise_density,
            v_n=truth.v_n[:-1],
        )
    else:
        F, Q = linearised_ins_model(scenario, truth)
    Pf = pcrb_filter(F, Q, P0, infos)
    gains = _rts_gains(F, Q, Pf)
    Ps = _smoothed(Pf, *gains)
    sf = np.sqrt(Pf[:, 0, 0] + Pf[:, 1, 1])
    ss = np.sqrt(Ps[:, 0, 0] + Ps[:, 1, 1])
    out = {
        "t": truth.t,
        "filter_sigma_m": sf,
        "smoother_sigma_m": ss,
        "filter_rms_m": float(np.sqrt(np.mean(sf**2))),
        "smoother_rms_m": float(np.sqrt(np.mean(ss**2))),
    }
    if lag_s is not None:
        lag = _check_lag(int(round(float(lag_s) / dt)))
        Pl = _fixed_lag(Pf, *gains, lag)
        sl = np.sqrt(Pl[:, 0, 0] + Pl[:, 1, 1])
        out.update(fixed_lag_sigma_m=sl, fixed_lag_rms_m=float(np.sqrt(np.mean(sl**2))),
                   lag_s=lag * dt)  # fmt: skip
    return out


def map_information_profile(truth, database) -> dict:
    """Along-route information the map offers: its horizontal gradient split along/cross track.

    Parameters
    ----------
    truth : Truth
        True 1 Hz positions and attitudes (heading gives the track direction).
    database : GravityDatabase

    Returns
    -------
    dict
        ``t`` (m,) s; ``grad_E_per_km``, ``along_E_per_km``, ``cross_E_per_km`` (m,): the norm of
        the horizontal gradient of dg_z/dz and its components along and across the track, in
        E/km (1 E/km = 1e-12 s^-2/m).
    """
    lla = truth.lla
    v = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], gradient=True, strict=False)
    yaw = np.arctan2(truth.C_nb[:, 1, 0], truth.C_nb[:, 0, 0])
    along = v.d_north * np.cos(yaw) + v.d_east * np.sin(yaw)
    cross = -v.d_north * np.sin(yaw) + v.d_east * np.cos(yaw)
    k = 1e-12
    return {
        "t": truth.t,
        "grad_E_per_km": np.hypot(along, cross) / k,
        "along_E_per_km": along / k,
        "cross_E_per_km": cross / k,
    }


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

    Each 1 s step of the free-inertial strapdown step of :mod:`gravfg.ins` (without its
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
