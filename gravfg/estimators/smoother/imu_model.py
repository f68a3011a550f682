"""Navigation model of the smoother: ECEF keyframe states and IMU preintegration.

Frame (docs/modelling.md: Smoother frame)
    GTSAM's preintegration assumes one Cartesian navigation frame rotating at a constant rate
    and one constant gravity vector per :class:`gtsam.PreintegrationParams`. The smoother
    navigates in ECEF: ``omegaCoriolis = omega_ie_e = [0, 0, 7.292115e-5]`` rad/s (the Earth
    rate about the ECEF z axis, :data:`gravfg.earth.OMEGA_E`), and every keyframe interval gets
    its *own* params object whose ``n_gravity`` is the *gravitation* (no centrifugal term, which
    GTSAM adds itself from ``omegaCoriolis``) of the J2..J8 normal field
    (:func:`gravfg.earth.gravitation_e`, the same field the truth and the INS use) at the
    mid-interval position. Chaining the factors' predictions with error-free IMU samples
    reproduces the truth to ~1 m horizontally over 1000 s (tests/test_smoother_imu.py); one
    constant gravity vector, or no Earth rate, is kilometres off.
Re-anchoring
    Gravity is read from the params object whenever a factor is evaluated (the factor keeps a
    shared pointer to it), so :meth:`ImuChain.anchor` moves every interval's gravity to a new
    trajectory estimate in place, without re-integrating the 100 Hz samples (GTSAM pitfall:
    "params are shared by pointer", used here on purpose).
Sharing
    A flight's two smoothers on the same keyframes share one preintegration (the last chain
    built, :data:`_LAST_CHAIN`): the samples are integrated once, and each smoother's gravity
    is its own because each sets every interval's gravity before reading it. The batch
    dead-reckons its start with :meth:`ImuChain.predict` (which sets each interval before
    predicting through it) and its solver anchors every interval before each cost and each
    linearisation; the online smoother sets interval ``k - 1`` when it predicts keyframe ``k``,
    before the interval's factor enters its window, and re-anchors the window's intervals
    before rebuilding it. Nothing else reads the params (the factors' noise models hold the
    preintegrated covariance, which gravity does not enter), so either smoother's output is
    the same run alone or after the other (tests/test_smoother_imu.py). One solve at a time:
    a process runs its estimators one after another (the executors' workers are
    single-threaded), and a solve leaves nothing another one reads.
States
    At keyframe ``k`` (time ``k * keyframe_interval_s``): ``X(k)`` :class:`gtsam.Pose3` with
    ``R = C_eb`` and ``t = r_e`` (ECEF position, m), ``V(k)`` ECEF velocity relative to the
    Earth (m/s, 3-vector), ``B(k)`` :class:`gtsam.imuBias.ConstantBias` (accelerometer m/s^2,
    gyro rad/s). The Pose3 tangent is [rotation, translation] with the translation perturbation
    in the body frame.
Noise
    White-noise densities from the scenario's Table 1 (``ins.accel_noise_density``,
    ``ins.gyro_noise_density``); per-axis bias priors from the Table 1 bias sigmas with the
    scale-factor and misalignment errors, which GTSAM does not model, folded in by
    :meth:`gravfg.config.Ins.level_flight_bias_sigmas` (the bound uses the same formula): in
    straight and level flight the body-frame specific force is ``(0, 0, -g)``, so ``M f`` is
    a constant bias, ``hypot(b, m g)`` on the horizontal axes and ``hypot(b, s g)`` on the
    vertical one (31.6 micro-g on each axis for Table 1); the gyro prior is its bias alone
    (``M omega`` ~ 1e-9 rad/s, negligible beside 5e-8 rad/s). ``g`` is normal gravity at
    ``data.x0``. Biases are constant; between consecutive
    keyframes a tiny random walk (``ACCEL_BIAS_RW``, ``GYRO_BIAS_RW``, about 1 micro-g and
    0.01 micro-rad/s over the whole flight) keeps the chain well posed.
Initial state
    ``data.x0`` with the sigmas the estimators are told
    (:func:`gravfg.estimators.ins.initial_sigmas`: the paper's 1 m, 0.01 m/s, 10 micro-rad,
    or the realistic world's alignment). They are given in NED (position, velocity) and as
    rotations about N, E, D (attitude); GTSAM's Pose3/NavState tangents are in the body frame
    (``R exp(d)``, ``p + R dp``) and the velocity prior in ECEF, so each covariance is rotated
    into its frame (``C_bn P C_nb``, ``C_en P C_ne``); isotropic sigmas stay diagonal.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, N, V, X

from gravfg import earth
from gravfg.config import Ins
from gravfg.estimators.smoother.preintegration import (
    handed_over_pim,
    preintegrate,
    residual_covariance,
    synthetic_path,
)
from gravfg.ins_errors import level_rotation
from gravfg.types import SensorData

OMEGA_IE_E = np.array([0.0, 0.0, earth.OMEGA_E])  #: Earth rate in ECEF, rad/s
ACCEL_BIAS_RW = 1.0e-7  #: accelerometer bias random walk, m/s^2/sqrt(s)
GYRO_BIAS_RW = 1.0e-10  #: gyro bias random walk, rad/s/sqrt(s)
INTEGRATION_SIGMA = 1.0e-5  #: preintegration position-integration noise, m/s/sqrt(s)
_IDENTITY = gtsam.NavState()
_ZERO_BIAS = gtsam.imuBias.ConstantBias()


class ImuModelError(ValueError):
    """The sensor data cannot be cut into keyframe intervals; the message says why."""


@dataclass(frozen=True)
class ImuNoise:
    """Noise model of the preintegration factors (SI units).

    Attributes
    ----------
    accel_density : float
        Accelerometer white noise, m/s^2/sqrt(Hz).
    gyro_density : float
        Gyro white noise, rad/s/sqrt(Hz).
    accel_bias_sigma, gyro_bias_sigma : float or ndarray, shape (3,)
        Prior sigma of each body-axis bias component (m/s^2, rad/s), scale factor and
        misalignment folded in; a float means the same sigma on every axis.
    accel_bias_rw, gyro_bias_rw : float or ndarray, shape (3,)
        Bias random walk between keyframes, per sqrt(s) (per body axis when an array: the
        accelerometer's grows by the unmodelled gravity disturbance, see
        :mod:`~gravfg.estimators.smoother.error_states`).
    integration_sigma : float
        Position-integration noise of the preintegration, m/s/sqrt(s).
    """

    accel_density: float
    gyro_density: float
    accel_bias_sigma: np.ndarray
    gyro_bias_sigma: np.ndarray
    accel_bias_rw: float | np.ndarray = ACCEL_BIAS_RW
    gyro_bias_rw: float | np.ndarray = GYRO_BIAS_RW
    integration_sigma: float = INTEGRATION_SIGMA

    def __post_init__(self) -> None:
        for name in ("accel_bias_sigma", "gyro_bias_sigma"):
            v = np.broadcast_to(np.asarray(getattr(self, name), float), (3,)).copy()
            if not np.all(np.isfinite(v) & (v > 0)):
                raise ValueError(f"{name} = {v!r}: expected sigmas > 0")
            object.__setattr__(self, name, v)

    @classmethod
    def from_config(cls, ins: Ins, g: float) -> ImuNoise:
        """Noise from the scenario's ``[ins]`` section (Table 1 sigmas, see module doc).

        ``g`` is the level-flight specific force, m/s^2 (normal gravity at the start): the
        bias priors are :meth:`gravfg.config.Ins.level_flight_bias_sigmas`.
        """
        if not isinstance(ins, Ins):
            raise TypeError(f"ins = {ins!r}: expected a gravfg.config.Ins")
        accel, gyro = ins.level_flight_bias_sigmas(g)
        # floors keep the noise models invertible for error-free test scenarios
        return cls(
            accel_density=max(ins.accel_noise_density, 1e-8),
            gyro_density=max(ins.gyro_noise_density, 1e-10),
            accel_bias_sigma=np.maximum(accel, 1e-7),
            gyro_bias_sigma=np.maximum(gyro, 1e-11),
        )

    def bias_prior(self) -> gtsam.noiseModel.Diagonal:
        """Prior noise on ``B(0)`` (accelerometer first, as in ConstantBias.vector())."""
        return gtsam.noiseModel.Diagonal.Sigmas(np.r_[self.accel_bias_sigma, self.gyro_bias_sigma])

    def bias_between(self, dt: float) -> gtsam.noiseModel.Diagonal:
        """Random-walk noise of a bias between keyframes ``dt`` seconds apart."""
        s = math.sqrt(dt)
        return gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[
                np.broadcast_to(np.asarray(self.accel_bias_rw, float) * s, (3,)),
                np.broadcast_to(np.asarray(self.gyro_bias_rw, float) * s, (3,)),
            ]
        )


def make_params(gravitation_e: np.ndarray, noise: ImuNoise) -> gtsam.PreintegrationParams:
    """A fresh ECEF preintegration params object.

    Parameters
    ----------
    gravitation_e : array_like, shape (3,)
        Gravitation (no centrifugal part) in ECEF, m/s^2.
    noise : ImuNoise

    Returns
    -------
    gtsam.PreintegrationParams
        With ``omegaCoriolis`` = Earth rate and every covariance set (GTSAM defaults them to I).
    """
    p = gtsam.PreintegrationParams(np.asarray(gravitation_e, float).reshape(3))
    p.setOmegaCoriolis(OMEGA_IE_E)
    p.setAccelerometerCovariance(np.eye(3) * noise.accel_density**2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_density**2)
    p.setIntegrationCovariance(np.eye(3) * noise.integration_sigma**2)
    return p


# ------------------------------------------------------------------ frame conversions
def packed_to_ecef(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Packed INS state(s) (..., 15) to ECEF position, velocity and C_eb.

    Returns
    -------
    r_e : ndarray, shape (..., 3)
        m.
    v_e : ndarray, shape (..., 3)
        Earth-relative velocity resolved in ECEF, m/s.
    C_eb : ndarray, shape (..., 3, 3)
    """
    x = np.asarray(x, float)
    lla = x[..., 0:3]
    C_en = earth.C_en(lla[..., 0], lla[..., 1])
    C_nb = x[..., 6:15].reshape(x.shape[:-1] + (3, 3))
    r_e = earth.lla_to_ecef(lla)
    v_e = np.einsum("...ij,...j->...i", C_en, x[..., 3:6])
    return r_e, v_e, C_en @ C_nb


