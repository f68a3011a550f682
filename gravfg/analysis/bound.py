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

import dataclasses

import numpy as np

from gravfg import earth
from gravfg.analysis.error_models import (
    STATES,
    WorldErrorModel,
    augment_world,
    ins_error_model,
    linearised_ins_model,
    world_error_model,
)
from gravfg.analysis.information import position_information
from gravfg.ins_errors import level_rotation
from gravfg.instrument import phase_scale
from gravfg.sim.sensors import altimeter_times, shot_epochs
from gravfg.units import EOTVOS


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


def _fixed_lag_block(
    Pf: np.ndarray, Pp: np.ndarray, C: np.ndarray, lag: int, rows: int = 2
) -> np.ndarray:
    """The leading ``rows x rows`` block of :func:`_fixed_lag`, at ``2 rows n^2`` a step.

    Unrolling the RTS recursion, ``P(k | k + L) = Pf_k + sum_j A_kj (Pf_{j+1} - Pp_j) A_kj^T``
    over ``j = k .. min(k + L, m) - 1`` with ``A_kj = C_k C_{k+1} ... C_j``: only the first
    ``rows`` rows of ``A_kj`` are carried (``2 n^3`` a step for the full matrix). Equal to the
    full recursion's block up to round-off (tested).
    """
    m = Pf.shape[0] - 1
    out = Pf[:, :rows, :rows].copy()
    D = Pf[1:] - Pp  # D[j] = Pf_{j+1} - Pp_j
    R = C[:, :rows, :].copy()  # R[k] = A_kk[:rows] = C_k[:rows]
    for i in range(min(lag, m)):
        Ri = R[: m - i]
        out[: m - i] += Ri @ D[i:m] @ np.swapaxes(Ri, 1, 2)
        if i + 1 < min(lag, m):  # A_{k, k+i+1} = A_{k, k+i} C_{k+i+1}, for k < m - i - 1
            R[: m - i - 1] = R[: m - i - 1] @ C[i + 1 : m]
    return 0.5 * (out + np.swapaxes(out, 1, 2))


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


def _axis_at_truth(scenario, truth, at: np.ndarray, database):
    """A moving axis at the true shots: the field on it and the variance an estimator carries.

    The strapdown axis from the true attitude and body rates, with the variance of the rotation
    term the gyros' Table 1 errors give (the estimators' :class:`gravfg.platform.ShotAxes`);
    the gimballed one as the estimators expect it (the tilt's mean and variance, the latter
    as white noise without the estimators' correlation inflation: a lower bound). The bound
    takes the axis's attitude as known (the attitude error's effect on the axis, 0.4 E per
    1e-4 rad at a 28 deg bank, is left out: it makes the bound a little lower).
    """
    from gravfg import platform

    g = scenario.gradiometer
    lla = truth.lla[at]
    if g.mount == "strapdown":
        w = getattr(truth, "omega_ib_b", None)
        if w is None:
            raise ValueError(
                "route_bound: a strapdown gradiometer's bound needs the truth's body rates "
                "(omega_ib_b), which this truth does not hold"
            )
        am = platform.strapdown_moments(w, truth.dt, truth.t[at], g.pulse_separation_s,
                                        scenario.ins)  # fmt: skip
        C_eb = earth.C_en(lla[:, 0], lla[:, 1]) @ truth.C_nb[at]
        return platform.axis_field(database, lla[:, 0], lla[:, 1], lla[:, 2], am, C_eb)
    am = platform.gimballed_model_moments(at.size, np.radians(g.tilt_deg), g.tilt_tau_s,
                                          1.0 / g.rate_hz)  # fmt: skip
    # the tilt's own variance, not the estimators' equivalent-white inflation of it: white
    # noise of the same variance averages down faster than the correlated tilt, so the bound
    # stays a lower bound (the inflated one is 1.6 x higher at 5 deg, above the smoother)
    am = dataclasses.replace(am, tilt_white=1.0)
    v_e = np.einsum("mij,mj->mi", earth.C_en(lla[:, 0], lla[:, 1]), truth.v_n[at])
    return platform.axis_field(database, lla[:, 0], lla[:, 1], lla[:, 2], am, v_e=v_e)


