"""Linear INS error models along a trajectory, for the posterior Cramér-Rao bound.

The free-inertial 3-D psi-angle model (:func:`ins_error_model`, defined in
:mod:`gravfg.ins_errors` and re-exported here) and our own strapdown step differentiated
numerically along the truth (:func:`linearised_ins_model`): two derivations of the same error
dynamics, tested to agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg import earth
from gravfg.earth.rotations import _rodrigues_into
from gravfg.ins_errors import STATES, _psi_matrices, ins_error_model  # noqa: F401 (re-exported)
from gravfg.strapdown import _step
from gravfg.units import EOTVOS, MGAL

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


#: Error states the realistic world adds to the bound, in this order, each only when declared:
#: the altimeter's per-flight bias and Gauss-Markov error (m, height up), the map's
#: Gauss-Markov ``dg_z/dz`` error (E) and the felt gravity disturbance (NED, m/s^2).
WORLD_STATES = ("alt_bias", "alt_markov", "map_E", "dgN", "dgE", "dgD")


@dataclass(frozen=True)
class WorldErrorModel:
    """The statistics of the errors a scenario's world holds and the estimators do not model.

    Derived by :func:`world_error_model` from the scenario's ``[altimeter]``, ``[map_error]``
    and ``[world]``; zero where the world is the paper's. Each nonzero entry becomes error
    states of the bound (:data:`WORLD_STATES`, :attr:`states`).

    Attributes
    ----------
    altimeter_bias_m : float
        1-sigma per-flight constant altimeter bias, m (a random-constant state).
    altimeter_markov_sigma_m, altimeter_markov_tau_s : float
        Stationary sigma, m, and time constant, s, of the altimeter's first-order Gauss-Markov
        error (a state when the sigma is > 0).
    map_error_kind : str
        ``[map_error] kind``.
    map_error_rms_E, map_error_half_value_km : float
        RMS, E, and half-value distance, km, of the world's ``dg_z/dz`` minus the map's at the
        route's mean height (0 when the map is exact).
    disturbance_rms_mps2 : tuple of float
        RMS along the route of the gravity disturbance vector the IMU feels and the estimators
        do not compensate (north, east, down), m/s^2; zeros with ``imu_gravity = "normal"``.
    disturbance_distance_km : float
        Correlation distance of the disturbance's first-order Gauss-Markov model, km.
    """

    altimeter_bias_m: float = 0.0
    altimeter_markov_sigma_m: float = 0.0
    altimeter_markov_tau_s: float = 300.0
    map_error_kind: str = "none"
    map_error_rms_E: float = 0.0
    map_error_half_value_km: float = 0.0
    disturbance_rms_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    disturbance_distance_km: float = 100.0

    @property
    def map_error_markov_distance_m(self) -> float:
        """Distance constant ``D = d_half / ln 2`` of the map error's Gauss-Markov model, m."""
        from gravfg.maps.accuracy import markov_distance_m

        return markov_distance_m(self.map_error_half_value_km)

    @property
    def states(self) -> tuple[str, ...]:
        """The error states this world adds (a subsequence of :data:`WORLD_STATES`)."""
        on = (
            self.altimeter_bias_m > 0,
            self.altimeter_markov_sigma_m > 0,
            self.map_error_rms_E > 0 and self.map_error_half_value_km > 0,
            *(s > 0 for s in self.disturbance_rms_mps2),
        )
        return tuple(name for name, keep in zip(WORLD_STATES, on, strict=True) if keep)

    def prior_sigmas(self) -> np.ndarray:
        """Prior (stationary) 1-sigma of each of :attr:`states`, in the states' units."""
        sig = dict(
            zip(
                WORLD_STATES,
                (self.altimeter_bias_m, self.altimeter_markov_sigma_m, self.map_error_rms_E,
                 *self.disturbance_rms_mps2),
                strict=True,
            )
        )  # fmt: skip
        return np.array([sig[s] for s in self.states], float)

    def as_dict(self) -> dict:
        """JSON-ready summary (units in the keys; the disturbance in mGal)."""
        return {
            "states": list(self.states),
            "altimeter_bias_m": self.altimeter_bias_m,
            "altimeter_markov_sigma_m": self.altimeter_markov_sigma_m,
            "altimeter_markov_tau_s": self.altimeter_markov_tau_s,
            "map_error_kind": self.map_error_kind,
            "map_error_rms_E": self.map_error_rms_E,
            "map_error_half_value_km": self.map_error_half_value_km,
            "map_error_markov_distance_km": self.map_error_markov_distance_m / 1e3,
            "disturbance_rms_mGal": [s / MGAL for s in self.disturbance_rms_mps2],
            "disturbance_distance_km": self.disturbance_distance_km,
        }


