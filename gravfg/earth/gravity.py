"""WGS84 normal gravity: NED gravity, ECEF gravitation, the vertical normal gradient and tensor.

The normal potential of the level ellipsoid expanded in zonal harmonics J2..J8 plus the
centrifugal potential (NIMA TR8350.2). Its magnitude on the ellipsoid matches Somigliana's
closed form (published: ``GAMMA_E`` at the equator, 9.8321849378 m/s^2 at the poles) to
1e-9 m/s^2; the north component at altitude (a few micro-g) is kept.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from gravfg.earth.geodesy import GM, OMEGA_E, A, B, lla_to_ecef_kernel

GAMMA_E = 9.7803253359  #: normal gravity at the equator, m/s^2 (published)
#: Even zonal coefficients J2..J8 of the WGS84 normal field (NIMA TR8350.2 table 3.x, unnormalised).
J_EVEN = (1.08262982131e-3, -2.37091120053e-6, 6.08346498882e-9, -1.42681087920e-11)


@njit(cache=True)
def _zonal_gravitation_kernel(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Gravitation (no centrifugal part) of the WGS84 normal field J2..J8 in ECEF, m/s^2."""
    r2 = x * x + y * y + z * z
    r = math.sqrt(r2)
    t = z / r  # sin of geocentric latitude
    # Legendre polynomials P0..P9 and derivatives dP/dt for t by recursion.
    p = np.empty(10)
    dp = np.empty(10)
    p[0] = 1.0
    p[1] = t
    dp[0] = 0.0
    dp[1] = 1.0
    for n in range(2, 10):
        p[n] = ((2 * n - 1) * t * p[n - 1] - (n - 1) * p[n - 2]) / n
        dp[n] = n * p[n - 1] + t * dp[n - 1]
    # U = GM/r (1 - sum J_n (a/r)^n P_n(t));  partials in r and t.
    s_r = 0.0
    s_t = 0.0
    q = 1.0
    a_r = A / r
    for k in range(4):
        n = 2 * (k + 1)
        q = a_r**n
        s_r += (n + 1) * J_EVEN[k] * q * p[n]
        s_t += J_EVEN[k] * q * dp[n]
    du_dr = -GM / r2 * (1.0 - s_r)
    du_dt = -GM / r * s_t
    # grad t = (e_z - t e_r) / r
    ex = x / r
    ey = y / r
    ez = z / r
    gx = du_dr * ex + du_dt * (0.0 - t * ex) / r
    gy = du_dr * ey + du_dt * (0.0 - t * ey) / r
    gz = du_dr * ez + du_dt * (1.0 - t * ez) / r
    return gx, gy, gz


@njit(cache=True)
def gravity_n_kernel(lat: float, h: float) -> tuple[float, float, float]:
    """Normal gravity vector (gravitation + centrifugal) in NED at (lat, h), m/s^2.

    Independent of longitude (the normal field is rotationally symmetric). The east component
    is zero; the north component (a few micro-g at altitude) is kept.
    """
    x, _, z = lla_to_ecef_kernel(lat, 0.0, h)
    gx, _, gz = _zonal_gravitation_kernel(x, 0.0, z)
    gx += OMEGA_E * OMEGA_E * x  # centrifugal, in the meridian plane (lon = 0, y = 0)
    s = math.sin(lat)
    c = math.cos(lat)
    # NED axes at lon = 0: north = (-s, 0, c), down = (-c, 0, -s)
    g_north = -s * gx + c * gz
    g_down = -c * gx - s * gz
    return g_north, 0.0, g_down


