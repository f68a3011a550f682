"""Rotation kernels: Rodrigues, the SO(3) log, Euler angles, heading to ``C_nb``.

The ``_into`` kernels write into preallocated arrays so the 100 Hz strapdown loops allocate
nothing; they are shared by the INS, the ideal-IMU inversion and the linearised error model.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def yaw_to_C_nb(heading: np.ndarray) -> np.ndarray:
    """Body-to-NED rotation for level flight at ``heading`` (rad); shape (k, 3, 3)."""
    c, s = np.cos(heading), np.sin(heading)
    C = np.zeros(np.shape(heading) + (3, 3))
    C[..., 0, 0], C[..., 0, 1] = c, -s
    C[..., 1, 0], C[..., 1, 1] = s, c
    C[..., 2, 2] = 1.0
    return C


@njit(cache=True)
def _rodrigues(v):
    """Rotation matrix exp([v x]) for a rotation vector v (rad)."""
    R = np.empty((3, 3))
    _rodrigues_into(v[0], v[1], v[2], R)
    return R


@njit(cache=True)
def _so3_log(R):
    """Rotation vector of a rotation matrix; accurate for tiny angles."""
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    th = math.atan2(s, c)
    if s < 1e-12:
        return w * (1.0 + th * th / 6.0)
    return w * (th / s)


@njit(cache=True, inline="always")
def _rodrigues_into(vx, vy, vz, R):
    """Write exp([v x]) into the 3x3 array R (no allocation)."""
    th2 = vx * vx + vy * vy + vz * vz
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # K^2 = v v^T - th2 I
    R[0, 0] = 1.0 + b * (vx * vx - th2)
    R[1, 1] = 1.0 + b * (vy * vy - th2)
    R[2, 2] = 1.0 + b * (vz * vz - th2)
    R[0, 1] = -a * vz + b * vx * vy
    R[1, 0] = a * vz + b * vx * vy
    R[0, 2] = a * vy + b * vx * vz
    R[2, 0] = -a * vy + b * vx * vz
    R[1, 2] = -a * vx + b * vy * vz
    R[2, 1] = a * vx + b * vy * vz


@njit(cache=True, inline="always")
def _matmul_into(A, B, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


def euler_from_C_nb(C_nb: np.ndarray) -> np.ndarray:
    """Yaw, pitch, roll (rad) from body-to-NED rotations, shape (..., 3)."""
    C = np.asarray(C_nb)
    yaw = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    pitch = -np.arcsin(np.clip(C[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    return np.stack([yaw, pitch, roll], axis=-1)