def route_bound(
    scenario,
    truth,
    database,
    valid: np.ndarray | None = None,
    model: str = "psi",
    lag_s: float | None = None,
    world: bool | WorldErrorModel = True,
    disturbance_distance_km: float = 100.0,
) -> dict:
    """Filtering and smoothing bounds of the horizontal position along a flight.

    Parameters
    ----------
    scenario : Scenario
    truth : Truth or LogTruth
        True 1 Hz epochs ``t``, positions ``lla`` (the map gradient is taken there) and
        velocity ``v_n`` (the error model's coefficients); a log's truth serves as well.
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
    world : bool or WorldErrorModel
        True (default): the errors of the scenario's declared world become error states
        (:func:`gravfg.analysis.error_models.world_error_model`: the altimeter's bias and
        Gauss-Markov error, the map's Gauss-Markov error, the felt gravity disturbance as a
        Gauss-Markov acceleration per axis), so that the bound is the bound of *that* world;
        the paper's world declares none and gives the ideal bound bit for bit. False: the ideal
        world's bound (exact map, white altimeter, normal gravity) whatever the scenario
        declares. A :class:`WorldErrorModel` is used as given.
    disturbance_distance_km : float
        Correlation distance of the felt disturbance's Gauss-Markov model, km (with ``world``
        True).

    Returns
    -------
    dict
        ``t`` (m+1,), ``filter_sigma_m`` and ``smoother_sigma_m`` (m+1,): the square root of the
        trace of the horizontal-position bound; ``filter_rms_m`` and ``smoother_rms_m``:
        route-averaged RMS (the ``bound_m`` of summary.json); with ``lag_s`` also
        ``fixed_lag_sigma_m``, ``fixed_lag_rms_m`` and ``lag_s`` (the lag used, s); ``world``:
        the :class:`WorldErrorModel` used (None for the ideal bound).

    Each altimeter reading measures ``height + bias + Gauss-Markov`` (``H = [-1 on dD, 1, 1]``:
    ``dD`` is down), each shot ``k (dg_z/dz(p) + m)`` with ``m`` the map error in E, so its
    information is ``i(dphi) k^2 h h^T`` over (north, east, m) with ``h = [grad_N, grad_E,
    1 E]``.
    """
    if model not in ("psi", "linearised"):
        raise ValueError(f"route_bound: model = {model!r}: expected 'psi' or 'linearised'")
    m = truth.lla.shape[0] - 1  # bound steps: the truth's epochs (1 s)
    dt = float(truth.t[1] - truth.t[0])
    at = shot_epochs(scenario, m + 1)  # the epochs the simulator takes shots at
    valid = _check_valid(valid, at, m * dt, scenario.gradiometer.rate_hz)
    if world is True:
        world = world_error_model(scenario, truth, database, disturbance_distance_km)
    elif world is False:
        world = None
    extra = world.states if world is not None else ()
    n0 = len(STATES)
    idx = {name: n0 + j for j, name in enumerate(extra)}
    infos = _shot_information(scenario, truth, database, valid, at, n0 + len(extra), idx)
    _add_altimeter_information(infos, scenario, idx, dt)
    P0 = _initial_covariance(scenario, truth.lla, model)
    F, Q = _ins_dynamics(scenario, truth, model, dt)
    if extra:
        F, Q, P0 = _with_world_states(F, Q, P0, world, scenario, truth, model, dt)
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
        "world": world,
    }
    if lag_s is not None:
        lag = _check_lag(int(round(float(lag_s) / dt)))
        # the horizontal block alone when the world adds states (2 n^2 a step, not 2 n^3); the
        # ideal world keeps the full recursion, so that its bound is bit for bit the ideal one
        Pl = _fixed_lag_block(Pf, *gains, lag) if extra else _fixed_lag(Pf, *gains, lag)
        sl = np.sqrt(Pl[:, 0, 0] + Pl[:, 1, 1])
        out.update(fixed_lag_sigma_m=sl, fixed_lag_rms_m=float(np.sqrt(np.mean(sl**2))),
                   lag_s=lag * dt)  # fmt: skip
    return out


def _check_valid(
    valid: np.ndarray | None, at: np.ndarray, duration_s: float, rate_hz: float
) -> np.ndarray | None:
    """``valid`` as booleans, one per shot of the route, or None (every shot, expected)."""
    if valid is None:
        return None
    valid = np.asarray(valid, bool)
    if valid.shape != at.shape:
        raise ValueError(
            f"route_bound: valid has shape {valid.shape}: expected ({at.size},), one entry "
            f"per shot of the {duration_s:.0f} s route at {rate_hz:g} Hz"
        )
    return valid