def _band_statistics(height_m: float, scale: float, lo: int, hi: int) -> tuple[float, float]:
    """RMS, E, and half-value distance, km, of the ``T_zz`` signal in degrees ``lo+1 .. hi``.

    The omission above ``lo`` minus the omission above ``hi`` (Tscherning-Rapp, scaled by
    ``scale``, no commission): what a grid cut at ``hi`` holds that one cut at ``lo`` lacks.
    """
    from gravfg.maps.accuracy import gradient_error_covariance, half_value_distance

    def cov(d: float) -> float:
        kw = {"commission_rms_mGal": 0.0, "omission_scale": scale}
        return float(
            gradient_error_covariance(d, height_m, top_degree=lo, **kw)
            - gradient_error_covariance(d, height_m, top_degree=hi, **kw)
        )

    return math.sqrt(max(cov(0.0), 0.0)) / EOTVOS, half_value_distance(cov) / 1e3


def _map_error_statistics(scenario, truth, database) -> tuple[float, float]:
    """(RMS E, half-value km) of the world's ``dg_z/dz`` minus the map's (see the caller)."""
    from gravfg.maps import accuracy

    me = scenario.map_error
    h = float(np.mean(truth.lla[:, 2]))
    if me.kind == "egm2008_error":
        return accuracy.gradient_error_statistics(
            h,
            commission_rms_mGal=me.commission_rms_mGal,
            omission_scale=accuracy.route_omission_scale(database, truth.lla),
            top_degree=accuracy.EGM2008_MAX_DEGREE,
        )
    if me.kind == "random_field":
        # exp(-r^2 / (2 L^2)) falls to 1/2 at L sqrt(2 ln 2)
        return me.amplitude_E, me.correlation_km * math.sqrt(2.0 * math.log(2.0))
    if me.kind == "truth_database":
        from gravfg.sim.maperror import world_database

        top = accuracy.map_top_degree(database)
        scale = accuracy.route_omission_scale(database, truth.lla, accuracy.regional_band(top))
        top_world = accuracy.map_top_degree(world_database(scenario, database))
        if top_world > top:  # the world holds degrees top+1 .. top_world the map lacks
            return _band_statistics(h, scale, top, top_world)
        return accuracy.gradient_error_statistics(
            h, commission_rms_mGal=0.0, omission_scale=scale, top_degree=top
        )
    return 0.0, 0.0


def world_error_model(
    scenario, truth, database, disturbance_distance_km: float = 100.0
) -> WorldErrorModel:
    """The statistics of the scenario's declared world, for the bound and the summary.

    Parameters
    ----------
    scenario : Scenario
        ``[altimeter] bias_m, markov_sigma_m, markov_tau_s``; ``[map_error] kind`` (with
        ``commission_rms_mGal``, ``amplitude_E``, ``correlation_km``, ``truth_database``);
        ``[world] imu_gravity``.
    truth : Truth or LogTruth
        The route (positions ``lla``): the map error's regional scale and height, and where the
        disturbance vector is sampled.
    database : GravityDatabase
        The navigation map.
    disturbance_distance_km : float
        Correlation distance of the felt disturbance's Gauss-Markov model, km (the disturbance
        vector along Liverpool-Toulouse decorrelates over 60-150 km).

    Returns
    -------
    WorldErrorModel
        The map error: ``egm2008_error`` EGM2008's own commission (``[map_error]
        commission_rms_mGal``) and omission above degree 2190 at the nav map's regional scale
        (:func:`gravfg.maps.accuracy.route_omission_scale`), as the world realises it;
        ``random_field`` its RMS and Gaussian correlation; ``truth_database`` the degrees the
        world's grid holds above the map's top degree ``N`` (:func:`map_top_degree`), at the
        map's regional scale in the band ``(N // 2, 0.95 N)`` (the omission above ``N`` when the
        world's grid is not of a higher degree); ``none`` zero. The disturbance: the RMS of the
        world map's vector (:func:`gravfg.sim.world.felt_disturbance`) at the truth's epochs.
    """
    alt = scenario.altimeter
    rms, half = _map_error_statistics(scenario, truth, database)
    dist = (0.0, 0.0, 0.0)
    if scenario.world.imu_gravity == "full":
        from gravfg.sim.world import felt_disturbance

        lla = truth.lla
        dg = felt_disturbance(scenario, database)(lla[:, 0], lla[:, 1], lla[:, 2])
        dist = tuple(float(x) for x in np.sqrt(np.mean(np.asarray(dg) ** 2, axis=0)))
    return WorldErrorModel(
        altimeter_bias_m=float(alt.bias_m),
        altimeter_markov_sigma_m=float(alt.markov_sigma_m),
        altimeter_markov_tau_s=float(alt.markov_tau_s),
        map_error_kind=scenario.map_error.kind,
        map_error_rms_E=float(rms),
        map_error_half_value_km=float(half),
        disturbance_rms_mps2=dist,
        disturbance_distance_km=float(disturbance_distance_km),
    )


