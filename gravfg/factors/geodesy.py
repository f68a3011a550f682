"""Geodesy helpers for the factors: ECEF to geodetic, local north/east/up bases, Pose3 chains.

All functions take ECEF positions ``r_e`` of shape ``(..., 3)`` in metres (WGS84) and are
vectorised over the leading axes. The scalar versions (``_scalar`` suffix) serve the
``CustomFactor`` callbacks, where one point is evaluated at a time and numpy's per-call overhead
would dominate.

ECEF to geodetic is the package's one conversion, :func:`gravfg.earth.ecef_to_lla` (Bowring,
1e-12 rad and 1e-6 m against pyproj) and its scalar twin.

Derivatives (exact, from the geometry of geodetic coordinates)
    ``dh / dr_e = u_e`` (the up unit normal of the ellipsoid through the point),
    ``dlat / dr_e = n_e / (R_N + h)``, ``dlon / dr_e = e_e / ((R_E + h) cos lat)``.
    So a function of (lat, lon) whose derivatives with respect to north and east metres are
    ``d_north``, ``d_east`` has ECEF gradient ``d_north n_e + d_east e_e``.
"""

from __future__ import annotations

import math

import numpy as np

from gravfg import earth
from gravfg.earth.geodesy import ecef_to_lla, ecef_to_lla_scalar


def _check_r(name: str, r_e) -> np.ndarray:
    r = np.asarray(r_e, dtype=np.float64)
    if r.ndim < 1 or r.shape[-1] != 3:
        raise ValueError(f"{name}: expected an array of shape (..., 3) (ECEF, m), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{name}: expected finite ECEF coordinates (m), got non-finite values")
    return r


# ---------------------------------------------------------------------------------- scalar
#: One ECEF point to (lat, lon, h): the package's one inverse (:mod:`gravfg.earth.geodesy`).
geodetic_scalar = ecef_to_lla_scalar


def local_basis_scalar(lat: float, lon: float) -> tuple[tuple, tuple, tuple]:
    """North, east and up unit vectors (ECEF components) at geodetic (lat, lon), rad."""
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return (-sl * co, -sl * so, cl), (-so, co, 0.0), (cl * co, cl * so, sl)


# ---------------------------------------------------------------------------------- vectorised
def geodetic(r_e: np.ndarray) -> np.ndarray:
    """Geodetic coordinates of ECEF points (same algorithm as the scalar callbacks use).

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    ndarray, shape (..., 3)
        (lat rad, lon rad, h m).
    """
    r = _check_r("r_e", r_e)
    return _geodetic(r)


_geodetic = ecef_to_lla  # unchecked: callers have checked their input


def _basis(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """North, east and up unit vectors in ECEF: the columns of ``earth.C_en`` (up = -down)."""
    C = earth.C_en(lat, lon)
    return C[..., :, 0], C[..., :, 1], -C[..., :, 2]


def geodetic_height_and_gradient(r_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ellipsoidal (geodetic) height of ECEF points and its gradient.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    h : ndarray, shape (...)
        Height above the WGS84 ellipsoid, m.
    dh_dr : ndarray, shape (..., 3)
        ``dh / dr_e``: the up unit normal at the point in ECEF (exact for geodetic height,
        dimensionless).
    """
    r = _check_r("r_e", r_e)
    lla = _geodetic(r)
    _, _, u_e = _basis(lla[..., 0], lla[..., 1])
    return lla[..., 2], u_e


def ne_basis(r_e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """North and east unit vectors (ECEF components) of the local geodetic frame at points.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    n_e, e_e : ndarray, shape (..., 3)
        North and east unit vectors; with the down vector they are the columns of
        ``earth.C_en(lat, lon)``.
    """
    r = _check_r("r_e", r_e)
    lla = _geodetic(r)
    n_e, e_e, _ = _basis(lla[..., 0], lla[..., 1])
    return n_e, e_e


def local_frame(r_e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Geodetic coordinates and the north, east and up unit vectors at ECEF points.

    Parameters
    ----------
    r_e : array_like, shape (..., 3)
        ECEF position, m.

    Returns
    -------
    lla : ndarray, shape (..., 3)
        (lat rad, lon rad, h m).
    n_e, e_e, u_e : ndarray, shape (..., 3)
        North, east and up unit vectors in ECEF.
    """
    r = _check_r("r_e", r_e)
    lla = _geodetic(r)
    return (lla, *_basis(lla[..., 0], lla[..., 1]))


def position_to_pose_jacobian(
    jac_r: np.ndarray, R: np.ndarray, offset_b: np.ndarray | None = None
) -> np.ndarray:
    """Chain a Jacobian with respect to an ECEF point into one with respect to a Pose3.

    The point is ``p = t + R @ offset_b`` of the pose ``(R = C_eb, t)``; with GTSAM's
    perturbation ``R' = R Exp(w)``, ``t' = t + R v`` (tangent ``[w, v]``), ``dp/dw = -R
    [offset_b]_x`` and ``dp/dv = R``, so a row ``a = d res / dp`` becomes
    ``[offset_b x (R^T a), R^T a]``.

    Parameters
    ----------
    jac_r : array_like, shape (m, 3) or (m, k, 3)
        ``d res / d p`` per pose (k residual rows per pose).
    R : array_like, shape (m, 3, 3)
        Pose rotations ``C_eb``.
    offset_b : array_like, shape (m, 3) or (3,), optional
        Body-frame offset of the point from the pose origin, m (default zero).

    Returns
    -------
    ndarray, shape (m, 6) or (m, k, 6)
        ``d res / d xi`` with ``xi = [rotation (rad), translation (m, body frame)]``.
    """
    a = np.asarray(jac_r, dtype=np.float64)
    rot = np.asarray(R, dtype=np.float64)
    if a.ndim not in (2, 3) or a.shape[-1] != 3:
        raise ValueError(f"jac_r: expected shape (m, 3) or (m, k, 3), got {a.shape}")
    if rot.shape != (a.shape[0], 3, 3):
        raise ValueError(f"R: expected shape ({a.shape[0]}, 3, 3), got {rot.shape}")
    squeeze = a.ndim == 2
    if squeeze:
        a = a[:, None, :]
    b = np.einsum("mji,mkj->mki", rot, a)  # R^T a, per row
    out = np.zeros(a.shape[:2] + (6,))
    out[..., 3:] = b
    if offset_b is not None:
        o = np.asarray(offset_b, dtype=np.float64)
        if o.shape not in ((3,), (a.shape[0], 3)):
            raise ValueError(f"offset_b: expected shape (3,) or ({a.shape[0]}, 3), got {o.shape}")
        o = np.broadcast_to(o, (a.shape[0], 3))[:, None, :]
        out[..., :3] = np.cross(o, b)
    return out[:, 0, :] if squeeze else out
