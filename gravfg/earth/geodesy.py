"""WGS84 geometry: constants, radii, geodetic <-> ECEF, ``C_en``, Earth and transport rates.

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

# --- WGS84 defining constants (NIMA TR8350.2) ---
A = 6378137.0  #: semi-major axis, m
F = 1.0 / 298.257223563  #: flattening
GM = 3.986004418e14  #: geocentric gravitational constant, m^3/s^2
OMEGA_E = 7.292115e-5  #: Earth rotation rate, rad/s
# --- derived ---
B = A * (1.0 - F)  #: semi-minor axis, m
E2 = F * (2.0 - F)  #: first eccentricity squared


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


_EP2 = E2 / (1.0 - E2)  # second eccentricity squared
_ONE_F = 1.0 - F


def lla_to_ecef(lla: np.ndarray) -> np.ndarray:
    """Geodetic (lat rad, lon rad, h m) to ECEF (m), shapes (..., 3); closed form.

    The vectorised twin of :func:`lla_to_ecef_kernel` (same formula, tested against pyproj).
    """
    lla = np.asarray(lla, float)
    lat, lon, h = lla[..., 0], lla[..., 1], lla[..., 2]
    sl, cl = np.sin(lat), np.cos(lat)
    r_e = A / np.sqrt(1.0 - E2 * sl * sl)
    return np.stack(
        [(r_e + h) * cl * np.cos(lon), (r_e + h) * cl * np.sin(lon), (r_e * (1.0 - E2) + h) * sl],
        axis=-1,
    )


def ecef_to_lla_scalar(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Geodetic latitude (rad), longitude (rad) and height (m) of one ECEF point.

    The scalar twin of :func:`ecef_to_lla` (the same operations in plain floats), for the
    GTSAM factor callbacks, where one point is evaluated at a time and numpy's per-call
    overhead would dominate.
    """
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    beta = math.atan2(z, _ONE_F * p)
    lat = 0.0
    for _ in range(3):
        sb = math.sin(beta)
        cb = math.cos(beta)
        lat = math.atan2(z + _EP2 * B * sb * sb * sb, p - E2 * A * cb * cb * cb)
        beta = math.atan2(_ONE_F * math.sin(lat), math.cos(lat))
    sl = math.sin(lat)
    h = p * math.cos(lat) + z * sl - A * math.sqrt(1.0 - E2 * sl * sl)
    return lat, lon, h


#: The same scalar twin compiled, for numba loops (the keyframe factor's rows).
ecef_to_lla_kernel = njit(cache=True)(ecef_to_lla_scalar)


def ecef_to_lla(r_e: np.ndarray) -> np.ndarray:
    """ECEF (m) to geodetic (lat rad, lon rad, h m), shapes (..., 3): the package's one inverse.

    Bowring's iteration on the parametric latitude (three iterations: 1e-12 rad and 1e-6 m
    against pyproj from the surface to geostationary height, poles included), then the height
    ``h = p cos(lat) + z sin(lat) - a sqrt(1 - e^2 sin^2 lat)``, well conditioned at every
    latitude.
    """
    r = np.asarray(r_e, float)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    beta = np.arctan2(z, _ONE_F * p)
    for _ in range(3):
        sb = np.sin(beta)
        cb = np.cos(beta)
        lat = np.arctan2(z + _EP2 * B * sb**3, p - E2 * A * cb**3)
        beta = np.arctan2(_ONE_F * np.sin(lat), np.cos(lat))
    sl = np.sin(lat)
    h = p * np.cos(lat) + z * sl - A * np.sqrt(1.0 - E2 * sl * sl)
    return np.stack([lat, lon, h], axis=-1)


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


def horizontal_error_ne(lla_est: np.ndarray, lla_true: np.ndarray) -> np.ndarray:
    """North and east position error (estimate minus truth), m, shape (..., 2).

    Uses the local radii at the true latitude; exact to well below a millimetre for errors of
    tens of kilometres.
    """
    e = np.asarray(lla_est)
    t = np.asarray(lla_true)
    r_n, r_e = radii(t[..., 0])
    dn = (e[..., 0] - t[..., 0]) * (r_n + t[..., 2])
    dlon = np.angle(np.exp(1j * (e[..., 1] - t[..., 1])))
    de = dlon * (r_e + t[..., 2]) * np.cos(t[..., 0])
    return np.stack([dn, de], axis=-1)
