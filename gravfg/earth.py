"""WGS84 Earth model: geometry, normal gravity and its vertical gradient, Earth and transport rate.

One gravity model serves the whole package: the WGS84 normal potential (a level ellipsoid)
expanded in zonal harmonics J2..J8 plus the centrifugal potential. The truth trajectory, the
strapdown INS, the GTSAM smoother (which wants the *gravitation* without the centrifugal part)
and the gravity database's normal gradient all call the functions below, so that an error-free
IMU reproduces the truth in every mechanization. On the ellipsoid the magnitude agrees with
Somigliana's closed form to better than 1e-9 m/s^2 (tested against published values and boule).

Scalar kernels (``_kernel`` suffix) are numba-compiled so the 100 Hz loops can call them; the
public functions are vectorised numpy wrappers. Angles in radians, lengths in metres.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from pyproj import Transformer

# --- WGS84 defining constants (NIMA TR8350.2) ---
A = 6378137.0  #: semi-major axis, m
F = 1.0 / 298.257223563  #: flattening
GM = 3.986004418e14  #: geocentric gravitational constant, m^3/s^2
OMEGA_E = 7.292115e-5  #: Earth rotation rate, rad/s
# --- derived ---
B = A * (1.0 - F)  #: semi-minor axis, m
E2 = F * (2.0 - F)  #: first eccentricity squared
GAMMA_E = 9.7803253359  #: normal gravity at the equator, m/s^2 (published)
GAMMA_P = 9.8321849378  #: normal gravity at the poles, m/s^2 (published)
#: Even zonal coefficients J2..J8 of the WGS84 normal field (NIMA TR8350.2 table 3.x, unnormalised).
J_EVEN = (1.08262982131e-3, -2.37091120053e-6, 6.08346498882e-9, -1.42681087920e-11)

EOTVOS = 1e-9  #: 1 E in s^-2
MICRO_G = 9.80665e-6  #: 1 micro-g in m/s^2


@njit(cache=True, fastmath=False)
def radii_kernel(lat: float) -> tuple[float, float]:
    """Meridian (R_N) and transverse (R_E) radii of curvature at geodetic latitude ``lat``, m."""
    s = math.sin(lat)
    w2 = 1.0 - E2 * s * s
    r_e = A / math.sqrt(w2)
    r_n = A * (1.0 - E2) / (w2 * math.sqrt(w2))
    return r_n, r_e


@njit(cache=True)
def lla_to_ecef_kernel(lat: float, lon: float, h: float) -> tuple[float, float, float]:
    """Geodetic (rad, rad, m) to ECEF (m); closed form, used inside compiled loops."""
    s = math.sin(lat)
    c = math.cos(lat)
    r_e = A / math.sqrt(1.0 - E2 * s * s)
    return (
        (r_e + h) * c * math.cos(lon),
        (r_e + h) * c * math.sin(lon),
        (r_e * (1.0 - E2) + h) * s,
    )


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


@njit(cache=True)
def earth_rate_n_kernel(lat: float) -> tuple[float, float, float]:
    """Earth rotation rate omega_ie_n resolved in NED, rad/s."""
    return OMEGA_E * math.cos(lat), 0.0, -OMEGA_E * math.sin(lat)


@njit(cache=True)
def transport_rate_n_kernel(
    lat: float, h: float, v_n: float, v_e: float
) -> tuple[float, float, float]:
    """Transport rate omega_en_n (rotation of NED relative to ECEF) in NED, rad/s."""
    r_n, r_e = radii_kernel(lat)
    return (v_e / (r_e + h), -v_n / (r_n + h), -v_e * math.tan(lat) / (r_e + h))


# ------------------------------------------------------------------ vectorised public API
def radii(lat: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Meridian and transverse radii of curvature.

    Parameters
    ----------
    lat : array_like
        Geodetic latitude, rad.

    Returns
    -------
    r_n, r_e : ndarray
        Meridian radius R_N and transverse (prime-vertical) radius R_E, m.
    """
    s = np.sin(np.asarray(lat, dtype=float))
    w2 = 1.0 - E2 * s * s
    return A * (1.0 - E2) / w2**1.5, A / np.sqrt(w2)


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


def earth_rate_n(lat: np.ndarray | float) -> np.ndarray:
    """Earth rate omega_ie_n in NED, rad/s, shape (..., 3)."""
    lat = np.asarray(lat, float)
    return np.stack([OMEGA_E * np.cos(lat), np.zeros_like(lat), -OMEGA_E * np.sin(lat)], axis=-1)


def transport_rate_n(lla: np.ndarray, v_n: np.ndarray) -> np.ndarray:
    """Transport rate omega_en_n in NED, rad/s.

    Parameters
    ----------
    lla : array_like, shape (..., 3)
        Latitude (rad), longitude (rad), height (m).
    v_n : array_like, shape (..., 3)
        Velocity relative to the Earth in NED, m/s.
    """
    lla = np.asarray(lla, float)
    v_n = np.asarray(v_n, float)
    lat, h = lla[..., 0], lla[..., 2]
    r_n, r_e = radii(lat)
    return np.stack(
        [v_n[..., 1] / (r_e + h), -v_n[..., 0] / (r_n + h), -v_n[..., 1] * np.tan(lat) / (r_e + h)],
        axis=-1,
    )


_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
_TO_LLA = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)


def lla_to_ecef(lla: np.ndarray) -> np.ndarray:
    """Geodetic (lat rad, lon rad, h m) to ECEF (m) via pyproj; shapes (..., 3)."""
    lla = np.asarray(lla, float)
    x, y, z = _TO_ECEF.transform(np.degrees(lla[..., 1]), np.degrees(lla[..., 0]), lla[..., 2])
    return np.stack([x, y, z], axis=-1)


def ecef_to_lla(r_e: np.ndarray) -> np.ndarray:
    """ECEF (m) to geodetic (lat rad, lon rad, h m) via pyproj; shapes (..., 3)."""
    r = np.asarray(r_e, float)
    lon, lat, h = _TO_LLA.transform(r[..., 0], r[..., 1], r[..., 2])
    return np.stack([np.radians(lat), np.radians(lon), h], axis=-1)


def C_en(lat: np.ndarray | float, lon: np.ndarray | float) -> np.ndarray:
    """Rotation from NED to ECEF, ``v_e = C_en @ v_n``; shape (..., 3, 3)."""
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    c = np.empty(lat.shape + (3, 3))
    c[..., 0, 0], c[..., 0, 1], c[..., 0, 2] = -sl * co, -so, -cl * co
    c[..., 1, 0], c[..., 1, 1], c[..., 1, 2] = -sl * so, co, -cl * so
    c[..., 2, 0], c[..., 2, 1], c[..., 2, 2] = cl, 0.0, -sl
    return c


def schuler_period() -> float:
    """Schuler period 2 pi sqrt(R/g), mean radius and equatorial gravity, s (~84.4 min)."""
    r = math.sqrt(A * B)
    return 2.0 * math.pi * math.sqrt(r / GAMMA_E)