def _shot_information(
    scenario, truth, database, valid: np.ndarray | None, at: np.ndarray, n: int, idx: dict
) -> np.ndarray:
    """The shots' information, (m, n, n): ``infos[k]`` holds the shots at epoch ``k + 1``.

    Over (north, east) and, when the world declares a map error, its state ``map_E``; a moving
    axis (a mount other than ideal) sees the field along itself and adds its own errors as
    noise.
    """
    g = scenario.gradiometer
    lla = truth.lla
    m = lla.shape[0] - 1
    v = database.evaluate(lla[at, 0], lla[at, 1], lla[at, 2], gradient=True)
    grad = np.stack([v.d_north, v.d_east], axis=-1)
    w_map = np.ones(at.size)
    extra_var = None
    dphi = phase_scale(g) * v.dgz_dz
    if g.mount != "ideal":  # a moving axis: the field on it, and its own errors as noise
        ax = _axis_at_truth(scenario, truth, at, database)
        grad = np.stack([ax.d_north, ax.d_east], axis=-1)
        w_map, extra_var, dphi = ax.wdd, ax.variance, phase_scale(g) * ax.g_eff
    if "map_E" in idx:  # d(dg_z/dz)/d(north, east, map error in E)
        grad = np.column_stack([grad, w_map * EOTVOS])
    cols = [0, 1] + ([idx["map_E"]] if "map_E" in idx else [])
    infos = np.zeros((m, n, n))  # infos[k]: the measurements at epoch k + 1
    shot = position_information(grad, dphi, g, valid, extra_var)
    if valid is None:
        shot = shot * (1.0 - g.failure_probability)
    infos[np.ix_(at - 1, cols, cols)] = shot
    return infos


def _add_altimeter_information(infos: np.ndarray, scenario, idx: dict, dt: float) -> None:
    """Add the altimeter's readings to ``infos`` (in place): each measures the height.

    With the world's altimeter bias and Gauss-Markov error among the states, each reading
    measures ``-dD + b + a`` (``H = [-1, 1, 1]``).
    """
    m = infos.shape[0]
    # each reading's 1/sigma^2 at the epoch ending its step
    spe = int(round(scenario.ins.rate_hz))  # IMU samples per second: the readings' grid
    t_alt = altimeter_times(scenario, int(round(m * dt * spe)), 1.0 / spe)
    k_alt = np.ceil(t_alt / dt - 1e-9).astype(np.int64) - 1
    w_alt = np.bincount(k_alt, minlength=m)[:m] / max(scenario.altimeter.noise_m, 1e-3) ** 2
    infos[:, 2, 2] += w_alt
    a_cols = [idx[s] for s in ("alt_bias", "alt_markov") if s in idx]
    for i in a_cols:
        infos[:, 2, i] -= w_alt
        infos[:, i, 2] -= w_alt
        for j in a_cols:
            infos[:, i, j] += w_alt


def _initial_covariance(scenario, lla: np.ndarray, model: str) -> np.ndarray:
    """The initial state's covariance the estimators are told, over the INS error states."""
    ins = scenario.ins
    # misalignment under 1 g acts as a further horizontal bias (10 urad -> 10 ug), the
    # vertical scale factor as a vertical one: the smoother's bias prior, the same formula
    g0 = float(earth.normal_gravity(lla[0, 0], lla[0, 2]))
    sig_a, sig_g = ins.level_flight_bias_sigmas(g0)
    # the initial state's sigmas the estimators are told ([alignment]; the paper's perfect
    # alignment softened to 1 m, 0.01 m/s, 10 micro-rad), as the smoother's priors
    s0 = scenario.alignment.sigmas
    P0 = np.diag(np.r_[s0["position"] ** 2, s0["velocity"] ** 2, s0["attitude"] ** 2,
                       sig_a**2, sig_g**2])  # fmt: skip
    if model == "psi":
        # the told attitude error is a local-level one; psi is relative to the computed
        # frame, which a position error rotates by theta = J dp: psi = phi - J dp (an INS
        # whose level is right but whose position is 10 km off has psi = -1.6 mrad and no
        # acceleration error; the smoother's prior has the same coupling)
        M = np.eye(P0.shape[0])
        M[6:9, 0:3] = -level_rotation(float(lla[0, 0]), float(lla[0, 2]))
        P0 = M @ P0 @ M.T
    return P0


def _ins_dynamics(scenario, truth, model: str, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The INS error model's transition ``F`` and noise ``Q`` from epoch to epoch."""
    if model != "psi":
        return linearised_ins_model(scenario, truth)
    # coefficients along the route (latitude, velocity), one step per 1 s epoch
    ins = scenario.ins
    return ins_error_model(
        dt,
        truth.lla[:-1, 0],
        ins.accel_noise_density,
        ins.gyro_noise_density,
        v_n=truth.v_n[:-1],
    )


def _with_world_states(
    F, Q, P0, world: WorldErrorModel, scenario, truth, model: str, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The INS error model ``F``, ``Q``, ``P0`` augmented with the world's error states."""
    m = truth.lla.shape[0] - 1
    if F.ndim == 2:
        F, Q = np.broadcast_to(F, (m,) + F.shape), np.broadcast_to(Q, (m,) + Q.shape)
    if truth.v_n is not None:
        speed = np.hypot(truth.v_n[:-1, 0], truth.v_n[:-1, 1])
    else:
        speed = np.full(m, float(scenario.route.speed_mps))
    to_ned = None if model == "psi" else truth.C_nb[:-1]
    return augment_world(F, Q, P0, world, dt, speed, to_ned)
