"""Altimeter factor: geodetic height of the pose translation against the altimeter reading.

Error (1-dim, m): ``e = h(t) - h_meas`` with ``h`` the WGS84 ellipsoidal height of the ECEF
translation ``t`` of the Pose3 (R = C_eb, t = r_e). Jacobian (1 x 6): ``[0, 0, 0, u_e^T R]``
(``dh/dr_e = u_e`` the up normal, ``dt = R dv`` for GTSAM's body-frame translation
perturbation).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from gravfg.factors.geodesy import _check_r, _geodetic, geodetic_scalar


def _check_key(pose_key) -> int:
    if isinstance(pose_key, bool) or not isinstance(pose_key, int | np.integer) or pose_key < 0:
        raise ValueError(f"pose_key = {pose_key!r}: expected a non-negative integer gtsam Key")
    return int(pose_key)


def _check_finite(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r}: expected a real number") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} = {value!r}: expected a finite number")
    return v


def _check_sigma(name: str, value) -> float:
    v = _check_finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} = {value!r}: expected a standard deviation > 0")
    return v


def _check_noise(noise_model, dim: int, name: str = "noise_model"):
    if not isinstance(noise_model, gtsam.noiseModel.Base):
        raise ValueError(
            f"{name} = {noise_model!r}: expected a gtsam.noiseModel.Base of dimension {dim}"
        )
    if noise_model.dim() != dim:
        raise ValueError(f"{name}: expected dimension {dim}, got {noise_model.dim()}")
    return noise_model


def _error_keys(key: int, error_key, error_row) -> tuple[list[int], np.ndarray | None]:
    """The factor's keys and the row of the error-state vector it reads (None without)."""
    if error_key is None:
        return [key], None
    row = np.atleast_1d(np.asarray(error_row, dtype=np.float64))
    if row.ndim != 1 or not np.all(np.isfinite(row)):
        raise ValueError(f"error_row = {error_row!r}: expected a finite vector")
    return [key, _check_key(error_key)], row


def altimeter_factor(
    pose_key: int,
    h_meas: float,
    sigma_m: float,
    noise_model=None,
    error_key: int | None = None,
    error_row: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Altimeter factor on a Pose3 in the ECEF navigation frame.

    Parameters
    ----------
    pose_key : int
        Key of the ``gtsam.Pose3`` (R = C_eb, t = ECEF position, m).
    h_meas : float
        Altimeter reading as a WGS84 ellipsoidal height, m.
    sigma_m : float
        Its standard deviation, m (> 0); used for the default isotropic noise model.
    noise_model : gtsam.noiseModel.Base, optional
        Replaces the default ``Isotropic.Sigma(1, sigma_m)`` (e.g. a robust model); dim 1.
    error_key : int, optional
        Key of a vector of error states (``gtsam`` Vector) of which ``error_row @ e`` (m) is
        the altimeter's own error (bias, Gauss-Markov): the error becomes
        ``h(t) + error_row @ e - h_meas``, Jacobian ``error_row`` on that key.
    error_row : array_like, shape (d,), optional
        With ``error_key``.

    Returns
    -------
    gtsam.CustomFactor
        Error ``h(t) - h_meas`` (m), Jacobian 1 x 6 ``[0, 0, 0, u_e^T R]``.
    """
    key = _check_key(pose_key)
    hm = _check_finite("h_meas", h_meas)
    sig = _check_sigma("sigma_m", sigma_m)
    if noise_model is None:
        noise_model = gtsam.noiseModel.Isotropic.Sigma(1, sig)
    else:
        _check_noise(noise_model, 1)
    keys, row = _error_keys(key, error_key, error_row)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        t = pose.translation()
        lat, lon, h = geodetic_scalar(*t.tolist())
        if row is not None:
            h += float(row @ values.atVector(this.keys()[1]))
        if H is not None:
            cl = math.cos(lat)
            u = np.array([cl * math.cos(lon), cl * math.sin(lon), math.sin(lat)])
            j = np.zeros((1, 6))
            j[0, 3:] = u @ pose.rotation().matrix()
            H[0] = j
            if row is not None:
                H[1] = row[None, :].copy()
        return np.array([h - hm])

    return gtsam.CustomFactor(noise_model, keys, error)


def altimeter_residuals(r_e: np.ndarray, h_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched altimeter residuals and their ECEF Jacobians (unwhitened).

    Parameters
    ----------
    r_e : array_like, shape (m, 3)
        ECEF positions, m.
    h_meas : array_like, shape (m,)
        Altimeter readings (ellipsoidal heights), m.

    Returns
    -------
    res : ndarray, shape (m,)
        ``h(r_e) - h_meas``, m.
    jac : ndarray, shape (m, 3)
        ``d res / d r_e``: the up unit normals.
    """
    r = _check_r("r_e", r_e)
    if r.ndim != 2:
        raise ValueError(f"r_e: expected shape (m, 3), got {r.shape}")
    hm = np.asarray(h_meas, dtype=np.float64)
    if hm.shape != (r.shape[0],):
        raise ValueError(f"h_meas: expected shape ({r.shape[0]},), got {hm.shape}")
    lla = _geodetic(r)
    lat, lon = lla[:, 0], lla[:, 1]
    cl = np.cos(lat)
    jac = np.stack([cl * np.cos(lon), cl * np.sin(lon), np.sin(lat)], axis=-1)
    return lla[:, 2] - hm, jac