def navstate_from_packed(x: np.ndarray) -> gtsam.NavState:
    """GTSAM NavState (ECEF) of one packed INS state (15,)."""
    r_e, v_e, C_eb = packed_to_ecef(x)
    return gtsam.NavState(gtsam.Rot3(C_eb), r_e, v_e)


# ------------------------------------------------------------------ preintegration
def mid_step_to_start(f_b: np.ndarray, omega_b: np.ndarray, dt: float) -> np.ndarray:
    """Resolve interval-mean specific forces in the body frame at the *start* of each step.

    A sample is the mean over its interval, i.e. it belongs to the mid-step attitude (as in
    :mod:`gravfg.strapdown`, step 2), while GTSAM's ``integrateMeasurement`` rotates it with the
    attitude at the start of the step. Without this rotation by ``exp([omega dt / 2])`` the
    difference is ``omega x f dt / 2`` (~2e-6 m/s^2 at the Earth rate), which put the 1000 s
    error-free chain ~1 m east of the truth; with it the chain is within 2 cm.

    Parameters
    ----------
    f_b, omega_b : ndarray, shape (n, 3)
        Specific force (m/s^2) and angular rate (rad/s) samples.
    dt : float
        Sample interval, s.

    Returns
    -------
    ndarray, shape (n, 3)
    """
    a = 0.5 * dt * omega_b
    th = np.linalg.norm(a, axis=1, keepdims=True)
    c1 = np.sinc(th / np.pi)
    th2 = np.maximum(th * th, 1e-300)
    c2 = np.where(th > 1e-6, (1.0 - np.cos(th)) / th2, 0.5)
    return (
        f_b * np.cos(th) + c1 * np.cross(a, f_b) + c2 * np.sum(a * f_b, axis=1, keepdims=True) * a
    )


