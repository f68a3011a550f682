"""The bootstrap PF's per-particle kernels, shared by its two loops over shots.

:mod:`gravfg.estimators.pf` (the filter and its reference loop) and
:mod:`gravfg.estimators.pf_loop` (the compiled loop) both call these; they live apart so that
neither loop imports the other.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Columns of the PF's correction state: north, east (m), body velocity (m/s), attitude (rad).
N_STATE = 8


@njit(cache=True)
def _predict(p, C_nb, dt, noise, sig):
    """Kinematic propagation of corrections (in place) plus scaled process noise.

    The position correction integrates the velocity correction rotated to NED; velocity and
    attitude corrections are random walks.
    """
    for i in range(p.shape[0]):
        vb0, vb1, vb2 = p[i, 2], p[i, 3], p[i, 4]
        p[i, 0] += (C_nb[0, 0] * vb0 + C_nb[0, 1] * vb1 + C_nb[0, 2] * vb2) * dt
        p[i, 1] += (C_nb[1, 0] * vb0 + C_nb[1, 1] * vb1 + C_nb[1, 2] * vb2) * dt
        for k in range(8):
            p[i, k] += sig[k] * noise[i, k]


@njit(cache=True)
def _reweight(logw, ll, w):
    """Multiply the weights by ``exp(ll)``: ``logw`` normalised in place, ``w`` the weights.

    ``logw + ll`` is shifted so that its maximum is 0, ``w = exp(.) / sum``, and ``logw``
    becomes ``log w`` (``logw - log sum``: a weight that underflows to 0 keeps its finite
    log). One pass of exponentials instead of numpy's six temporaries (the 2 ms
    update target at 20,000 particles). Returns False, changing nothing, when no ``logw + ll`` is
    finite (every particle off the map).
    """
    n = logw.shape[0]
    m = -np.inf
    for i in range(n):
        v = logw[i] + ll[i]
        if v > m:
            m = v
    if not np.isfinite(m):
        return False
    s = 0.0
    for i in range(n):
        v = logw[i] + ll[i] - m
        logw[i] = v
        e = math.exp(v)
        w[i] = e
        s += e
    inv = 1.0 / s
    log_s = math.log(s)
    for i in range(n):
        w[i] *= inv
        logw[i] -= log_s
    return True


@njit(cache=True)
def _subtract_row(p, dx):
    """``p -= dx`` for every row (numpy's broadcast over 8 columns is 4 x slower)."""
    for i in range(p.shape[0]):
        for k in range(p.shape[1]):
            p[i, k] -= dx[k]