def _gauss_markov(dt: float, tau: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of a first-order Gauss-Markov process of stationary ``sigma``.

    Transition ``exp(-dt / tau)``, process noise ``sigma^2 (1 - exp(-2 dt / tau))``.
    """
    phi = np.exp(-dt / np.asarray(tau, float))
    return phi, sigma**2 * (1.0 - phi**2)


def augment_world(
    F: np.ndarray,
    Q: np.ndarray,
    P0: np.ndarray,
    world: WorldErrorModel,
    dt: float,
    speed: np.ndarray,
    accel_to_ned: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The INS error model with the world's error states appended (:attr:`world.states`).

    Parameters
    ----------
    F, Q : ndarray, shape (m, n, n)
        INS error model per step; its columns 9..11 are the accelerometer biases.
    P0 : ndarray, shape (n, n)
    world : WorldErrorModel
    dt : float
        Step, s.
    speed : ndarray, shape (m,)
        Ground speed over each step, m/s: the map error's and the disturbance's time constants
        are their distance constants over it.
    accel_to_ned : ndarray, shape (m, 3, 3), optional
        Rotation of the bias columns' frame into NED (``C_nb`` for body-frame biases); None:
        the biases are NED (the psi model).

    Returns
    -------
    F, Q : ndarray, shape (m, n + e, n + e)
    P0 : ndarray, shape (n + e, n + e)

    Notes
    -----
    Altimeter bias: random constant. Altimeter and map error: first-order Gauss-Markov,
    discretised exactly. The disturbance: a first-order Gauss-Markov acceleration per NED axis
    added to the specific-force error, so it drives the INS through the same columns as a
    constant NED accelerometer bias over the step (``F[:, :, 9:12] C_bn``); its decay within
    the 1 s step (``dt / 2 tau``, 5e-4 at 100 km and 100 m/s) and the cross-covariance of its
    in-step noise with the velocity (order ``q dt^3``) are neglected.
    """
    states = world.states
    m, n = F.shape[0], F.shape[1]
    e = len(states)
    Fa = np.zeros((m, n + e, n + e))
    Qa = np.zeros((m, n + e, n + e))
    Fa[:, :n, :n] = F
    Qa[:, :n, :n] = Q
    P0a = np.zeros((n + e, n + e))
    P0a[:n, :n] = P0
    P0a[n:, n:] = np.diag(world.prior_sigmas() ** 2)
    v = np.maximum(np.asarray(speed, float), 1e-9)
    sig = world.prior_sigmas()
    for j, (name, s) in enumerate(zip(states, sig, strict=True)):
        i = n + j
        if name == "alt_bias":
            phi, q = np.ones(m), np.zeros(m)
        elif name == "alt_markov":
            phi, q = _gauss_markov(dt, np.full(m, world.altimeter_markov_tau_s), s)
        elif name == "map_E":
            phi, q = _gauss_markov(dt, world.map_error_markov_distance_m / v, s)
        else:
            phi, q = _gauss_markov(dt, world.disturbance_distance_km * 1e3 / v, s)
            axis = "NED".index(name[-1])
            # position, velocity and attitude respond as to a bias; the biases do not
            cols = F[:, :9, 9:12]
            if accel_to_ned is not None:  # NED acceleration a -> body bias C_bn a
                cols = cols @ np.swapaxes(accel_to_ned, 1, 2)
            Fa[:, :9, i] = cols[:, :, axis]
        Fa[:, i, i] = phi
        Qa[:, i, i] = q
    return Fa, Qa, P0a