#: The last chain preintegrated and what from: the sensor data (a strong reference, so no id
#: can be reused while cached), the samples per keyframe and the white-noise densities the
#: covariances integrate. The batch and the online smoother of a flight share keyframes
#: (``smoother.keyframe_interval_s = online_keyframe_interval_s``), so the second reuses the
#: first one's intervals, PIMs and noise models. Shared intervals are safe because every
#: reader of an interval's gravity sets it first (module docstring, Sharing); a shorter chain
#: of the same data takes the first intervals.
_LAST_CHAIN: list = []


class ImuChain:
    """Preintegrated IMU between consecutive keyframes, one params object per interval.

    Parameters
    ----------
    data : SensorData
        The 100 Hz samples (``f_ib_b``, ``omega_ib_b``, interval means) and ``dt``.
    noise : ImuNoise
    keyframe_interval_s : float
        Keyframe spacing; must be a whole number of IMU samples.
    n_keyframes : int, optional
        Build only the first ``n_keyframes`` keyframes (default: as many as the data hold).
    progress : callable, optional
        ``progress(t_s)``: the flight time preintegrated so far, every 100 intervals.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Keyframe times, s.
    params : list of gtsam.PreintegrationParams
        One per interval (n - 1).
    pims : list of gtsam.PreintegratedImuMeasurements
        One per interval (n - 1), handed over from the compiled preintegration
        (:mod:`~gravfg.estimators.smoother.preintegration`): the exact ``preintegrated()``,
        the synthetic path's bias Jacobians and covariance.
    noise_models : list of gtsam.noiseModel.Gaussian
        One per interval (n - 1): the noise GTSAM gives a factor of the sample-by-sample
        PIM (:func:`~gravfg.estimators.smoother.preintegration.residual_covariance`), which
        :meth:`factor` and :meth:`navstate_factor` carry.
    """

    def __init__(
        self,
        data: SensorData,
        noise: ImuNoise,
        keyframe_interval_s: float = 1.0,
        n_keyframes: int | None = None,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        steps = keyframe_interval_s / data.dt
        if keyframe_interval_s <= 0 or abs(steps - round(steps)) > 1e-6:
            raise ImuModelError(
                f"smoother.keyframe_interval_s = {keyframe_interval_s}: expected a positive "
                f"multiple of the IMU interval {data.dt} s"
            )
        self.steps = int(round(steps))
        self.dt = float(data.dt)
        self.interval = self.steps * self.dt
        n_max = data.f_ib_b.shape[0] // self.steps + 1
        n = n_max if n_keyframes is None else int(n_keyframes)
        if not 2 <= n <= n_max:
            raise ImuModelError(
                f"n_keyframes = {n_keyframes}: expected 2..{n_max} for {data.f_ib_b.shape[0]} "
                f"IMU samples at {self.steps} samples per keyframe"
            )
        self.noise = noise
        self.t = np.arange(n) * self.interval
        key = (self.steps, noise.accel_density, noise.gyro_density, noise.integration_sigma)
        for d, k, params, pims, models in _LAST_CHAIN:
            if d is data and k == key and len(pims) >= n - 1:
                self.params, self.pims = params[: n - 1], pims[: n - 1]
                self.noise_models = models[: n - 1]
                if progress is not None:
                    progress(float((n - 1) * self.interval))
                return
        m = (n - 1) * self.steps
        w = np.asarray(data.omega_ib_b[:m], float)
        f = mid_step_to_start(np.asarray(data.f_ib_b[:m], float), w, self.dt)
        if not (np.isfinite(f).all() and np.isfinite(w).all()):
            raise ImuModelError("SensorData: non-finite IMU samples in f_ib_b or omega_ib_b")
        g0 = np.zeros(3)
        p0 = make_params(g0, noise)
        # every interval in one compiled call, GTSAM's own model (preintegration module doc)
        pre = preintegrate(
            f,
            w,
            self.dt,
            self.steps,
            p0.getAccelerometerCovariance(),
            p0.getGyroscopeCovariance(),
            p0.getIntegrationCovariance(),
        )
        acc, omega, dts = synthetic_path(pre, self.interval)
        self.params: list[gtsam.PreintegrationParams] = []
        self.pims: list[gtsam.PreintegratedImuMeasurements] = []
        attitude = np.empty((n - 1, 3, 3))
        for k in range(n - 1):
            # each interval's own params, which the PIM (and every factor built from it)
            # points to: a PIM rebuilt from text (deserialize) would carry its own copy,
            # whose gravity re-anchoring could then no longer move
            p = p0 if k == 0 else make_params(g0, noise)
            self.params.append(p)
            pim = handed_over_pim(p, acc[k], omega[k], dts)
            self.pims.append(pim)
            attitude[k] = pim.predict(_IDENTITY, _ZERO_BIAS).attitude().matrix()
            if progress is not None and k % 100 == 0:
                progress(float(k * self.interval))
        # the factors' noise: GTSAM's residual covariance of the exact preintegration
        cov = residual_covariance(
            pre.cov, pre.preintegrated[:, :3], attitude, p0.getOmegaCoriolis()
        )
        self.noise_models: list[gtsam.noiseModel.Gaussian] = [
            gtsam.noiseModel.Gaussian.Covariance(c) for c in cov
        ]
        _LAST_CHAIN[:] = [(data, key, self.params, self.pims, self.noise_models)]

    @property
    def n(self) -> int:
        """Number of keyframes."""
        return self.t.size

    def anchor(self, r_e: np.ndarray, only: slice | None = None) -> None:
        """Set every interval's gravity at the midpoint of a keyframe trajectory.

        Parameters
        ----------
        r_e : ndarray, shape (n, 3)
            ECEF keyframe positions, m (only the rows the intervals need are read).
        only : slice, optional
            Restrict to these intervals.
        """
        r = np.asarray(r_e, float)
        sl = only or slice(0, self.n - 1)
        k = np.arange(self.n - 1)[sl]
        if k.size == 0:
            return
        mid = 0.5 * (r[k] + r[k + 1])
        g = earth.gravitation_e(mid)
        for j, kk in enumerate(k):
            self.params[kk].n_gravity = g[j]

    def factor(self, k: int) -> gtsam.ImuFactor:
        """The preintegration factor between keyframes ``k`` and ``k + 1``.

        Its noise model is the one GTSAM builds from the interval's exact preintegrated
        covariance (the PIM's own is its synthetic path's,
        :mod:`~gravfg.estimators.smoother.preintegration`).
        """
        f = gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), self.pims[k])
        return f.cloneWithNewNoiseModel(self.noise_models[k])

    def navstate_factor(self, k: int) -> gtsam.ImuFactor2:
        """:meth:`factor` over NavState keys ``N(k)``, ``N(k + 1)`` (``ImuFactor2``)."""
        f = gtsam.ImuFactor2(N(k), N(k + 1), B(k), self.pims[k])
        return f.cloneWithNewNoiseModel(self.noise_models[k])

    def bias_factor(self, k: int) -> gtsam.BetweenFactorConstantBias:
        """Bias random-walk factor between keyframes ``k`` and ``k + 1``."""
        return gtsam.BetweenFactorConstantBias(
            B(k), B(k + 1), gtsam.imuBias.ConstantBias(), self.noise.bias_between(self.interval)
        )

    def predict(self, state0: gtsam.NavState, bias: gtsam.imuBias.ConstantBias | None = None):
        """Dead-reckon through the chain, anchoring gravity at each predicted midpoint.

        Parameters
        ----------
        state0 : gtsam.NavState
            State at keyframe 0 (ECEF).
        bias : gtsam.imuBias.ConstantBias, optional
            Bias to remove (default zero).

        Returns
        -------
        list of gtsam.NavState
            ``n`` states, the first being ``state0``.
        """
        b = bias or gtsam.imuBias.ConstantBias()
        out = [state0]
        st = state0
        for k in range(self.n - 1):
            # midpoint from a constant-velocity guess: gravity changes ~150 micro-g per km
            mid = st.position() + 0.5 * self.interval * st.velocity()
            self.params[k].n_gravity = earth.gravitation_e(mid)
            st = self.pims[k].predict(st, b)
            out.append(st)
        return out


