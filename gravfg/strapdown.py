"""Strapdown INS: local-navigation-frame (NED) mechanization after Groves (2013), chapter 5.

The state is packed into one float array ``x`` of 15 numbers so compiled loops can carry it:
``(lat, lon, h, v_N, v_E, v_D, C_nb[0,0], C_nb[0,1], ..., C_nb[2,2])`` (rad, rad, m, m/s, -).

One step over an IMU interval dt with interval-mean rate ``omega_ib_b`` and specific force
``f_ib_b`` (both body frame):

1. attitude, with Earth and transport rate:
   ``C_nb+ = exp(-[omega_in_n dt]) C_nb exp([omega_ib_b dt])``;
2. specific force to NED at mid-interval:
   ``f_n = exp(-[omega_in_n dt / 2]) C_nb exp([omega_ib_b dt / 2]) f_ib_b``;
3. velocity with gravity and Coriolis:
   ``v+ = v + (f_n + g_n - (2 omega_ie_n + omega_en_n) x v) dt``;
4. position by the trapezoidal rule on the curvilinear rates (Groves eq. 5.56).

Rates, gravity and Coriolis are taken at the start of the interval. The vertical channel is held
by the altimeter through a critically damped second-order loop with time constant tau: after each
altimeter reading (interval T_a), ``h -= (2 T_a / tau) dh`` and ``v_D += (T_a / tau^2) dh``
with ``dh = h - h_alt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg import earth
from gravfg.earth.rotations import _matmul_into, _rodrigues_into

STATE_SIZE = 15


@njit(cache=True)
def gravity_and_rates(lat, h, v_n, v_e):
    """Gravity g_n, Earth rate omega_ie_n and transport rate omega_en_n (NED) at a state."""
    gn, ge, gd = earth.gravity_n_kernel(lat, h)
    a, b, c = earth.earth_rate_n_kernel(lat)
    p, q, r = earth.transport_rate_n_kernel(lat, h, v_n, v_e)
    return np.array([gn, ge, gd]), np.array([a, b, c]), np.array([p, q, r])


@njit(cache=True)
def _step(x, f_b, w_b, dt, work):
    """One mechanization step, in place on the packed state ``x``; ``work`` is (4, 3, 3) scratch."""
    lat, lon, h = x[0], x[1], x[2]
    vn, ve, vd = x[3], x[4], x[5]
    C = x[6:15].reshape(3, 3)
    gn, ge, gd = earth.gravity_n_kernel(lat, h)
    wie_n, wie_e, wie_d = earth.earth_rate_n_kernel(lat)
    wen_n, wen_e, wen_d = earth.transport_rate_n_kernel(lat, h, vn, ve)
    R_nav, R_body, T, R_half = work[0], work[1], work[2], work[3]
    _rodrigues_into(-(wie_n + wen_n) * dt, -(wie_e + wen_e) * dt, -(wie_d + wen_d) * dt, R_nav)
    ax, ay, az = w_b[0] * dt, w_b[1] * dt, w_b[2] * dt
    _rodrigues_into(ax, ay, az, R_body)
    _rodrigues_into(0.5 * ax, 0.5 * ay, 0.5 * az, R_half)
    # specific force at mid-interval, to NED, with the attitude at the start of the interval
    fx = R_half[0, 0] * f_b[0] + R_half[0, 1] * f_b[1] + R_half[0, 2] * f_b[2]
    fy = R_half[1, 0] * f_b[0] + R_half[1, 1] * f_b[1] + R_half[1, 2] * f_b[2]
    fz = R_half[2, 0] * f_b[0] + R_half[2, 1] * f_b[1] + R_half[2, 2] * f_b[2]
    fn0 = C[0, 0] * fx + C[0, 1] * fy + C[0, 2] * fz
    fe0 = C[1, 0] * fx + C[1, 1] * fy + C[1, 2] * fz
    fd0 = C[2, 0] * fx + C[2, 1] * fy + C[2, 2] * fz
    # ... and into the navigation frame at mid-interval (it turns with omega_in meanwhile)
    _rodrigues_into(
        -0.5 * (wie_n + wen_n) * dt,
        -0.5 * (wie_e + wen_e) * dt,
        -0.5 * (wie_d + wen_d) * dt,
        R_half,
    )
    fn = R_half[0, 0] * fn0 + R_half[0, 1] * fe0 + R_half[0, 2] * fd0
    fe = R_half[1, 0] * fn0 + R_half[1, 1] * fe0 + R_half[1, 2] * fd0
    fd = R_half[2, 0] * fn0 + R_half[2, 1] * fe0 + R_half[2, 2] * fd0
    # attitude: C+ = R_nav C R_body
    _matmul_into(C, R_body, T)
    _matmul_into(R_nav, T, C)  # C is a view into x: written in place
    # velocity: Coriolis (2 w_ie + w_en) x v
    on, oe, od = 2.0 * wie_n + wen_n, 2.0 * wie_e + wen_e, 2.0 * wie_d + wen_d
    vn_new = vn + (fn + gn - (oe * vd - od * ve)) * dt
    ve_new = ve + (fe + ge - (od * vn - on * vd)) * dt
    vd_new = vd + (fd + gd - (on * ve - oe * vn)) * dt
    h_new = h - 0.5 * dt * (vd + vd_new)
    r_n, r_e = earth.radii_kernel(lat)
    lat_new = lat + 0.5 * dt * (vn / (r_n + h) + vn_new / (r_n + h_new))
    _, r_e_new = earth.radii_kernel(lat_new)
    lon_new = lon + 0.5 * dt * (
        ve / ((r_e + h) * math.cos(lat)) + ve_new / ((r_e_new + h_new) * math.cos(lat_new))
    )
    x[0], x[1], x[2] = lat_new, lon_new, h_new
    x[3], x[4], x[5] = vn_new, ve_new, vd_new


@njit(cache=True)
def _propagate(x, f, w, dt, alt, steps_per_alt, k_h, k_v, out_every, out):
    n = f.shape[0]
    work = np.empty((4, 3, 3))
    j_alt = 0
    j_out = 0
    for i in range(n):
        _step(x, f[i], w[i], dt, work)
        if (i + 1) % steps_per_alt == 0:
            if j_alt < alt.size and not math.isnan(alt[j_alt]):
                dh = x[2] - alt[j_alt]
                x[2] -= k_h * dh
                x[5] += k_v * dh
            j_alt += 1
        if out_every > 0 and (i + 1) % out_every == 0:
            out[j_out] = x
            j_out += 1


@dataclass(frozen=True)
class AltimeterLoop:
    """Gains of the vertical-channel damping loop.

    Parameters
    ----------
    interval_s : float
        Time between altimeter readings T_a, s.
    time_constant_s : float
        Loop time constant tau, s (critically damped).
    """

    interval_s: float
    time_constant_s: float

    @property
    def k_h(self) -> float:
        """Height gain per reading, dimensionless."""
        return 2.0 * self.interval_s / self.time_constant_s

    @property
    def k_v(self) -> float:
        """Vertical-velocity gain per reading, 1/s."""
        return self.interval_s / self.time_constant_s**2


def propagate(
    x: np.ndarray,
    f_ib_b: np.ndarray,
    omega_ib_b: np.ndarray,
    dt: float,
    altitude: np.ndarray,
    steps_per_alt: int,
    loop: AltimeterLoop,
    out_every: int = 0,
) -> np.ndarray:
    """Integrate the INS over a block of IMU samples, in place.

    Parameters
    ----------
    x : ndarray, shape (15,)
        Packed state, updated in place.
    f_ib_b, omega_ib_b : ndarray, shape (n, 3)
        Measured specific force (m/s^2) and angular rate (rad/s), body frame.
    dt : float
        IMU interval, s.
    altitude : ndarray, shape (n // steps_per_alt,)
        Altimeter readings taken after every ``steps_per_alt`` samples, m; NaN = no reading.
    steps_per_alt : int
        IMU samples per altimeter reading.
    loop : AltimeterLoop
        Vertical damping gains.
    out_every : int
        Record the state after every ``out_every`` samples (0: record nothing).

    Returns
    -------
    ndarray, shape (n // out_every, 15)
        Recorded states (empty when ``out_every`` is 0).

    Raises
    ------
    ValueError
        If ``x`` is not a float64 array of shape (15,) (it is updated in place), the samples
        are not two arrays of one shape (n, 3), or ``steps_per_alt`` is not positive.
    """
    f = np.ascontiguousarray(f_ib_b, dtype=np.float64)
    w = np.ascontiguousarray(omega_ib_b, dtype=np.float64)
    # the compiled loop reads and writes unchecked: a wrong shape would touch foreign memory
    if not isinstance(x, np.ndarray) or x.shape != _STATE_SHAPE or x.dtype != np.float64:
        raise ValueError(
            f"propagate: x = {_describe(x)}: expected a float64 array of shape (15,), the "
            "packed state, updated in place"
        )
    if f.ndim != 2 or f.shape[1] != 3 or w.shape != f.shape:
        raise ValueError(
            f"propagate: f_ib_b {f.shape} and omega_ib_b {w.shape}: expected two arrays of "
            "one shape (n, 3)"
        )
    spa = int(steps_per_alt)
    if spa < 1:
        raise ValueError(f"propagate: steps_per_alt = {steps_per_alt!r}: expected >= 1")
    every = int(out_every)
    out = np.empty((f.shape[0] // every if every > 0 else 0, STATE_SIZE))
    _propagate(
        x, f, w, float(dt), np.ascontiguousarray(altitude, dtype=np.float64), spa, loop.k_h,
        loop.k_v, every, out,
    )  # fmt: skip
    return out


_STATE_SHAPE = (STATE_SIZE,)


def _describe(x) -> str:
    """A short description of a wrong state argument: its type, shape and dtype."""
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} and dtype {x.dtype}"
    return f"{type(x).__name__}"


def unpack(states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split packed states (..., 15) into lla (..., 3), v_n (..., 3) and C_nb (..., 3, 3)."""
    s = np.asarray(states)
    return s[..., 0:3], s[..., 3:6], s[..., 6:15].reshape(s.shape[:-1] + (3, 3))


def pack(lla: np.ndarray, v_n: np.ndarray, C_nb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`unpack`."""
    C = np.asarray(C_nb)
    return np.concatenate([lla, v_n, C.reshape(C.shape[:-2] + (9,))], axis=-1)
