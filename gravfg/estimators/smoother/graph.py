"""The smoother's factor graph: built-in IMU factors plus the measurement tables.

:class:`Problem` holds everything both solvers need:

- the keyframe chain (:class:`~gravfg.estimators.smoother.imu_model.ImuChain`) and its built-in
factors:
  the perfectly aligned initial-state priors, one ``ImuFactor`` and one bias random-walk
  ``BetweenFactorConstantBias`` per interval;
- the altimeter readings and valid gradiometer shots, each tied to a keyframe ``k`` and a time
  offset ``tau`` after it (``tau = 0`` when keyframes and measurements coincide, the default);
  a measurement between keyframes is placed at the IMU-predicted position
  ``r(t) = r_k + v_k tau + C_eb,k dp_b + g_k tau^2 / 2`` with ``dp_b`` the body-frame double
  integral of the specific force since the keyframe (Coriolis over tau neglected: 7 mm at 1 s);
- the PF mixture priors (:mod:`gravfg.estimators.smoother.priors`).

Measurement terms are evaluated in batched numpy (:func:`measurement_terms`) for the offline
solver and the residual costs; the online solver wraps the same models in the custom factors of
:mod:`gravfg.factors`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, E, N, V, X

from gravfg import earth, platform
from gravfg.config import Scenario
from gravfg.estimators.ins import initial_sigmas
from gravfg.estimators.smoother.error_states import (
    ErrorStates,
    build_error_states,
    disturbance_bias_walk,
    white_map_variance,
)
from gravfg.estimators.smoother.imu_model import (
    ImuChain,
    ImuNoise,
    initial_priors,
    packed_to_ecef,
    prior_covariances,
)
from gravfg.estimators.smoother.priors import PfPriors
from gravfg.factors import (
    ShotModel,
    altimeter_residuals,
    gradiometer_residuals,
    max_mixture_residuals,
    platform_residuals,
    position_to_pose_jacobian,
    shot_sigma,
)
from gravfg.types import SensorData


class SmootherError(RuntimeError):
    """The smoother could not produce a solution; the message says which step failed and why."""


@dataclass
class Measurements:
    """Scalar measurements tied to keyframes.

    Attributes
    ----------
    k : ndarray of int, shape (m,)
        Keyframe index.
    tau : ndarray, shape (m,)
        Time after the keyframe, s.
    offset_b : ndarray, shape (m, 3)
        Body-frame double integral of the specific force from the keyframe to the measurement.
    t : ndarray, shape (m,)
        Measurement time, s.
    """

    k: np.ndarray
    tau: np.ndarray
    offset_b: np.ndarray
    t: np.ndarray

    @property
    def at_keyframe(self) -> bool:
        """True when every measurement sits exactly on its keyframe."""
        return bool(np.all(self.tau == 0.0))


def _tie(
    t: np.ndarray, data: SensorData, kf: float, n: int, *, beyond: bool = False
) -> Measurements:
    """Tie measurement times to keyframes.

    Times beyond the last keyframe are dropped, unless ``beyond``: then they are tied to the
    last keyframe (the IMU data reach them; the online smoother's 1 Hz outputs of a flight
    whose end is not a keyframe).
    """
    t = np.asarray(t, float)
    k = np.floor(t / kf + 1e-9).astype(np.int64)
    keep = t >= 0.0
    if beyond:
        keep &= t <= data.f_ib_b.shape[0] * data.dt + 1e-9
        k = np.minimum(k, n - 1)
    else:
        keep &= (k < n) & ~((k == n - 1) & (t - k * kf > 1e-9))
    t, k = t[keep], k[keep]
    tau = np.where(np.abs(t - k * kf) < 1e-9, 0.0, t - k * kf)
    off = np.zeros((t.size, 3))
    spk = int(round(kf / data.dt))
    for j in np.flatnonzero(tau > 0):
        i0 = k[j] * spk
        m = int(round(tau[j] / data.dt))
        f = data.f_ib_b[i0 : i0 + m]
        w = tau[j] - (np.arange(m) + 0.5) * data.dt
        off[j] = (w[:, None] * f).sum(axis=0) * data.dt
    return Measurements(k=k, tau=tau, offset_b=off, t=t)


class Problem:
    """The smoothing problem of one flight.

    Parameters
    ----------
    scenario : Scenario
    data : SensorData
        Must hold gradiometer shots.
    database : GravityDatabase
    priors : PfPriors, optional
        Mixture priors (and initial states) from the PF.
    n_keyframes : int, optional
        Use only the first keyframes (default: the whole flight).
    keyframe_interval_s : float, optional
        Override ``scenario.smoother.keyframe_interval_s``.
    progress : callable, optional
        ``progress(t_s)`` while the IMU chain is preintegrated (its slowest part).
    """

    def __init__(
        self,
        scenario: Scenario,
        data: SensorData,
        database,
        priors: PfPriors | None = None,
        *,
        n_keyframes: int | None = None,
        keyframe_interval_s: float | None = None,
        progress=None,
    ) -> None:
        if data.shots is None:
            raise SmootherError("the sensor data hold no gradiometer shots")
        self.scenario = scenario
        self.data = data
        self.database = database
        self.kf = float(keyframe_interval_s or scenario.smoother.keyframe_interval_s)
        g0 = float(earth.normal_gravity(float(data.x0[0]), float(data.x0[2])))
        self.noise = ImuNoise.from_config(scenario.ins, g0)
        sm = scenario.smoother
        # the estimator's own route estimate (the PF's, else the start): the map's statistics
        route = np.asarray(data.x0, float)[None, :3]
        if priors is not None:
            route = np.asarray(priors.estimate.lla, float)[::30]
        if sm.gravity_disturbance == "process_noise":
            walk = disturbance_bias_walk(scenario, database, route, data.x0)
            rw = np.hypot(np.broadcast_to(self.noise.accel_bias_rw, (3,)), walk)
            self.noise = dataclasses.replace(self.noise, accel_bias_rw=rw)
        self.chain = ImuChain(data, self.noise, self.kf, n_keyframes, progress)
        self.errors: ErrorStates = build_error_states(scenario, data.x0, database, route, self.kf)
        self.robust = sm.robust
        self.robust_k = float(sm.robust_k)
        n = self.chain.n
        self.n = n
        self.model = ShotModel.from_config(scenario.gradiometer)
        self.shot_noise = scenario.smoother.shot_noise
        self.alt_sigma = max(scenario.altimeter.noise_m, 1e-3)
        shots = data.shots
        valid = ~np.asarray(shots.failed, bool)
        self.shots = _tie(np.asarray(shots.t, float)[valid], data, self.kf, n)
        sel = np.flatnonzero(valid)[: self.shots.t.size]
        self.s0 = np.asarray(shots.s0, float)[sel]
        self.s1 = np.asarray(shots.s1, float)[sel]
        self.axes = self._axes(scenario, data)
        # Per-shot noise of the signed distance: the signal model's (smaller than the PF's
        # isotropic sigma_S where a signal is near zero), at the nominal normal-field dphi.
        if self.shot_noise == "signal" and self.s0.size:
            lat0, h0 = float(data.x0[0]), float(data.x0[2])
            dphi0 = self.model.k_phase * float(earth.normal_gradient(lat0, h0))
            self.shot_sig = shot_sigma(self.s0, self.s1, dphi0, self.model)
        else:
            self.shot_sig = np.full(self.s0.size, self.model.sigma_s)
        self.shot_noise_sig = self.shot_sig.copy()  # the shot's own noise (integrity monitor)
        if sm.map_error == "white" and self.s0.size and self.errors.map_model is not None:
            self.shot_sig = np.sqrt(self.shot_sig**2 + self._white_map_variance(priors))
        # missing altimeter readings (NaN, as a log may hold) add no factor
        have = np.isfinite(np.asarray(data.alt_h, float))
        self.alt = _tie(np.asarray(data.t_alt, float)[have], data, self.kf, n)
        self.alt_h = np.asarray(data.alt_h, float)[have][: self.alt.t.size]
        self.priors = priors
        if priors is not None:
            keep = [i for i, k in enumerate(priors.prior_index) if k < n]
            keep = [i for i in keep if _prior_wanted(sm.priors, priors.mixtures[i])]
            self.prior_k = np.array([priors.prior_index[i] for i in keep], dtype=np.int64)
            self.mixtures = [priors.mixtures[i] for i in keep]
            if sm.prior_form == "gaussian":  # the ablation: the same priors, one Gaussian each
                self.mixtures = [m.moment_matched() for m in self.mixtures]
            self.inflation = priors.inflation
        else:
            self.prior_k = np.zeros(0, dtype=np.int64)
            self.mixtures = []
            self.inflation = 1.0
        self.x0 = np.asarray(data.x0, float)
        self.x0_sigma = initial_sigmas(scenario, data)
        factors, self.values0 = initial_priors(data.x0, self.noise, self.x0_sigma)
        self.initial_factors = factors

    def enter_priors(self, idx) -> None:
        """Enter the PF's priors ``idx`` (indices into ``priors.mixtures``) into the graph.

        Those that ``smoother.priors`` left out (:func:`_prior_wanted`), in the form of the
        others (``smoother.prior_form``); the priors stay in keyframe order.
        """
        pri = self.priors
        at = {int(k): m for k, m in zip(self.prior_k, self.mixtures, strict=True)}
        for i in idx:
            m = pri.mixtures[i]
            if self.scenario.smoother.prior_form == "gaussian":
                m = m.moment_matched()
            at.setdefault(int(pri.prior_index[i]), m)
        keys = sorted(at)
        self.prior_k = np.array(keys, dtype=np.int64)
        self.mixtures = [at[k] for k in keys]

    def _axes(self, scenario: Scenario, data: SensorData):
        """The shots' axis moments (:mod:`gravfg.platform`), or None for the ideal ``dg_z/dz``.

        A strapdown axis's moments are re-expressed in the body frame of each shot's keyframe
        by the gyro increments between them; a gimballed one's are NED.
        """
        g = scenario.gradiometer
        if g.mount == "ideal" or scenario.smoother.platform == "ignore":
            return None
        t = self.shots.t
        if g.mount == "gimballed":
            return platform.gimballed_model_moments(t.size, math.radians(g.tilt_deg), g.tilt_tau_s,
                                                    1.0 / g.rate_hz)  # fmt: skip
        am = platform.strapdown_moments(data.omega_ib_b, data.dt, t, g.pulse_separation_s,
                                        scenario.ins)  # fmt: skip
        dC = platform.body_increments(data.omega_ib_b, data.dt, t - self.shots.tau, t)
        return platform.relative_to(am, dC)

    def _white_map_variance(self, priors: PfPriors | None) -> np.ndarray:
        """``white`` map error: each shot's added variance at the PF's (else the INS) position."""
        x = priors.x_key if priors is not None else None
        if x is None or x.shape[0] < self.n:
            vals = self.initial_values()
            r = np.array([vals.atPose3(X(k)).translation() for k in range(self.n)])
            R = np.array([vals.atPose3(X(k)).rotation().matrix() for k in range(self.n)])
            v = np.array([vals.atVector(V(k)) for k in range(self.n)])
        else:
            r, v, R = packed_to_ecef(np.asarray(x, float)[: self.n])
        p = r[self.shots.k]
        c = self.shot_terms(p, R[self.shots.k], v[self.shots.k])[2]
        shot_dt = float(np.median(np.diff(self.shots.t))) if self.shots.t.size > 1 else self.kf
        return white_map_variance(self.errors, c, shot_dt)

    @property
    def n_errors(self) -> int:
        """Dimension of the error state ``E(k)`` (0: the paper's graph, no E keys)."""
        return self.errors.dim

    def error_values(self, values: gtsam.Values) -> np.ndarray:
        """The error states ``E(k)`` of ``values``, shape (n, d) (d = 0: empty)."""
        d = self.n_errors
        if d == 0:
            return np.zeros((self.n, 0))
        return np.array([values.atVector(E(k)) for k in range(self.n)]).reshape(self.n, d)

    def error_factors(self, k: int) -> list:
        """The error chain's factors added with keyframe ``k``: the prior at 0, else a between."""
        if self.n_errors == 0:
            return []
        if k == 0:
            return [self.errors.prior_factor(E(0))]
        return [self.errors.between_factor(E(k - 1), E(k))]

    def robust_weight(self, res: np.ndarray) -> np.ndarray:
        """IRLS weights of whitened gradiometer residuals under ``smoother.robust``."""
        k = self.robust_k
        a = np.abs(res)
        if self.robust == "huber":
            return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
        if self.robust == "cauchy":
            return 1.0 / (1.0 + (a / k) ** 2)
        return np.ones_like(a)

    def robust_cost(self, res: np.ndarray) -> float:
        """Total loss of whitened gradiometer residuals (``sum res^2 / 2`` without a kernel)."""
        k = self.robust_k
        a = np.abs(res)
        if self.robust == "huber":
            return float(np.sum(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)))
        if self.robust == "cauchy":
            return float(np.sum(0.5 * k * k * np.log1p((a / k) ** 2)))
        return 0.5 * float(np.sum(a * a))

    # ------------------------------------------------------------------ batch (NavState) form
    def batch_graph(self) -> gtsam.NonlinearFactorGraph:
        """The built-in factors over NavState keys ``N(k)`` (for the offline solver).

        ``ImuFactor2`` (3 keys) instead of ``ImuFactor`` (5 keys) so that its linearisation can
        be rebuilt from Python with the gravity-gradient coupling added
        (:meth:`imu_gravity_coupling`); the priors are those of :func:`initial_priors`.
        Factor ``1 + 2 k`` is the IMU factor of interval ``k``.
        """
        if getattr(self, "_batch_graph", None) is not None:
            return self._batch_graph
        g = gtsam.NonlinearFactorGraph()
        st0 = gtsam.NavState(self.values0.atPose3(X(0)), self.values0.atVector(V(0)))
        c = prior_covariances(self.x0, self.x0_sigma)
        w0 = gtsam.noiseModel.Gaussian.SqrtInformation(c["navstate_sqrt_info"])
        g.add(gtsam.PriorFactorNavState(N(0), st0, w0))
        self.imu_sqrt_info = np.empty((self.n - 1, 9, 9))
        for k in range(self.n - 1):
            f = self.chain.navstate_factor(k)
            g.add(f)
            self.imu_sqrt_info[k] = f.noiseModel().R()
            g.add(self.chain.bias_factor(k))
        g.add(self.initial_factors[2])  # bias prior
        for k in range(self.n):
            for f in self.error_factors(k):
                g.add(f)
        self._batch_graph = g
        return g

    def imu_gravity_coupling(self, r: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened Jacobian of each IMU factor's error through its gravity vector.

        The gravity of interval k is taken at ``(r_k + r_{k+1}) / 2``; GTSAM treats it as a
        constant, which drops the Schuler feedback from the linearisation (Gauss-Newton then
        converges only linearly, ratio ~0.5, and the marginals grow like a free integrator's).
        With ``de/dg = [0; C_be,j dt^2 / 2; C_be,j dt]`` (checked numerically in the tests),
        the gravitation gradient ``Gamma`` of the J2..J8 field (:func:`gravitation_gradient`;
        the point-mass ``GM / r^3 (3 u u^T - I)`` is 0.3 % off, visible in the coupling) and
        ``d r / d dp = C_eb`` for NavState's body-frame position perturbation::

            C_i = W de/dg Gamma C_eb,i / 2,   C_j = W de/dg Gamma C_eb,j / 2

        Returns
        -------
        C_i, C_j : ndarray, shape (n - 1, 9, 3)
            To add to the position columns of ``N(k)`` and ``N(k + 1)``.
        """
        dt = self.chain.interval
        mid = 0.5 * (r[:-1] + r[1:])
        gam = gravitation_gradient(mid)
        Rj_T = np.swapaxes(R[1:], 1, 2)
        de_dg = np.zeros((self.n - 1, 9, 3))
        de_dg[:, 3:6] = 0.5 * dt * dt * Rj_T
        de_dg[:, 6:9] = dt * Rj_T
        base = self.imu_sqrt_info @ de_dg @ gam
        return 0.5 * base @ R[:-1], 0.5 * base @ R[1:]

    def batch_linear_graph(self, values: gtsam.Values, arrays) -> gtsam.GaussianFactorGraph:
        """Linearise the batch graph at ``values``.

        Built-in factors by GTSAM (IMU factors with the gravity coupling added), measurement
        terms from batched numpy.
        """
        g = self.batch_graph()
        lin = g.linearize(values)
        r, R, v = arrays[:3]
        e = arrays[3] if len(arrays) > 3 else self.error_values(values)
        C_i, C_j = self.imu_gravity_coupling(r, R)
        out = gtsam.GaussianFactorGraph()
        unit9 = gtsam.noiseModel.Unit.Create(9)
        for i in range(lin.size()):
            f = lin.at(i)
            k = (i - 1) // 2
            if i % 2 == 1 and i < 2 * self.n - 1:
                A, b = f.jacobian()
                A[:, 3:6] += C_i[k]
                A[:, 12:15] += C_j[k]
                f = gtsam.JacobianFactor(N(k), A[:, :9], N(k + 1), A[:, 9:18], B(k), A[:, 18:],
                                         b, unit9)  # fmt: skip
            out.push_back(f)
        unit = {d: gtsam.noiseModel.Unit.Create(d) for d in (1, 3)}
        for kind, ks, res, jp, jv, je in self.measurement_terms(r, R, v, e):
            d = res.shape[1]
            if kind == "shot" and self.robust != "none":  # IRLS: rows scaled by sqrt(w)
                w = np.sqrt(self.robust_weight(res[:, 0]))
                res, jp = res * w[:, None], jp * w[:, None, None]
                jv = jv * w[:, None, None]
                je = None if je is None else je * w[:, None, None]
            for i, k in enumerate(ks):
                A = np.zeros((d, 9))
                A[:, :6] = jp[i]
                if jv is not None:
                    A[:, 6:] = jv[i] @ R[k]  # NavState velocity perturbation is body-frame
                if je is None:
                    out.push_back(gtsam.JacobianFactor(N(k), A, -res[i], unit[d]))
                else:
                    out.push_back(gtsam.JacobianFactor(N(k), A, E(k), je[i], -res[i], unit[d]))
        return out

    def nav_values(self, values: gtsam.Values) -> gtsam.Values:
        """Pose3/velocity/bias (and error-state) values to NavState/bias (error) values.

        NavState values (a :class:`~gravfg.estimators.smoother.solve.BatchResult`'s) are
        returned as they are.
        """
        if values.exists(N(0)):
            return values
        out = gtsam.Values()
        d = self.n_errors
        for k in range(self.n):
            out.insert(N(k), gtsam.NavState(values.atPose3(X(k)), values.atVector(V(k))))
            out.insert(B(k), values.atConstantBias(B(k)))
            if d:
                out.insert(E(k), values.atVector(E(k)) if values.exists(E(k)) else np.zeros(d))
        return out

    # ------------------------------------------------------------------ measurement terms
    def predicted_positions(self, m: Measurements, r, R, v) -> np.ndarray:
        """ECEF positions (m, 3) of measurements from keyframe states (see module doc)."""
        k = m.k
        if m.at_keyframe:
            return r[k].copy()
        return tied_positions(r[k], R[k], v[k], m.tau, m.offset_b)

    def measurement_terms(self, r, R, v, e=None, *, with_jacobians: bool = True):
        """Whitened residuals and Jacobians of all altimeter, shot and prior terms.

        Parameters
        ----------
        r, R, v : ndarray
            Keyframe ECEF positions (n, 3), rotations C_eb (n, 3, 3), velocities (n, 3).
        e : ndarray, shape (n, d), optional
            Error states (default zero; ignored when the graph has none).

        Returns
        -------
        list of tuple
            ``(kind, k, res (m, d), J_pose (m, d, 6) or None, J_vel (m, d, 3) or None,
            J_err (m, d, n_errors) or None)`` for kinds ``"alt"``, ``"shot"``, ``"prior"``.
        """
        out = []
        ne = self.n_errors
        if ne and e is None:
            e = np.zeros((self.n, ne))
        for kind, m in (("alt", self.alt), ("shot", self.shots)):
            if m.t.size == 0:
                continue
            p = self.predicted_positions(m, r, R, v)
            je = None
            if kind == "alt":
                res, jac = altimeter_residuals(p, self.alt_h)
                if ne and self.errors.alt_row.any():
                    res = res + e[m.k] @ self.errors.alt_row
                    je = np.broadcast_to(self.errors.alt_row / self.alt_sigma, (res.size, ne))
                res, jac = res / self.alt_sigma, jac / self.alt_sigma
            else:
                res, jac, c, jrot, var = self.shot_terms(p, R[m.k], v[m.k], e)
                sig = self.shot_sig[: res.size]
                if var is not None:  # the axis's own errors, at this estimate (as IRLS weights)
                    sig = np.sqrt(sig**2 + var)
                if ne and self.errors.map_row.any():
                    je = (c / sig)[:, None] * self.errors.map_row[None, :]
                res, jac = res / sig, jac / sig[:, None]
            if not np.all(np.isfinite(res)):
                bad = int(np.flatnonzero(~np.isfinite(res))[0])
                raise SmootherError(
                    f"{kind} residual {bad} (t = {m.t[bad]} s) is not finite: the estimate "
                    "has diverged"
                )
            jp = jv = None
            if with_jacobians:
                jp = position_to_pose_jacobian(jac, R[m.k], m.offset_b)
                if kind == "shot" and jrot is not None:
                    jp[:, :3] += jrot / sig[:, None]
                jp = jp[:, None, :]
                jv = (jac * m.tau[:, None])[:, None, :]
                if je is not None:
                    je = np.ascontiguousarray(je)[:, None, :]
            else:
                je = None
            out.append((kind, m.k, res[:, None], jp, jv, je))
        if self.mixtures:
            res = np.empty((len(self.mixtures), 3))
            jp = np.empty((len(self.mixtures), 3, 6)) if with_jacobians else None
            for i, (k, mix) in enumerate(zip(self.prior_k, self.mixtures, strict=True)):
                err, j, _ = max_mixture_residuals(r[k][None], mix, self.inflation)
                res[i] = err[0]
                if with_jacobians:
                    jp[i] = position_to_pose_jacobian(j, R[k][None])[0]
            out.append(("prior", self.prior_k, res, jp, None, None))
        return out

    def shot_terms(self, p: np.ndarray, R=None, v=None, e: np.ndarray | None = None, *,
                   rows: np.ndarray | None = None):  # fmt: skip
        """Unwhitened shot residuals at the shot positions ``p``, the map offset of ``e`` added.

        ``R``, ``v``: the attitude and velocity of each shot's keyframe (needed when the shots'
        axis moves, :attr:`axes`); ``rows``: the shots ``p`` are (default: the first
        ``len(p)``).

        Returns
        -------
        res, jac, c, jrot, var
            ``jrot`` (m, 3): ``d res / d w`` of each keyframe's attitude; ``var`` (m,): the
            variance the axis adds (:func:`gravfg.factors.platform_residuals`); both None for
            the ideal ``dg_z/dz``.
        """
        m = np.asarray(p).shape[0]
        rows = np.arange(m) if rows is None else np.asarray(rows)
        off = None
        if self.n_errors and self.errors.map_row.any() and e is not None:
            off = np.asarray(e, float)[self.shots.k[rows]] @ self.errors.map_row
        s0, s1 = self.s0[rows], self.s1[rows]
        if self.axes is None:
            res, jac, c = gradiometer_residuals(
                p, s0, s1, self.model, self.database, dgz_offset=off, with_offset_jacobian=True
            )
            return res, jac, c, None, None
        if R is None or v is None:
            raise ValueError("shot_terms: a moving gradiometer axis needs the keyframes' R and v")
        # a gimballed axis's rotation term (the transport rate) from the keyframe's velocity
        res, jac, jrot, c, var = platform_residuals(
            p, R, s0, s1, self.model, self.database, self.axes.take(rows), self.shots.tau[rows],
            v, dgz_offset=off,
        )  # fmt: skip
        return res, jac, c, jrot, var

    def initial_values(self, x_key: np.ndarray | None = None) -> gtsam.Values:
        """Initial values: the given packed states per keyframe (e.g. the PF), or the INS.

        Without ``x_key`` the IMU chain is dead-reckoned from ``data.x0``.
        """
        vals = gtsam.Values()
        zero = gtsam.imuBias.ConstantBias()
        if x_key is None:
            from gravfg.estimators.smoother.imu_model import navstate_from_packed

            states = self.chain.predict(navstate_from_packed(self.data.x0))
            for k, st in enumerate(states):
                vals.insert(X(k), st.pose())
                vals.insert(V(k), st.velocity())
                vals.insert(B(k), zero)
                if self.n_errors:
                    vals.insert(E(k), np.zeros(self.n_errors))
            return vals
        x_key = np.asarray(x_key, float)
        if x_key.shape[0] < self.n:
            raise SmootherError(f"x_key: {x_key.shape[0]} initial states for {self.n} keyframes")
        r, v, C = packed_to_ecef(x_key[: self.n])
        for k in range(self.n):
            vals.insert(X(k), gtsam.Pose3(gtsam.Rot3(_orthonormal(C[k])), r[k]))
            vals.insert(V(k), v[k])
            vals.insert(B(k), zero)
            if self.n_errors:
                vals.insert(E(k), np.zeros(self.n_errors))
        return vals


#: ``smoother.priors = "multimodal"``: a PF prior enters only when its mixture has at least two
#: components holding this weight each (the cloud is ambiguous between modes) ...
MULTIMODAL_MIN_WEIGHT = 0.05
#: ... and means more than this many sigmas apart (Mahalanobis, summed covariances).
MULTIMODAL_SEPARATION = 3.0


def _prior_wanted(scheme: str, mixture) -> bool:
    """Whether a PF prior enters the graph under ``smoother.priors``.

    ``inflated``: every prior (the paper's design, covariances inflated). ``multimodal``: only
    where the cloud is multi-modal, where the graph alone could settle in the wrong mode; a
    unimodal cloud's information is that of shots the graph already holds (plus the PF's own
    process noise), so adding it would count those shots twice; the batch enters a left-out
    prior whose cloud rejects its solution (``solve.enter_rejecting_priors``). ``none``: no
    priors.
    """
    if scheme == "none":
        return False
    if scheme == "multimodal":
        return is_multimodal(mixture)
    return True


def is_multimodal(mixture) -> bool:
    """Whether a PF prior's mixture holds separate modes.

    At least two components of weight :data:`MULTIMODAL_MIN_WEIGHT` or more whose means are
    more than :data:`MULTIMODAL_SEPARATION` sigmas apart (Mahalanobis, the two covariances
    summed).
    """
    w = np.asarray(mixture.weights, float)
    mu, cov = np.asarray(mixture.means_ne, float), np.asarray(mixture.covs, float)
    big = np.flatnonzero(w >= MULTIMODAL_MIN_WEIGHT)
    for i in big:
        for j in big[big > i]:
            d = mu[i] - mu[j]
            if d @ np.linalg.solve(cov[i] + cov[j], d) > MULTIMODAL_SEPARATION**2:
                return True
    return False


def _orthonormal(C: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (the packed INS attitude drifts from orthonormality at 1e-12)."""
    u, _, vt = np.linalg.svd(C)
    return u @ vt


def horizontal_cov_ne(cov_pose: np.ndarray, r: np.ndarray, R: np.ndarray) -> np.ndarray:
    """North/east covariance (m^2) from Pose3 marginal covariances.

    Parameters
    ----------
    cov_pose : ndarray, shape (m, 6, 6)
        Marginals in the Pose3 tangent [rotation, translation (body frame)].
    r : ndarray, shape (m, 3)
        ECEF positions.
    R : ndarray, shape (m, 3, 3)
        C_eb.

    Returns
    -------
    ndarray, shape (m, 2, 2)
    """
    lla = earth.ecef_to_lla(r)
    C_ne = np.swapaxes(earth.C_en(lla[:, 0], lla[:, 1]), -1, -2)
    T = C_ne @ R  # body -> NED
    P = T @ cov_pose[:, 3:, 3:] @ np.swapaxes(T, -1, -2)
    return P[:, :2, :2]


def tie_gravity(r: np.ndarray) -> np.ndarray:
    """Gravitation plus centrifugal acceleration at ECEF points ``r`` (..., 3), m/s^2.

    The ``g`` of the tie between keyframes (module docstring).
    """
    r = np.asarray(r, float)
    return earth.gravitation_e(r) + earth.OMEGA_E**2 * np.concatenate(
        [r[..., :2], np.zeros(r.shape[:-1] + (1,))], axis=-1
    )


def tied_positions(r, R, v, tau, offset_b, g=None) -> np.ndarray:
    """ECEF positions ``r + v tau + R offset_b + g tau^2 / 2`` of measurements after keyframes.

    ``r`` (m, 3) or (3,), ``R`` C_eb (m, 3, 3) or (3, 3), ``v`` the ECEF velocity; ``tau``
    (m,) s, ``offset_b`` (m, 3) (module docstring); ``g``: ``tie_gravity(r)`` when the caller
    has it.
    """
    r = np.asarray(r, float)
    t = np.asarray(tau, float)[:, None]
    R, off = np.asarray(R, float), np.asarray(offset_b, float)
    off_e = off @ R.T if R.ndim == 2 else np.einsum("mij,mj->mi", R, off)
    return r + v * t + off_e + 0.5 * (tie_gravity(r) if g is None else g) * t**2


def whole_seconds(t_end: float) -> np.ndarray:
    """1 Hz epochs 0..floor(t_end), s."""
    return np.arange(int(math.floor(t_end + 1e-9)) + 1, dtype=float)


def nav_arrays(values: gtsam.Values, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF positions (n, 3), C_eb (n, 3, 3) and velocities (n, 3) of NavState keys N(k)."""
    r = np.empty((n, 3))
    R = np.empty((n, 3, 3))
    v = np.empty((n, 3))
    for k in range(n):
        s = values.atNavState(N(k))
        r[k] = s.position()
        R[k] = s.attitude().matrix()
        v[k] = s.velocity()
    return r, R, v


def gravitation_gradient(r_e: np.ndarray, step_m: float = 10.0) -> np.ndarray:
    """Gradient ``d g / d r`` of :func:`gravfg.earth.gravitation_e` at ECEF points.

    Central differences of the J2..J8 normal field (the field is smooth: a 10 m step is exact
    to ~1e-6 relative).

    Parameters
    ----------
    r_e : ndarray, shape (m, 3)
        ECEF points, m.
    step_m : float
        Difference step, m.

    Returns
    -------
    ndarray, shape (m, 3, 3)
        s^-2; ``[i, :, j]`` is the derivative along ECEF axis j.
    """
    r = np.asarray(r_e, float)
    m = r.shape[0]
    d = step_m * np.eye(3)
    pts = np.concatenate([r[:, None, :] + d[None], r[:, None, :] - d[None]], axis=1)
    g = earth.gravitation_e(pts.reshape(-1, 3)).reshape(m, 6, 3)
    return np.swapaxes((g[:, :3] - g[:, 3:]) / (2.0 * step_m), 1, 2)