def prior_covariances(x0: np.ndarray, sigmas: dict) -> dict[str, np.ndarray]:
    """The initial state's covariances in GTSAM's tangent frames.

    Parameters
    ----------
    x0 : ndarray, shape (15,)
        Packed initial INS state.
    sigmas : dict
        ``position`` (m), ``velocity`` (m/s), ``attitude`` (rad), NED / about N, E, D, (3,);
        optionally ``position_cov_ned`` (3, 3), m^2, a full NED position covariance that
        replaces ``position`` (an elongated cloud's, as a PF restart hands over).

    Returns
    -------
    dict
        3 x 3 covariances: ``attitude`` and ``position`` in the body frame (Pose3 and NavState
        tangents), ``velocity_body`` (NavState tangent) and ``velocity_e`` (ECEF, the
        ``V`` prior), each for the told sigmas alone; and the joint priors the smoother uses,
        ``pose`` (6 x 6, Pose3 tangent) and ``navstate`` (9 x 9, NavState tangent), with the
        coupling of the position error into the attitude and velocity below, and
        ``velocity_e_coupled`` (the ``V`` prior's marginal with it).

    Notes
    -----
    The told attitude and velocity errors are local-level ones (an INS levels against gravity
    and measures its velocity over the ground). A position error moves the local level: the
    navigation frame at the INS's position is rotated from the one at the truth by
    ``theta_n = (dE / (R_E + h), -dN / (R_N + h), -dE tan(lat) / (R_E + h))``, so the ECEF
    attitude is off by ``theta`` and the ECEF velocity by ``C_en (theta x v_n)`` even where the
    local-level ones are exact. At the paper's 1 m this is 1.6e-7 rad, nothing; at a cold
    start's 10 km it is 1.6 mrad, 30 times the told tilt, and a prior that ignores it holds the
    smoother to a 16 mm/s^2 horizontal gravity error (measured: 700 m of drift in 600 s
    after a 4 km start error, tests/test_cold_start.py).
    """
    x0 = np.asarray(x0, float)
    C_nb = x0[6:15].reshape(3, 3)
    C_en = earth.C_en(x0[0], x0[1])

    def rot(C: np.ndarray, sig) -> np.ndarray:
        sig = np.asarray(sig, float)
        if np.all(sig == sig[0]):  # isotropic: the same in every frame, exactly diagonal
            return np.diag(sig**2)
        return C @ np.diag(sig**2) @ C.T

    c = {
        "attitude": rot(C_nb.T, sigmas["attitude"]),
        "position": rot(C_nb.T, sigmas["position"]),
        "velocity_body": rot(C_nb.T, sigmas["velocity"]),
        "velocity_e": rot(C_en, sigmas["velocity"]),
    }
    if sigmas.get("position_cov_ned") is not None:
        p_ned = np.asarray(sigmas["position_cov_ned"], float)
        c["position"] = C_nb.T @ (0.5 * (p_ned + p_ned.T)) @ C_nb
    j_n = level_rotation(float(x0[0]), float(x0[2]))  # theta_n per NED position error
    v_n = x0[3:6]
    skew_v = np.array([[0.0, -v_n[2], v_n[1]], [v_n[2], 0.0, -v_n[0]], [-v_n[1], v_n[0], 0.0]])
    j_att = C_nb.T @ j_n @ C_nb  # body attitude error per body position error
    j_vel = -C_nb.T @ skew_v @ j_n @ C_nb  # body velocity error per body position error
    p = c["position"]
    # [attitude, position, velocity] = M [psi, dp, dv] with psi, dp, dv independent
    m = np.eye(9)
    m[0:3, 3:6] = j_att
    m[6:9, 3:6] = j_vel
    told = block_diag(c["attitude"], p, c["velocity_body"])
    nav = m @ told @ m.T
    c["navstate"] = 0.5 * (nav + nav.T)
    c["pose"] = c["navstate"][:6, :6].copy()
    # The same priors as square-root information, W = L^-1 M^-1 (told = L L^T, M^-1 = 2 I - M:
    # its off-diagonal part maps the position only): a 10 km position and a 50 micro-rad
    # level make the coupled covariance's condition number 1e16, which QR then cannot
    # eliminate (an empty RuntimeError after 27 s of a cold start); W stays well conditioned.
    m_inv = 2.0 * np.eye(9) - m
    c["navstate_sqrt_info"] = np.linalg.inv(np.linalg.cholesky(told)) @ m_inv
    c["pose_sqrt_info"] = np.linalg.inv(np.linalg.cholesky(told[:6, :6])) @ m_inv[:6, :6]
    j_ve = C_en @ C_nb @ j_vel
    c["velocity_e_coupled"] = c["velocity_e"] + j_ve @ p @ j_ve.T
    return c


