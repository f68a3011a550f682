"""The gradiometer on a moving platform: what a shot measures when the aircraft turns and tilts.

The paper's instrument measures ``dg_z/dz``, the vertical gradient of gravity, as if it were
at rest on the Earth with its axis exactly vertical (``gradiometer.mount = "ideal"``, every
earlier result). On an aircraft the Raman beam, hence the sensitive axis ``k``, moves with its
mount: ``"gimballed"`` holds it to the local vertical up to a residual tilt; ``"strapdown"``
fixes it to the body z axis.

Phase model
-----------
The atoms fall freely; the beam rotates with the instrument at the inertial rate ``omega``
(of the platform). In the instrument's frame the two clouds, separated by the baseline ``b``
along ``k``, differ in acceleration by ``(Gamma_G - Omega_dot - Omega^2) b - 2 Omega dv``
(``Gamma_G`` the gravitational tensor, ``Omega = [omega x]``, ``dv`` their relative velocity).
A Mach-Zehnder sequence (pulses at ``t - T``, ``t``, ``t + T``; ``t`` the shot's time stamp)
weighs the acceleration with the triangle ``(T - |tau|) / T^2`` (its integral is 1), so the
phase difference is ``dphi = k_eff b T^2 Gamma_eff`` with

    Gamma_eff = integral w(tau) [ k' (Gamma + Omega_ie^2) k + |omega x k|^2 ] dtau

where ``Gamma = Gamma_G - Omega_ie^2`` is the tensor of gravity (what the maps serve: the
normal tensor :func:`gravfg.earth.normal_tensor_n` plus the disturbance tensor), and
``k' Omega^2 k = (omega . k)^2 - |omega|^2 = -|omega x k|^2``. At rest on the Earth
(``omega = omega_ie``) it is ``k' Gamma k``: the paper's ``dg_z/dz`` for a vertical ``k``.
The terms, and their sizes in a standard-rate turn (3 deg/s at 100 m/s: bank 28 deg) for a
strapdown axis, in E (1e-9 s^-2):

============================================  ==============  =====================================
term                                          standard turn   modelled
============================================  ==============  =====================================
``k' Gamma k`` off vertical                    -1,020          yes: ``(Gamma_NN - Gamma_DD) sin^2``
  (axis tilted by the bank)                                    and the full disturbance tensor
centrifugal ``|omega_ib x k|^2``               +6.0e5          yes, from the gyros
  of which Earth rate x turn rate cross term   +2,500          yes (the gyros measure omega_ib)
``-|omega_ie x k|^2`` (gravity vs gravitation) -2.7            yes
Euler ``Omega_dot`` (angular acceleration)     0               exact: antisymmetric, no diagonal
Coriolis ``2 k'(omega x dv) / b``              < 0.2           no: ``dv`` along ``k`` (the same
                                                               launch) gives none; the gradient's
                                                               cross-track part ``Gamma_kx b T``
                                                               gives ``2 omega Gamma_kx T``
axis turning within the pulses                 up to ~40       yes: the triangle over the 100 Hz
  (roll rate 5 deg/s at 28 deg bank)                           attitude increments
frame (NED) turning within the pulses          < 0.05          no (``omega_in T`` ~ 2e-6 rad)
============================================  ==============  =====================================

Level and unaccelerated, a gimballed axis still sees ``|omega_in,h|^2 - |omega_ie,h|^2`` (the
transport rate; up to 1.6 E flying east at 100 m/s, 45 deg), which the ideal mount leaves out.

The estimators' side
--------------------
A shot's prediction splits into what the estimator's state sets and what its sensors give:
``Gamma_eff = <Gamma_G(p), M_n> + r`` with ``M_n = int w k k'`` (the axis's second moment over
the pulses, NED) and ``r = int w |omega x k|^2``. For the strapdown mount ``M_n = C_nb M_b
C_nb'`` with ``M_b`` from the gyro increments over the pulses (body frame at the shot), so the
attitude enters through ``C_nb`` alone (:func:`project`, Jacobians in the smoother's factors),
and ``r`` is the gyros' (:func:`strapdown_moments`), less the white noise's own square (which
biases ``sum w |omega_perp|^2`` by ``2 sigma_n^2``, 0.8 E at 100 Hz). Its error from the gyro
errors of Table 1 is carried as extra variance (:attr:`AxisMoments.rotation_var`): white noise
``2 omega_perp . dw`` averaged by the triangle (``sum w^2`` = 0.042 at T = 0.16 s, 100 Hz:
4.1e-6 rad/s for 2 micro-rad/s/sqrt(Hz), i.e. about 140 E per deg/s of rate across the axis),
plus the bias, scale-factor and misalignment terms: constant over a flight, they are shared by
every shot that turns alike, so each shot carries the covariance it shares with its
neighbours within ``STATIC_CORRELATION_S`` (an equivalent white noise, as the map's stated
error is carried).

The gimballed mount's residual tilt ``theta`` (two axes, first-order Gauss-Markov, ``tilt_deg``
the RMS of the total tilt) is unknown to the estimator: it predicts with ``E[k k'] = diag(s^2,
s^2, 1 - 2 s^2)``, ``s^2 = tilt^2 / 2`` (the mean bias ``-(Gamma_DD - Gamma_h) tilt^2``, -15 E
at 3.3 deg) and adds the variance of the rest, ``((Gamma_DD - Gamma_h) tilt^2)^2`` (the tilt^2
of a Rayleigh tilt has a standard deviation equal to its mean), inflated by the tilt's
correlation over shots as an equivalent white noise, ``(1 + rho^2) / (1 - rho^2)``. An
estimator with ``platform = "ignore"`` predicts the ideal mount's ``dg_z/dz`` (the ablation).

Maps. Over a layer that stores no disturbance vector (a terrain layer) the tensor's
off-vertical components come from the EGM2008 grid beneath (:meth:`GravityDatabase.
disturbance_tensor`); ``DD`` is the layer's, and the difference is split evenly between
``NN`` and ``EE`` so the tensor stays trace-free (:func:`tensor_parts`): the residual
terrain's horizontal and off-diagonal gradients are not known to the map, the truth or the
estimators alike.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg import earth
from gravfg.config import MOUNTS, PLATFORM_MODELS  # noqa: F401  (re-exported)
from gravfg.earth.geodesy import OMEGA_E, earth_rate_n_kernel, transport_rate_n_kernel
from gravfg.earth.gravity import _normal_tensor_kernel
from gravfg.earth.rotations import _rodrigues_into


@dataclass(frozen=True)
class AxisMoments:
    """The sensitive axis over each shot's pulses, as far as the phase model needs it.

    Attributes
    ----------
    M : ndarray, shape (m, 3, 3)
        ``int w(tau) k k' dtau``: the axis's second moment over the pulses (trace 1), in
        ``frame``.
    frame : {"body", "nav"}
        ``"body"``: the body frame at the shot's reference time (strapdown; rotate with
        :func:`project`); ``"nav"``: NED at the shot.
    rotation : ndarray, shape (m,)
        ``int w |omega x k|^2``, s^-2.
    rotation_var : ndarray, shape (m,)
        Variance of ``rotation`` from the rate sensor's errors as the estimators carry it, s^-4
        (0 for the truth): the white noise's, and the static errors' as an equivalent white
        noise (the covariance a shot shares with its neighbours, :func:`strapdown_moments`).
    rotation_var_shot : ndarray, shape (m,), or None
        The one shot's own (marginal) variance of ``rotation``, s^-4.
    tilt_rms : float
        RMS of the total residual tilt the estimator expects (gimballed), rad; its variance
        term needs the field (:func:`tilt_variance`).
    tilt_white : float
        Equivalent-white inflation of the tilt's variance over shots.
    """

    M: np.ndarray
    frame: str
    rotation: np.ndarray
    rotation_var: np.ndarray
    tilt_rms: float = 0.0
    tilt_white: float = 1.0
    rotation_var_shot: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.rotation.shape[0])

    def take(self, idx) -> AxisMoments:
        """The moments of the shots ``idx`` (an index array or a boolean mask)."""
        shot = None if self.rotation_var_shot is None else self.rotation_var_shot[idx]
        return AxisMoments(self.M[idx], self.frame, self.rotation[idx], self.rotation_var[idx],
                           self.tilt_rms, self.tilt_white, shot)  # fmt: skip


#: How long the gyros' static errors (bias, scale factor, misalignment) stay shared between
#: shots for the estimators' equivalent white noise, s. The errors are the flight's: in
#: turbulence the scale factors times the mean-square body rate give a bias that lasts the
#: whole flight (2 x 10 ppm x (0.022 rad/s)^2, about 10 E, at the light gusts' rates). On six
#: manoeuvres flights (strapdown, light turbulence) 60 s left the batch smoother confidently
#: wrong (NEES 15.6, one flight 2.3 km off); 600 s gives NEES 2.2 and 722 m against the INS's
#: 947 m. Longer is more conservative.
STATIC_CORRELATION_S = 600.0


def pulse_weights(T: float, dt: float) -> tuple[int, np.ndarray]:
    """Weights of the IMU intervals around a shot in the Mach-Zehnder triangle ``(T-|tau|)/T^2``.

    Interval ``j`` covers ``[j dt, (j + 1) dt]`` relative to the shot at ``tau = 0``; its weight
    is the triangle's exact integral over the part of it within ``[-T, T]`` (the weights sum to
    1).

    Returns
    -------
    first : int
        Index (relative to the shot's sample) of the first interval with weight.
    w : ndarray
        Weights of the intervals ``first, first + 1, ...``.
    """
    if not (T > 0 and dt > 0):
        raise ValueError(f"pulse_weights: T = {T!r} s and dt = {dt!r} s must be > 0")
    n_side = int(math.ceil(T / dt - 1e-9))
    j = np.arange(-n_side, n_side)
    a = np.clip(j * dt, -T, T)
    b = np.clip((j + 1) * dt, -T, T)

    def prim(x):  # integral of (T - |x|) / T^2 from 0 to x
        return (T * x - 0.5 * x * np.abs(x)) / T**2

    return -n_side, prim(b) - prim(a)


@njit(cache=True, inline="always")
def _turn_into(R, vx, vy, vz, D, T):
    """``R <- R Exp([v x])`` in place (``D``, ``T``: 3x3 scratch): one body-rate increment."""
    _rodrigues_into(vx, vy, vz, D)
    for a in range(3):
        for b in range(3):
            T[a, b] = R[a, 0] * D[0, b] + R[a, 1] * D[1, b] + R[a, 2] * D[2, b]
    for a in range(3):
        for b in range(3):
            R[a, b] = T[a, b]


@njit(cache=True)
def _window_kernel(omega, dt, centre, first, w, sig_n2, sig_b2, sig_s2, sig_m2, M, rot, var, H):
    """Axis moments over each shot's window from the body rates (strapdown; body z = axis).

    ``centre[i]`` is the sample index of shot ``i``'s time; the rotation of the body relative
    to its attitude at the shot is integrated outwards from it (interval rates held constant),
    the axis taken at each interval's midpoint. Intervals outside the record repeat its end.
    ``var`` gets the white noise's part of the rotation term's variance; ``H`` (8 per shot) the
    sensitivity of the rotation term to the static errors scaled by their sigmas (biases x, y;
    scale factors x, y; misalignments xy, xz, yx, yz), so that two shots' static parts have
    covariance ``H_i . H_k``.
    """
    sb = math.sqrt(sig_b2)
    ss = math.sqrt(sig_s2)
    sm = math.sqrt(sig_m2)
    n_int = omega.shape[0]
    nw = w.shape[0]
    w2 = 0.0
    for jj in range(nw):
        w2 += w[jj] * w[jj]
    R = np.empty((3, 3))
    D = np.empty((3, 3))
    Hh = np.empty((3, 3))
    T2 = np.empty((3, 3))
    for i in range(centre.shape[0]):
        for a in range(3):
            for b in range(3):
                M[i, a, b] = 0.0
        rot[i] = 0.0
        vn = 0.0
        wx = 0.0
        wy = 0.0
        wz = 0.0
        sxx = 0.0
        syy = 0.0
        sxy = 0.0
        sxz = 0.0
        syz = 0.0
        # forward half: R(t) from the shot onwards; backward: from the shot back
        for half in range(2):
            for a in range(3):
                for b in range(3):
                    R[a, b] = 1.0 if a == b else 0.0
            if half == 0:
                js = range(-first, nw)
            else:
                js = range(-first - 1, -1, -1)
            for jj in js:
                j = centre[i] + first + jj
                j = min(max(j, 0), n_int - 1)
                ox = omega[j, 0]
                oy = omega[j, 1]
                oz = omega[j, 2]
                dts = 1.0 if half == 0 else -1.0
                # the axis at the interval's midpoint: R exp(+-omega dt/2) e_z
                _rodrigues_into(0.5 * dts * ox * dt, 0.5 * dts * oy * dt,
                                0.5 * dts * oz * dt, Hh)  # fmt: skip
                for a in range(3):
                    for b in range(3):
                        T2[a, b] = R[a, 0] * Hh[0, b] + R[a, 1] * Hh[1, b] + R[a, 2] * Hh[2, b]
                kx = T2[0, 2]
                ky = T2[1, 2]
                kz = T2[2, 2]
                wt = w[jj]
                M[i, 0, 0] += wt * kx * kx
                M[i, 0, 1] += wt * kx * ky
                M[i, 0, 2] += wt * kx * kz
                M[i, 1, 1] += wt * ky * ky
                M[i, 1, 2] += wt * ky * kz
                M[i, 2, 2] += wt * kz * kz
                perp = ox * ox + oy * oy
                rot[i] += wt * perp
                vn += wt * wt * perp
                wx += wt * ox
                wy += wt * oy
                wz += wt * oz
                sxx += wt * ox * ox
                syy += wt * oy * oy
                sxy += wt * ox * oy
                sxz += wt * ox * oz
                syz += wt * oy * oz
                _turn_into(R, dts * ox * dt, dts * oy * dt, dts * oz * dt, D, T2)
        M[i, 1, 0] = M[i, 0, 1]
        M[i, 2, 0] = M[i, 0, 2]
        M[i, 2, 1] = M[i, 1, 2]
        # the rotation term's error from the rate errors d_omega = b + A omega + n:
        # sum w 2 (w_x d_x + w_y d_y); the white noise's part, its own square's bias 2 sig_n2
        # (two axes: removed) and spread 2 sig_n2^2 sum w^2 per axis
        rot[i] -= 2.0 * sig_n2
        var[i] = 4.0 * (sig_n2 * vn + sig_n2 * sig_n2 * w2)
        # the static part: 2 (b_x wx + b_y wy) + 2 sum_l (A_xl S_xl + A_yl S_yl)
        H[i, 0] = 2.0 * sb * wx
        H[i, 1] = 2.0 * sb * wy
        H[i, 2] = 2.0 * ss * sxx
        H[i, 3] = 2.0 * ss * syy
        H[i, 4] = 2.0 * sm * sxy
        H[i, 5] = 2.0 * sm * sxz
        H[i, 6] = 2.0 * sm * sxy
        H[i, 7] = 2.0 * sm * syz


def strapdown_moments(
    omega_ib_b: np.ndarray,
    dt: float,
    t_shot: np.ndarray,
    T: float,
    ins=None,
) -> AxisMoments:
    """Axis moments of a strapdown gradiometer (axis = body z) from body rates over each shot.

    Parameters
    ----------
    omega_ib_b : ndarray, shape (n, 3)
        Angular rate over each IMU interval (interval ``j`` covers ``[j dt, (j+1) dt]``), body
        frame, rad/s: the truth's (simulation) or the gyros' (estimators).
    dt : float
        IMU interval, s.
    t_shot : ndarray, shape (m,)
        Shot times (the middle pulse), s, multiples of ``dt``.
    T : float
        Pulse separation, s.
    ins : gravfg.config.Ins, optional
        The gyros' error model (Table 1): gives :attr:`AxisMoments.rotation_var`; None (the
        truth): zero.

    Returns
    -------
    AxisMoments
        ``frame = "body"``: the body frame at each shot's time.
    """
    omega = np.ascontiguousarray(omega_ib_b, dtype=np.float64)
    if omega.ndim != 2 or omega.shape[1] != 3 or omega.shape[0] == 0:
        raise ValueError(f"omega_ib_b: expected shape (n, 3), got {omega.shape}")
    t = np.asarray(t_shot, dtype=np.float64)
    centre = np.rint(t / dt).astype(np.int64)
    if t.size and np.max(np.abs(centre * dt - t)) > 1e-6 * dt:
        raise ValueError("t_shot: shot times must fall on IMU samples (multiples of dt)")
    first, w = pulse_weights(T, dt)
    if ins is None:
        sig = (0.0, 0.0, 0.0, 0.0)
    else:
        sig = (
            (ins.gyro_noise_urad_s_rthz * 1e-6) ** 2 / dt,
            (ins.gyro_bias_urad_s * 1e-6) ** 2,
            (ins.gyro_scale_ppm * 1e-6) ** 2,
            (ins.gyro_nonorthogonality_urad * 1e-6) ** 2,
        )
    m = t.size
    M = np.empty((m, 3, 3))
    rot = np.empty(m)
    var = np.empty(m)
    H = np.empty((m, 8))
    _window_kernel(omega, float(dt), centre, first, w, *sig, M, rot, var, H)
    marginal = var + np.einsum("ij,ij->i", H, H)
    # the static errors are the flight's: shots that turn alike share them, and as white noise
    # they would be averaged away; each shot carries the covariance it shares with its
    # neighbours within STATIC_CORRELATION_S (the equivalent white noise of a correlated
    # error, as the map's stated error is carried)
    static = np.zeros(m)
    if ins is not None and m:
        k = int(round(STATIC_CORRELATION_S / (np.median(np.diff(t)) if m > 1 else 1.0)))
        # sum over |d| <= k of H_j . H_(j+d) = H_j . (window sum of H), by a running sum
        c = np.vstack([np.zeros((1, 8)), np.cumsum(H, axis=0)])
        j = np.arange(m)
        window = c[np.minimum(j + k + 1, m)] - c[np.maximum(j - k, 0)]
        static = np.maximum(np.einsum("ij,ij->i", H, window), np.einsum("ij,ij->i", H, H))
    return AxisMoments(M=M, frame="body", rotation=rot, rotation_var=var + static,
                       rotation_var_shot=marginal)  # fmt: skip


def level_rate_term(lla: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """``|omega_in x e_D|^2``: the rotation term of a locally level axis, s^-2, shape (m,).

    ``omega_in = omega_ie + omega_en`` (Earth and transport rates, NED) at each position and
    velocity.
    """
    lla = np.asarray(lla, float)
    v = np.asarray(v_n, float)
    w = earth.earth_rate_n(lla[:, 0]) + earth.transport_rate_n(lla, v)
    return w[:, 0] ** 2 + w[:, 1] ** 2


def gimballed_truth_moments(
    lla: np.ndarray, v_n: np.ndarray, tilt_rms: float, tau_s: float, dt_shot: float, rng
) -> tuple[AxisMoments, np.ndarray]:
    """The truth's axis on a gimbal: a residual tilt drawn per shot (first-order Gauss-Markov).

    The tilt's north and east components are independent, stationary, of standard deviation
    ``tilt_rms / sqrt(2)`` each, with correlation ``exp(-dt_shot / tau_s)`` from one shot to
    the next (drawn from ``rng`` only when ``tilt_rms > 0``); the axis is held through each
    shot (the tilt's change within 2T is left out). The rotation term is the level frame's.

    Returns
    -------
    AxisMoments
        ``frame = "nav"``, ``M = k k'``.
    tilt : ndarray, shape (m, 2)
        The drawn tilt (north and east components of ``k``), rad.
    """
    m = np.asarray(lla).shape[0]
    tilt = np.zeros((m, 2))
    if tilt_rms > 0 and m:
        s = tilt_rms / math.sqrt(2.0)
        rho = math.exp(-dt_shot / tau_s)
        z = rng.standard_normal((m, 2))
        tilt[0] = s * z[0]
        q = s * math.sqrt(1.0 - rho * rho)
        for i in range(1, m):
            tilt[i] = rho * tilt[i - 1] + q * z[i]
    k = np.empty((m, 3))
    k[:, :2] = tilt
    k[:, 2] = np.sqrt(1.0 - np.sum(tilt**2, axis=1))
    M = k[:, :, None] * k[:, None, :]
    lla = np.asarray(lla, float)
    w = earth.earth_rate_n(lla[:, 0]) + earth.transport_rate_n(lla, np.asarray(v_n, float))
    rot = np.sum(np.cross(w, k) ** 2, axis=1)
    return AxisMoments(M=M, frame="nav", rotation=rot, rotation_var=np.zeros(m)), tilt


def gimballed_model_moments(m: int, tilt_rms: float, tau_s: float, dt_shot: float) -> AxisMoments:
    """What an estimator expects of ``m`` shots of a gimballed axis with residual tilt (rad).

    ``M = E[k k'] = diag(s^2, s^2, 1 - 2 s^2)``, ``s^2 = tilt_rms^2 / 2``; the tilt's variance by
    :func:`tilt_variance` with the equivalent-white inflation ``(1 + rho^2) / (1 - rho^2)``,
    ``rho = exp(-dt_shot / tau_s)`` (the correlation of a Gauss-Markov tilt's square). The
    rotation term of a NED axis is the level frame's at the state the shot is predicted from
    (:func:`level_rate_term`; :func:`axis_field`, :meth:`ShotAxes.at`): ``rotation`` is zero.
    """
    s2 = 0.5 * tilt_rms**2
    M = np.zeros((m, 3, 3))
    M[:, 0, 0] = M[:, 1, 1] = s2
    M[:, 2, 2] = 1.0 - 2.0 * s2
    rho2 = math.exp(-2.0 * dt_shot / tau_s)
    white = (1.0 + rho2) / (1.0 - rho2) if rho2 < 1.0 else 1.0
    return AxisMoments(M=M, frame="nav", rotation=np.zeros(m), rotation_var=np.zeros(m),
                       tilt_rms=float(tilt_rms), tilt_white=float(white))  # fmt: skip


def tilt_variance(tensor_n: np.ndarray, moments: AxisMoments) -> np.ndarray:
    """Variance of ``k' Gamma k`` about its mean from an unknown residual tilt, s^-4.

    With tilt components ``a_N, a_E ~ N(0, s^2)``, ``s^2 = tilt^2 / 2``, to second order:
    ``2 s^4 ((G_NN - G_DD)^2 + (G_EE - G_DD)^2) + 4 s^2 (G_ND^2 + G_ED^2) + 4 s^4 G_NE^2``, times
    the equivalent-white inflation.
    """
    s2 = 0.5 * moments.tilt_rms**2
    if s2 == 0.0:
        return np.zeros(tensor_n.shape[0])
    G = tensor_n
    v = (
        2.0 * s2 * s2 * ((G[:, 0, 0] - G[:, 2, 2]) ** 2 + (G[:, 1, 1] - G[:, 2, 2]) ** 2)
        + 4.0 * s2 * (G[:, 0, 2] ** 2 + G[:, 1, 2] ** 2)
        + 4.0 * s2 * s2 * G[:, 0, 1] ** 2
    )
    return v * moments.tilt_white


def earth_rate_tensor_n(lat: np.ndarray) -> np.ndarray:
    """``Omega_ie^2 = w w' - |w|^2 I`` in NED at ``lat`` (rad): gravitation minus gravity, s^-2."""
    w = earth.earth_rate_n(np.asarray(lat, float))
    w = np.atleast_2d(w)
    out = w[:, :, None] * w[:, None, :]
    out[:, [0, 1, 2], [0, 1, 2]] -= earth.OMEGA_E**2
    return out


def tensor_source(database):
    """The object that serves ``disturbance_tensor`` behind ``database`` (a wrapper's base)."""
    seen = 0
    db = database
    while not (hasattr(db, "disturbance_tensor") and callable(db.disturbance_tensor)):
        # a wrapper (a truth field, the statistically linearised map) holds its map
        nxt = db.base if hasattr(db, "base") else db.database if hasattr(db, "database") else None
        if nxt is None or seen > 4:
            raise ValueError(
                f"{database!r} serves no disturbance tensor: a moving-platform gradiometer "
                "needs a GravityDatabase whose grid stores the disturbance vector"
            )
        db = nxt
        seen += 1
    return db


def tensor_parts(database, lat, lon, h, strict: bool = False) -> np.ndarray:
    """The gravitational tensor without its ``dg_z/dz`` part: ``G_t``, NED, s^-2, (..., 3, 3).

    The whole tensor the axis projects is ``G = G_t + dgz_dz diag(-1/2, -1/2, 1)``
    (:func:`full_tensor`) with ``dgz_dz`` the database's own vertical gradient (its highest
    layer's, as :meth:`evaluate` serves it) and ``G_t`` the rest: the normal tensor plus the
    disturbance tensor of the vector-carrying layer, its ``DD`` moved half to ``NN`` and half to
    ``EE``, plus ``Omega_ie^2`` (gravitation minus gravity). So ``G``'s ``DD`` is the served
    ``dg_z/dz`` (plus ``Omega_ie^2``'s), its trace that of ``Omega_ie^2``, and the difference
    between the layer's ``dg_z/dz`` and the vector layer's is split evenly between ``NN`` and
    ``EE``. ``G_t`` is smooth (no terrain layer in it): the smoother's factors differentiate
    it numerically and ``dgz_dz`` analytically. NaN where no vector layer serves a point.
    """
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    h = np.broadcast_to(np.asarray(h, float), lat.shape)
    G = earth.normal_tensor_n(lat, h) + tensor_source(database).disturbance_tensor(
        lat, lon, h, strict=strict
    )
    half = 0.5 * G[..., 2, 2]
    G[..., 0, 0] += half
    G[..., 1, 1] += half
    G[..., 2, 2] = 0.0
    return G + earth_rate_tensor_n(lat.ravel()).reshape(G.shape)


_DGZ_SPLIT = np.diag([-0.5, -0.5, 1.0])


def full_tensor(G_t: np.ndarray, dgz_dz) -> np.ndarray:
    """``G_t + dgz_dz diag(-1/2, -1/2, 1)``: the gravitational tensor the axis projects."""
    return G_t + np.asarray(dgz_dz, float)[..., None, None] * _DGZ_SPLIT


def dgz_weight(M_n: np.ndarray) -> np.ndarray:
    """``<diag(-1/2, -1/2, 1), M_n>``: how much of ``dg_z/dz`` the axis sees (1 when vertical)."""
    return M_n[..., 2, 2] - 0.5 * (M_n[..., 0, 0] + M_n[..., 1, 1])


def project(M_b: np.ndarray, C_nb: np.ndarray) -> np.ndarray:
    """``C_nb M_b C_nb'``: body-frame axis moments in NED, (m, 3, 3)."""
    return np.einsum("mij,mjk,mlk->mil", C_nb, M_b, C_nb, optimize=False)


def effective_gradient(G_t: np.ndarray, dgz_dz, M_n: np.ndarray, rotation) -> np.ndarray:
    """``Gamma_eff = dgz_dz <diag(-1/2, -1/2, 1), M_n> + <G_t, M_n> + rotation``, s^-2.

    What the phase scale multiplies (module notes); ``G_t`` from :func:`tensor_parts`,
    ``M_n`` the axis moments in NED (broadcast against ``G_t``).
    """
    return (np.asarray(dgz_dz, float) * dgz_weight(M_n) + np.einsum("...ij,...ij->...", G_t, M_n)
            + rotation)  # fmt: skip


def attitude_jacobian(G_b: np.ndarray, M_b: np.ndarray) -> np.ndarray:
    """``d <G, R M_b R'> / d w`` for ``R' = R Exp(w)``, with ``G_b = R' G R``; shape (m, 3).

    ``d(R M R') = R ([w] M - M [w]) R'``, so the derivative is ``tr([w] B)`` with ``B = M G_b -
    G_b M`` (antisymmetric): ``(B_12 - B_21, B_20 - B_02, B_01 - B_10)`` (0-based).
    """
    B = np.einsum("mij,mjk->mik", M_b, G_b) - np.einsum("mij,mjk->mik", G_b, M_b)
    return np.stack([B[:, 1, 2] - B[:, 2, 1], B[:, 2, 0] - B[:, 0, 2], B[:, 0, 1] - B[:, 1, 0]],
                    axis=1)  # fmt: skip


@njit(cache=True)
def _increments_kernel(omega, dt, k_from, k_to, out):
    """Body rotation from sample ``k_from[i]`` to ``k_to[i]`` (>=) by the interval rates."""
    D = np.empty((3, 3))
    T = np.empty((3, 3))
    for i in range(k_from.shape[0]):
        R = out[i]
        for a in range(3):
            for b in range(3):
                R[a, b] = 1.0 if a == b else 0.0
        for j in range(k_from[i], k_to[i]):
            _turn_into(R, omega[j, 0] * dt, omega[j, 1] * dt, omega[j, 2] * dt, D, T)


def body_increments(omega_ib_b: np.ndarray, dt: float, t_from, t_to) -> np.ndarray:
    """Rotation of the body from ``t_from`` to ``t_to`` (s, on IMU samples) by its rates, (m, 3, 3).

    ``C_b(from) b(to)``: the product of ``Exp(omega_j dt)`` over the intervals between (the
    strapdown's attitude update without the frame's rotation).
    """
    k0 = np.rint(np.asarray(t_from, float) / dt).astype(np.int64)
    k1 = np.rint(np.asarray(t_to, float) / dt).astype(np.int64)
    if np.any(k1 < k0):
        raise ValueError("body_increments: t_to must not precede t_from")
    k1 = np.minimum(k1, omega_ib_b.shape[0])
    out = np.empty((k0.size, 3, 3))
    _increments_kernel(np.ascontiguousarray(omega_ib_b, dtype=np.float64), float(dt), k0, k1, out)
    return out


def earth_turn(tau) -> np.ndarray:
    """``Rz(-omega_ie tau)``: how ECEF turns a body's attitude over ``tau`` s, (m, 3, 3).

    A body that does not rotate in inertial space has ``C_eb(t + tau) = Rz(-omega_ie tau)
    C_eb(t)``; with its gyro increments ``dC``, ``C_eb(t + tau) = Rz(-omega_ie tau) C_eb(t) dC``.
    """
    a = -earth.OMEGA_E * np.asarray(tau, float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def relative_to(moments: AxisMoments, dC: np.ndarray) -> AxisMoments:
    """Body moments re-expressed in an earlier body frame: ``dC M dC'`` (``dC`` = C_b(ref) b)."""
    if moments.frame != "body":
        return moments
    return dataclasses.replace(moments, M=project(moments.M, dC))


@njit(cache=True)
def _cloud_terms(lat, h, M, s2, Mw):
    """:meth:`ShotAxes.candidates`' terms at the INS point (``Mw`` written in place).

    Returns ``a`` (without the rotation term), ``w`` and the tilt variance (before its white
    inflation), as :func:`tilt_variance` with the normal tensor.
    """
    N = np.empty((3, 3))
    _normal_tensor_kernel(lat, h, N)
    n_dd = N[2, 2]  # the normal dg_z/dz (the database's dgz_dz holds it): not Omega_ie^2's
    wn, we, wd = earth_rate_n_kernel(lat)
    w_ie = (wn, we, wd)
    for i in range(3):
        for k in range(3):
            N[i, k] += w_ie[i] * w_ie[k]  # + Omega_ie^2 = w w' - |w|^2 I
        N[i, i] -= OMEGA_E * OMEGA_E
    w = M[2, 2] - 0.5 * (M[0, 0] + M[1, 1])
    a = 0.0
    for i in range(3):
        for k in range(3):
            a += N[i, k] * M[i, k]
            Mw[i, k] = M[i, k]
    a -= n_dd * w
    Mw[2, 2] -= w
    var = 0.0
    if s2 > 0.0:
        var = 2.0 * s2 * s2 * ((N[0, 0] - N[2, 2]) ** 2 + (N[1, 1] - N[2, 2]) ** 2)
        var += 4.0 * s2 * (N[0, 2] ** 2 + N[1, 2] ** 2) + 4.0 * s2 * s2 * N[0, 1] ** 2
    return a, w, var


class ShotAxes:
    """An estimator's view of its gradiometer's axis, shot by shot, from its own sensors.

    Built once per flight from the sensor data (never the truth): for a strapdown mount the
    axis moments and rotation term of every shot from the gyros (:func:`strapdown_moments`,
    with Table 1's gyro errors as variance); for a gimballed mount the expected moments of its
    residual tilt (:func:`gimballed_model_moments`), the rotation term from the INS state at
    the shot. :meth:`at` gives the moments in NED for an INS state.

    Parameters
    ----------
    scenario : Scenario
        ``[gradiometer]`` (mount, pulse separation, tilt) and ``[ins]`` (gyro errors).
    data : SensorData
        The flight's IMU and shots.
    """

    def __init__(self, scenario, data) -> None:
        g = scenario.gradiometer
        self.mount = g.mount
        if self.mount not in ("gimballed", "strapdown"):
            raise ValueError(f"ShotAxes: mount = {g.mount!r} has no moving axis")
        t = np.asarray(data.shots.t, float)
        self.t = t
        if self.mount == "strapdown":
            self.moments = strapdown_moments(data.omega_ib_b, data.dt, t, g.pulse_separation_s,
                                             scenario.ins)  # fmt: skip
        else:
            tilt = math.radians(g.tilt_deg)
            self.moments = gimballed_model_moments(t.size, tilt, g.tilt_tau_s, 1.0 / g.rate_hz)

    def at(self, j: int, x: np.ndarray) -> tuple[np.ndarray, float, float]:
        """``(M_n (3, 3), rotation, rotation_var)`` of shot ``j`` for the packed INS state ``x``."""
        m = self.moments
        if self.mount == "strapdown":
            C = np.asarray(x[6:15], float).reshape(3, 3)
            return C @ m.M[j] @ C.T, float(m.rotation[j]), float(m.rotation_var[j])
        lat, h = float(x[0]), float(x[2])
        en, ee, _ = earth_rate_n_kernel(lat)
        tn, te, _ = transport_rate_n_kernel(lat, h, float(x[3]), float(x[4]))
        return m.M[j], (en + tn) ** 2 + (ee + te) ** 2, 0.0

    def candidates(self, j: int, x: np.ndarray):
        """Shot ``j``'s prediction for a cloud of candidates near the INS state ``x``.

        ``Gamma_eff(c) = a + w dgz_dz(c) + <T(c), M_n> - w T_DD(c)`` for a candidate ``c`` with
        the database's ``dg_z/dz`` and disturbance tensor ``T`` there (:func:`effective_gradient`
        rearranged, ``w`` = :func:`dgz_weight`). The normal tensor and the Earth rate are taken
        at ``x``: over a cloud 10 km wide they change by 0.01 E. The variance (gyros, tilt) is
        the normal field's, the same for every candidate (the disturbance's few E change the
        tilt's 4,600 E contrast by 0.1 %).

        Returns
        -------
        a : float
            s^-2.
        Mw : ndarray, shape (3, 3)
            ``M_n - w e_D e_D'``: ``<T, Mw> = <T, M_n> - w T_DD``
            (:meth:`gravfg.maps.GravityDatabase.disturbance_projection`).
        w : float
        var : float
            s^-4.
        """
        M_n, rot, rot_var = self.at(j, x)
        s2 = 0.5 * self.moments.tilt_rms**2
        Mw = np.empty((3, 3))
        a, w, var_t = _cloud_terms(float(x[0]), float(x[2]), M_n, s2, Mw)
        return a + rot, Mw, w, rot_var + var_t * self.moments.tilt_white

    def shot_variance(self, j: int, x: np.ndarray) -> float:
        """Shot ``j``'s own variance of ``Gamma_eff`` (s^-4), without the shared part.

        :meth:`candidates`' variance less its equivalent-white inflations: the rotation term's
        marginal variance (:attr:`AxisMoments.rotation_var_shot`: the gyros' white noise and
        the static errors' own spread, not the covariance shared with the neighbours) plus the
        tilt's variance at one shot (before its correlation's inflation). It is the spread of
        one shot's prediction error, which the likelihood marginalises; the rest is the
        information bookkeeping of errors shared between shots.
        """
        m = self.moments
        var = 0.0
        if self.mount == "strapdown":
            own = m.rotation_var if m.rotation_var_shot is None else m.rotation_var_shot
            var = float(own[j])
        s2 = 0.5 * m.tilt_rms**2
        if s2 > 0.0:
            M_n, _, _ = self.at(j, x)
            _, _, var_t = _cloud_terms(float(x[0]), float(x[2]), M_n, s2, np.empty((3, 3)))
            var += var_t
        return var

    def variance(self, G_full: np.ndarray, j: int, rotation_var: float) -> np.ndarray:
        """Variance of the predicted ``Gamma_eff`` (s^-4) per candidate tensor ``G_full``."""
        m = self.moments
        if m.tilt_rms > 0.0:
            return rotation_var + tilt_variance(G_full.reshape(-1, 3, 3), m)
        return np.full(G_full.reshape(-1, 3, 3).shape[0], rotation_var)


def estimator_axes(scenario, data, platform: str) -> ShotAxes | None:
    """The estimator's :class:`ShotAxes`, or None when it predicts the ideal ``dg_z/dz``.

    None for the ideal mount and for ``platform = "ignore"`` (the ablation).
    """
    if platform not in PLATFORM_MODELS:
        raise ValueError(f"platform = {platform!r}: expected one of {list(PLATFORM_MODELS)}")
    if scenario.gradiometer.mount == "ideal" or platform == "ignore" or data.shots is None:
        return None
    return ShotAxes(scenario, data)


#: Half step of the central differences of the tensor's smooth part (``G_t``), m: its shortest
#: wavelength on the EGM2008 grid is ~9 km, so the truncation (h^2/6 |G_t'''|) is below 1e-4
#: of the derivative; rounding ~1e-20 s^-2 over 100 m, far below.
TENSOR_STEP_M = 50.0


@dataclass(frozen=True)
class AxisField:
    """The field on a moving axis at m points: ``Gamma_eff`` and what the factors need of it.

    Attributes
    ----------
    g_eff : ndarray, (m,)
        ``Gamma_eff``, s^-2 (0 where ``ok`` is False).
    ok : ndarray of bool, (m,)
        Served by the database (value and tensor).
    wdd : ndarray, (m,)
        The axis's share of ``dg_z/dz`` (:func:`dgz_weight`).
    variance : ndarray, (m,)
        Variance of ``g_eff`` from the axis's own errors (gyros, tilt), s^-4.
    d_north, d_east : ndarray or None
        ``d g_eff`` per metre north and east (the vertical neglected), with the attitude held
        in ECEF for a body axis; None without the gradient.
    d_attitude : ndarray, (m, 3), or None
        ``d g_eff / d w`` for the attitude ``C_eb Exp(w)`` (zero for a NED axis).
    """

    g_eff: np.ndarray
    ok: np.ndarray
    wdd: np.ndarray
    variance: np.ndarray
    d_north: np.ndarray | None = None
    d_east: np.ndarray | None = None
    d_attitude: np.ndarray | None = None


def axis_field(
    database,
    lat,
    lon,
    h,
    moments: AxisMoments,
    C_eb=None,
    tau=None,
    v_e=None,
    dgz_offset=None,
    gradient: bool = True,
    strict: bool = False,
) -> AxisField:
    """``Gamma_eff`` of a moving axis at geodetic points, with its derivatives.

    ``dg_z/dz`` (and its horizontal slope) is the database's own (its highest layer's), the
    rest of the tensor (:func:`tensor_parts`) is differenced over ``TENSOR_STEP_M`` either
    side. A body-frame ``moments.M`` (strapdown; in the body frame of a keyframe ``tau`` s
    before the shot, default 0) is turned by that keyframe's attitude ``C_eb`` (m, 3, 3) and
    by the Earth's rotation over ``tau``, ``C_nb = C_ne Rz(-omega_ie tau) C_eb``; a NED one
    (gimballed) takes its rotation term from the ECEF velocity ``v_e`` (m, 3).
    ``dgz_offset`` (s^-2) is added to ``dg_z/dz`` (a map-error state).
    """
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    m = lat.size
    mv = database.evaluate(lat, lon, h, gradient=gradient, strict=strict)
    dgz = np.asarray(mv.dgz_dz, dtype=np.float64)
    G_t = tensor_parts(database, lat, lon, h, strict=strict)
    ok = np.isfinite(dgz) & np.all(np.isfinite(G_t), axis=(1, 2))
    dgz = np.where(ok, dgz, 0.0)
    G_t = np.where(ok[:, None, None], G_t, 0.0)
    if dgz_offset is not None:
        dgz = dgz + dgz_offset
    C_en = earth.C_en(lat, lon)
    tau = np.zeros(m) if tau is None else np.asarray(tau, dtype=np.float64)
    if moments.frame == "body":
        C_eb_shot = earth_turn(tau) @ np.asarray(C_eb, dtype=np.float64)
        C_nb = np.swapaxes(C_en, 1, 2) @ C_eb_shot
        M_n = project(moments.M, C_nb)
        rotation = moments.rotation
    else:
        C_nb = None
        M_n = moments.M
        v_n = np.einsum("mji,mj->mi", C_en, np.asarray(v_e, dtype=np.float64))
        rotation = level_rate_term(np.stack([lat, lon, h], axis=1), v_n)
    g_eff = np.where(ok, effective_gradient(G_t, dgz, M_n, rotation), 0.0)
    G = full_tensor(G_t, dgz)
    var = moments.rotation_var + (tilt_variance(G, moments) if moments.tilt_rms else 0.0)
    wdd = dgz_weight(M_n)
    if not gradient:
        return AxisField(g_eff, ok, wdd, np.where(ok, var, 0.0))
    r_n, r_e = earth.radii(lat)
    dlat = TENSOR_STEP_M / (r_n + h)
    dlon = TENSOR_STEP_M / ((r_e + h) * np.cos(lat))
    lat2 = np.concatenate([lat + dlat, lat - dlat, lat, lat])
    lon2 = np.concatenate([lon, lon, lon + dlon, lon - dlon])
    h2 = np.concatenate([h, h, h, h])
    Gs = np.nan_to_num(tensor_parts(database, lat2, lon2, h2, strict=False))
    if C_nb is None:  # the axis follows the local frame: only the field moves
        proj = np.einsum("kmij,mij->km", Gs.reshape(4, -1, 3, 3), M_n)
    else:
        # an attitude held in ECEF tilts against the local vertical as the point moves (1/R
        # rad per m): the axis's NED moments are re-taken at each displaced point
        C_ne2 = np.swapaxes(earth.C_en(lat2, lon2), 1, 2)
        M_n2 = project(np.tile(moments.M, (4, 1, 1)), C_ne2 @ np.tile(C_eb_shot, (4, 1, 1)))
        proj = (np.einsum("mij,mij->m", Gs, M_n2)
                + np.tile(dgz, 4) * dgz_weight(M_n2)).reshape(4, -1)  # fmt: skip
    step2 = 2.0 * TENSOR_STEP_M
    d_n = wdd * np.asarray(mv.d_north, dtype=np.float64) + (proj[0] - proj[1]) / step2
    d_e = wdd * np.asarray(mv.d_east, dtype=np.float64) + (proj[2] - proj[3]) / step2
    d_n = np.where(ok, np.nan_to_num(d_n), 0.0)
    d_e = np.where(ok, np.nan_to_num(d_e), 0.0)
    if C_nb is None:
        d_att = np.zeros((m, 3))
    else:
        G_b = np.swapaxes(C_nb, 1, 2) @ G @ C_nb
        d_att = np.where(ok[:, None], attitude_jacobian(G_b, moments.M), 0.0)
    return AxisField(g_eff, ok, wdd, np.where(ok, var, 0.0), d_n, d_e, d_att)