@njit(cache=True)
def gravitation_e_kernel(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Gravitation (without the centrifugal part) of the normal field at ECEF point, m/s^2."""
    return _zonal_gravitation_kernel(x, y, z)


@njit(cache=True)
def normal_gradient_kernel(lat: float, h: float) -> float:
    """Vertical gradient of normal gravity dg_z/dz (z down), s^-2; +3.088e-6 at the equator."""
    dh = 1.0
    _, _, gp = gravity_n_kernel(lat, h + dh)
    _, _, gm = gravity_n_kernel(lat, h - dh)
    # z points down: going down (h decreasing) gravity grows, so dg/dz = -(dg/dh) > 0.
    return (gm - gp) / (2.0 * dh)


def gravity_n(lat: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """Normal gravity vector in NED.

    Parameters
    ----------
    lat, h : array_like
        Geodetic latitude (rad) and height above the ellipsoid (m), broadcastable.

    Returns
    -------
    ndarray, shape (..., 3)
        (north, east, down) components, m/s^2.
    """
    lat_b, h_b = np.broadcast_arrays(np.asarray(lat, float), np.asarray(h, float))
    out = np.empty(lat_b.shape + (3,))
    flat_lat, flat_h, flat_out = lat_b.ravel(), h_b.ravel(), out.reshape(-1, 3)
    _fill_gravity(flat_lat, flat_h, flat_out)
    return out


@njit(cache=True)
def _fill_gravity(lat, h, out):
    for i in range(lat.size):
        out[i, 0], out[i, 1], out[i, 2] = gravity_n_kernel(lat[i], h[i])


def normal_gravity(lat: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """Magnitude of normal gravity, m/s^2, at latitude ``lat`` (rad) and height ``h`` (m)."""
    return np.linalg.norm(gravity_n(lat, h), axis=-1)


def normal_gradient(lat: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """Vertical gradient of normal gravity, dg_z/dz with z down, s^-2 (about 3.08e-6).

    Parameters
    ----------
    lat, h : array_like
        Geodetic latitude (rad) and height above the ellipsoid (m), broadcastable.
    """
    lat_b, h_b = np.broadcast_arrays(np.asarray(lat, float), np.asarray(h, float))
    out = np.empty(lat_b.shape)
    _fill_gradient(lat_b.ravel(), h_b.ravel(), out.reshape(-1))
    return out


@njit(cache=True)
def _fill_gradient(lat, h, out):
    for i in range(lat.size):
        out[i] = normal_gradient_kernel(lat[i], h[i])


def gravitation_e(r_e: np.ndarray) -> np.ndarray:
    """Gravitation of the normal field (no centrifugal term) at ECEF points.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    ndarray, shape (..., 3)
        Gravitational acceleration in ECEF, m/s^2.
    """
    r = np.asarray(r_e, float)
    flat = np.ascontiguousarray(r.reshape(-1, 3))
    out = np.empty_like(flat)
    _fill_gravitation(flat, out)
    return out.reshape(r.shape)


@njit(cache=True)
def _fill_gravitation(r, out):
    for i in range(r.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = gravitation_e_kernel(r[i, 0], r[i, 1], r[i, 2])


def normal_tensor_n(lat: np.ndarray | float, h: np.ndarray | float) -> np.ndarray:
    """Gradient tensor of normal gravity in NED, ``d(gamma_i)/dx_j``, s^-2, analytic.

    The Hessian of the same normal potential as :func:`gravity_n` (zonal J2..J8 of NIMA
    TR8350.2 plus the centrifugal ``omega^2 (x^2 + y^2) / 2``), differentiated in closed form
    and projected on the local geodetic frame at (lat, h): with ``U(r, t) = GM sum_n c_n
    r^-(n+1) P_n(t)``, ``t = z/r``, ``c_0 = 1``, ``c_n = -J_n a^n``,

        Hess U = U_rr e_r e_r' + U_rt (e_r t' + t' e_r') + U_tt t' t' + U_r (I - e_r e_r')/r
                 + U_t (3 t e_r e_r' - t I - e_z e_r' - e_r e_z') / r^2,   t' = (e_z - t e_r)/r

    (``P_n'' = (n+1) P_(n-1)' + t P_(n-1)''``), and ``omega^2 diag(1, 1, 0)`` for the rotation.
    Exact for that model to rounding: its trace is ``2 omega^2`` (10.6 E, Poisson's equation
    in free air), ``DD`` is :func:`normal_gradient` (+3086 E at the equator) and ``NN``, ``EE``
    are near ``-1540 E``; ``ND`` is the northward growth of normal gravity (about 8 E at 45
    deg), ``NE`` and ``ED`` are zero (rotational symmetry). Its ``DD`` is, to first order in
    the flattening, the textbook series of normal gravity in height (Heiskanen and Moritz
    1967, ch. 2: ``gamma(h) = gamma_0 (1 - 2 (1 + f + m - 2 f sin^2 lat) h/a + 3 h^2/a^2)``,
    ``m = omega^2 a^2 b / GM``); the whole tensor is tested against GeographicLib's closed-form
    normal field (``Gravity -G`` minus ``Gravity -D``) by finite differences.

    Parameters
    ----------
    lat, h : array_like
        Geodetic latitude (rad) and height above the ellipsoid (m), broadcastable.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        (row i, column j) = ``d(gamma_i)/dx_j``, x = (north, east, down), symmetric.
    """
    lat_b, h_b = np.broadcast_arrays(np.asarray(lat, float), np.asarray(h, float))
    out = np.empty(lat_b.shape + (3, 3))
    _fill_tensor(lat_b.ravel(), h_b.ravel(), out.reshape(-1, 3, 3))
    return out


@njit(cache=True)
def _fill_tensor(lat, h, out):
    for i in range(lat.size):
        _normal_tensor_kernel(lat[i], h[i], out[i])


@njit(cache=True)
def _normal_tensor_kernel(lat: float, h: float, out: np.ndarray) -> None:
    """Write the NED normal-gravity tensor at (lat, h) into ``out`` (3, 3); see above."""
    x, _, z = lla_to_ecef_kernel(lat, 0.0, h)  # meridian plane: y = 0
    r2 = x * x + z * z
    r = math.sqrt(r2)
    t = z / r
    p = np.empty(10)
    dp = np.empty(10)
    ddp = np.empty(10)
    p[0] = 1.0
    p[1] = t
    dp[0] = 0.0
    dp[1] = 1.0
    ddp[0] = 0.0
    ddp[1] = 0.0
    for n in range(2, 10):
        p[n] = ((2 * n - 1) * t * p[n - 1] - (n - 1) * p[n - 2]) / n
        dp[n] = n * p[n - 1] + t * dp[n - 1]
        ddp[n] = (n + 1) * dp[n - 1] + t * ddp[n - 1]
    # partial derivatives of U(r, t); the central term first
    u_r = -GM / r2
    u_rr = 2.0 * GM / (r2 * r)
    u_t = 0.0
    u_rt = 0.0
    u_tt = 0.0
    for k in range(4):
        n = 2 * (k + 1)
        c = -J_EVEN[k] * A**n
        q = GM * c / r ** (n + 1)
        u_r += -(n + 1) * q / r * p[n]
        u_rr += (n + 1) * (n + 2) * q / r2 * p[n]
        u_t += q * dp[n]
        u_rt += -(n + 1) * q / r * dp[n]
        u_tt += q * ddp[n]
    er = np.array([x / r, 0.0, z / r])
    ez = np.array([0.0, 0.0, 1.0])
    tg = (ez - t * er) / r
    hess = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            eye = 1.0 if a == b else 0.0
            hess[a, b] = (
                u_rr * er[a] * er[b]
                + u_rt * (er[a] * tg[b] + tg[a] * er[b])
                + u_tt * tg[a] * tg[b]
                + u_r * (eye - er[a] * er[b]) / r
                + u_t * (3.0 * t * er[a] * er[b] - t * eye - ez[a] * er[b] - er[a] * ez[b]) / r2
            )
    w2 = OMEGA_E * OMEGA_E
    hess[0, 0] += w2
    hess[1, 1] += w2
    s = math.sin(lat)
    cs = math.cos(lat)
    # rows: north, east, down axes at lon = 0
    c_ne = np.array([[-s, 0.0, cs], [0.0, 1.0, 0.0], [-cs, 0.0, -s]])
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for i in range(3):
                for j in range(3):
                    acc += c_ne[a, i] * hess[i, j] * c_ne[b, j]
            out[a, b] = acc


def schuler_period() -> float:
    """Schuler period 2 pi sqrt(R/g), mean radius and equatorial gravity, s (~84.4 min)."""
    r = math.sqrt(A * B)
    return 2.0 * math.pi * math.sqrt(r / GAMMA_E)