def gaussian(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """A GTSAM noise model of ``cov``: diagonal sigmas when it is diagonal."""
    if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0:
        return gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(cov)))
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def block_diag(*blocks: np.ndarray) -> np.ndarray:
    """Block-diagonal matrix of square blocks."""
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i : i + k, i : i + k] = b
        i += k
    return out


def initial_priors(
    x0: np.ndarray, noise: ImuNoise, sigmas: dict, k: int = 0
) -> tuple[list, gtsam.Values]:
    """Prior factors and values for keyframe ``k`` (default 0) from ``x0`` (15,) and ``sigmas``."""
    st = navstate_from_packed(x0)
    c = prior_covariances(x0, sigmas)
    pose_noise = gtsam.noiseModel.Gaussian.SqrtInformation(c["pose_sqrt_info"])
    vel_noise = gaussian(c["velocity_e_coupled"])
    factors = [
        gtsam.PriorFactorPose3(X(k), st.pose(), pose_noise),
        gtsam.PriorFactorVector(V(k), st.velocity(), vel_noise),
        gtsam.PriorFactorConstantBias(B(k), gtsam.imuBias.ConstantBias(), noise.bias_prior()),
    ]
    vals = gtsam.Values()
    vals.insert(X(k), st.pose())
    vals.insert(V(k), st.velocity())
    vals.insert(B(k), gtsam.imuBias.ConstantBias())
    return factors, vals
