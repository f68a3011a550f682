"""The smoother's model of the errors its sensors and its map declare: extra graph states.

A smoother that believes an exact map and a white-noise altimeter is confidently wrong in a
world that has neither (docs/modelling.md: the realistic world). Each error the scenario
declares, and the smoother is asked to model (``[smoother]``), becomes part of one vector
state ``E(k)`` per keyframe (units chosen for conditioning):

``alt_bias`` (m)
    The altimeter's per-flight constant bias: prior ``[altimeter] bias_m``, a random constant
    (a 1 mm per sqrt(s) wander keeps the chain's between-factors invertible: 0.1 m over a
    three-hour flight).
``alt_markov`` (m)
    The altimeter's first-order Gauss-Markov error: prior ``markov_sigma_m``, transition
    ``phi = exp(-dt / tau)``, process sigma ``sigma sqrt(1 - phi^2)`` (exact discretisation).
``map`` (E)
    The map's error in ``dg_z/dz`` at the shot, as the map states it
    (:func:`gravfg.maps.accuracy.stated_error`): first-order Gauss-Markov with the
    map's RMS and the distance constant ``D`` of the same half-value distance, in time
    ``tau = D / v`` (v the initial ground speed). A Gauss-Markov process is what an
    ``exp(-d / D)`` covariance along a straight track is; the stated covariance is closer to
    Gaussian (``J_0`` sums), so the state is rougher than the world.
``map``, ``map_rate`` (E, E/s; ``map_error = "markov2"``)
    The same error as a critically damped second-order Gauss-Markov process of the same RMS
    and half-value time (:func:`second_order_markov`): smooth at the origin like the stated
    covariance.

Measurements see them linearly: the altimeter reads ``h + alt_bias + alt_markov``; a shot's
phase difference is ``k_phase (dgz_dz_map(p) + map)``. The states' prior and between-factors
are linear Gaussian (``PriorFactorVector``, and ``LinearContainerFactor`` around zero: exact
for a vector space, and no Python callback in the online solver).

``map_error = "white"`` is the simpler alternative the issue asks to measure against: no
state, each shot's variance increased by ``N_c (c sigma_map)^2`` with ``c = d_signed/d_dphi
k_phase`` at the PF's position and ``N_c = (1 + phi) / (1 - phi)`` (about ``2 tau / dt``,
:meth:`gravfg.maps.accuracy.GradientErrorModel.white_inflation`, the PF's factor too), so
that the shots over which the error is correlated carry the information of one independent
map sample, not of each. It is what the realistic scenario uses (measured against the states
in docs/modelling.md).

``gravity_disturbance = "process_noise"``: the gravity disturbance the accelerometers feel and
normal gravity does not model, as an accelerometer-bias random walk of PSD ``2 sigma^2 /
tau`` per axis (the driving noise of a Gauss-Markov process of RMS ``sigma`` and time constant
``tau = disturbance_distance_km / v``), ``sigma`` the map's own disturbance vector's RMS along
the PF's route (horizontal components pooled for the body x and y axes, down for z). It is a
statistic of the map, not the world's realisation.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from gravfg.config import Scenario
from gravfg.maps.accuracy import GradientErrorModel, disturbance_walk, stated_error
from gravfg.units import EOTVOS

#: Wander of the random-constant altimeter bias, m per sqrt(s) (keeps the chain invertible).
BIAS_WANDER_M_RTS = 1.0e-3


@dataclass(frozen=True)
class ErrorStates:
    """The error states of one flight's graph.

    Attributes
    ----------
    names : tuple of str
        Components of ``E(k)``, a subset of ``("alt_bias", "alt_markov", "map", "map_rate")``
        in that order.
    sigma0 : ndarray, shape (d,)
        Prior standard deviations (m, m, E, E/s).
    transition : ndarray, shape (d, d)
        ``E(k+1) = transition @ E(k) + w`` over one keyframe interval.
    process_cov : ndarray, shape (d, d)
        Covariance of ``w`` (block-diagonal: one block per error).
    alt_row : ndarray, shape (d,)
        Altimeter error ``alt_row @ e``, m.
    map_row : ndarray, shape (d,)
        Map offset ``map_row @ e``, s^-2.
    map_model : GradientErrorModel or None
        The map's stated error (when modelled, white or markov).
    map_tau_s : float
        Its first-order Gauss-Markov time constant along the track, ``D / v``, s (nan when
        not modelled).
    """

    names: tuple
    sigma0: np.ndarray
    transition: np.ndarray
    process_cov: np.ndarray
    alt_row: np.ndarray
    map_row: np.ndarray
    map_model: GradientErrorModel | None = None
    map_tau_s: float = math.nan

    @property
    def phi(self) -> np.ndarray:
        """Diagonal of the transition (the first-order chains' ``exp(-dt / tau)``)."""
        return np.diag(self.transition).copy()

    @property
    def q(self) -> np.ndarray:
        """Process standard deviation of each component over one interval."""
        return np.sqrt(np.diag(self.process_cov))

    @property
    def dim(self) -> int:
        """Dimension of ``E(k)`` (0: no error states, the paper's graph)."""
        return len(self.names)

    def prior_factor(self, key: int) -> gtsam.NonlinearFactor:
        """Prior of ``E(0)``: zero mean, ``sigma0``."""
        return gtsam.PriorFactorVector(
            key, np.zeros(self.dim), gtsam.noiseModel.Diagonal.Sigmas(self.sigma0)
        )

    @functools.cached_property
    def _whitened_transition(self) -> tuple[np.ndarray, np.ndarray]:
        """``(-W transition, W)`` with ``W Q W^T = I``: the between-factor's blocks, once."""
        W = np.linalg.inv(np.linalg.cholesky(self.process_cov))
        return -W @ self.transition, W

    def between_factor(self, key0: int, key1: int) -> gtsam.NonlinearFactor:
        """``E(k+1) = transition E(k) + w``, ``w ~ N(0, process_cov)``: linear, exact around 0."""
        d = self.dim
        A0, A1 = self._whitened_transition
        jf = gtsam.JacobianFactor(key0, A0, key1, A1, np.zeros(d), gtsam.noiseModel.Unit.Create(d))
        at = gtsam.Values()
        at.insert(key0, np.zeros(d))
        at.insert(key1, np.zeros(d))
        return gtsam.LinearContainerFactor(jf, at)


def _speed(x0: np.ndarray) -> float:
    v = float(np.linalg.norm(np.asarray(x0, float)[3:5]))
    return max(v, 1.0)


def build_error_states(
    scenario: Scenario, x0: np.ndarray, database, route_lla: np.ndarray, kf: float
) -> ErrorStates:
    """The error states ``scenario`` asks the smoother to model.

    Parameters
    ----------
    scenario : Scenario
    x0 : ndarray
        The packed initial state (its ground speed sets the map error's time constant).
    database : GravityDatabase
        The navigation map.
    route_lla : ndarray, (m, 3)
        The estimator's estimate of its route (the PF's), for the map's regional statistics.
    kf : float
        Keyframe interval, s.
    """
    sm, alt = scenario.smoother, scenario.altimeter
    names, s0, blocks = [], [], []  # blocks: (transition, process covariance) per error

    def first_order(name: str, sigma: float, p: float, q2: float) -> None:
        names.append(name)
        s0.append(sigma)
        blocks.append((np.array([[p]]), np.array([[q2]])))

    if sm.altimeter_error == "states":
        if alt.bias_m > 0:
            first_order("alt_bias", alt.bias_m, 1.0, BIAS_WANDER_M_RTS**2 * kf)
        if alt.markov_sigma_m > 0:
            p = math.exp(-kf / alt.markov_tau_s)
            first_order("alt_markov", alt.markov_sigma_m, p, alt.markov_sigma_m**2 * (1 - p * p))
    model, tau = None, math.nan
    if sm.map_error != "ignore":
        model = stated_error(scenario.map, database, route_lla)
        tau = model.markov_distance_m / _speed(x0)
        if sm.map_error == "markov" and model.rms_E > 0:
            p = math.exp(-kf / tau)
            first_order("map", model.rms_E, p, model.rms_E**2 * (1 - p * p))
        elif sm.map_error == "markov2" and model.rms_E > 0:
            t_half = model.half_value_km * 1e3 / _speed(x0)
            Phi, Q, P = second_order_markov(model.rms_E, t_half, kf)
            names += ["map", "map_rate"]
            s0 += list(np.sqrt(np.diag(P)))
            blocks.append((Phi, Q))
    d = len(names)
    T, Qd = np.zeros((d, d)), np.zeros((d, d))
    i = 0
    for Phi, Q in blocks:
        m = Phi.shape[0]
        T[i : i + m, i : i + m], Qd[i : i + m, i : i + m] = Phi, Q
        i += m
    alt_row = np.array([1.0 if n.startswith("alt_") else 0.0 for n in names])
    map_row = np.array([EOTVOS if n == "map" else 0.0 for n in names])
    return ErrorStates(
        names=tuple(names),
        sigma0=np.array(s0, float).reshape(d),
        transition=T,
        process_cov=Qd,
        alt_row=alt_row,
        map_row=map_row,
        map_model=model,
        map_tau_s=tau,
    )


#: ``(1 + x) exp(-x) = 1/2``: the half-value of a critically damped second-order Gauss-Markov
#: correlation at ``beta |t| = x``.
SECOND_ORDER_HALF = 1.678346990016661


def second_order_markov(
    sigma: float, t_half_s: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A critically damped second-order Gauss-Markov process of value and rate, discretised.

    Correlation ``sigma^2 (1 + beta |t|) exp(-beta |t|)``, smooth at the origin like the map
    error's (a sum of Bessel functions), with ``beta`` giving the stated half-value time.
    Continuous model ``d/dt [m, m'] = [[0, 1], [-beta^2, -2 beta]] [m, m'] + [0, w]``;
    stationary covariance ``diag(sigma^2, beta^2 sigma^2)``; exact discretisation ``Phi =
    expm(A dt)``, ``Q = P - Phi P Phi^T``.

    Returns
    -------
    Phi, Q, P : ndarray, shape (2, 2)
    """
    from scipy.linalg import expm

    beta = SECOND_ORDER_HALF / t_half_s
    A = np.array([[0.0, 1.0], [-(beta**2), -2.0 * beta]])
    P = np.diag([sigma**2, (beta * sigma) ** 2])
    Phi = expm(A * dt)
    Q = P - Phi @ P @ Phi.T
    return Phi, 0.5 * (Q + Q.T), P


def white_map_variance(states: ErrorStates, c: np.ndarray, shot_dt: float) -> np.ndarray:
    """Per-shot variance the ``white`` alternative adds: ``N_c (c sigma_map)^2``.

    ``N_c = (1 + phi) / (1 - phi)``, ``phi = exp(-dt / tau)``
    (:meth:`gravfg.maps.accuracy.GradientErrorModel.white_inflation`, the PF's too).

    Parameters
    ----------
    states : ErrorStates
        Must carry a ``map_model``.
    c : ndarray, shape (m,)
        ``d res / d dgz`` of each shot (s^2), at the PF's position.
    shot_dt : float
        Shot interval, s.
    """
    mm = states.map_model
    # shots v dt apart, v = D / tau: the correlation between shots is exp(-dt / tau)
    n_c = mm.white_inflation(mm.markov_distance_m * shot_dt / states.map_tau_s)
    return n_c * (np.asarray(c, float) * states.map_model.sigma) ** 2


def disturbance_bias_walk(
    scenario: Scenario, database, route_lla: np.ndarray, x0: np.ndarray
) -> np.ndarray:
    """Accelerometer-bias random walk standing for the unmodelled gravity disturbance.

    ``sqrt(2 sigma^2 / tau)`` per body axis, m/s^2/sqrt(s) (see the module docstring):
    :func:`gravfg.maps.accuracy.disturbance_walk` along ``route_lla`` at the initial speed.
    """
    return disturbance_walk(database, route_lla, _speed(x0),
                            scenario.smoother.disturbance_distance_km * 1e3,
                            "gravity_disturbance")  # fmt: skip
