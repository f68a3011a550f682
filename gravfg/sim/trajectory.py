"""Truth trajectory: the WGS84 geodesic flown straight and level, and the ideal IMU along it.

The route is the geodesic between the scenario's end points (pyproj.Geod). The aircraft moves
along it at constant speed over the ellipsoid surface (so the paper's 1137 km take 11,370 s) at
constant ellipsoidal height, heading along track, zero pitch and roll. The states are computed
at the IMU rate *exactly* on the geodesic (no waypoints to interpolate between), so the 100 Hz
kinematics carry no interpolation error.

The ideal IMU (specific force and angular rate in the body frame) is obtained by inverting the
strapdown update of :mod:`gravfg.strapdown` step by step, so that an error-free IMU reproduces the
truth (docs/architecture.md, modelling decisions: Truth). Because that construction could hide a
physics error, the tests also compare it with the continuous kinematic equations
``f_n = dv_n/dt - g_n + (2 omega_ie_n + omega_en_n) x v_n`` and
``omega_ib_b = C_bn (omega_ie_n + omega_en_n) + omega_nb_b``, and the GTSAM smoother checks it
independently by integrating it in ECEF.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit
from pyproj import Geod

from gravfg import earth
from gravfg.config import Ins, Route
from gravfg.earth.rotations import _matmul_into, _rodrigues_into, _so3_log, yaw_to_C_nb
from gravfg.strapdown import gravity_and_rates
from gravfg.types import Truth

_GEOD = Geod(ellps="WGS84")


def route_geometry(route: Route) -> tuple[float, float]:
    """Initial azimuth (rad) and length (m) of the route's geodesic."""
    az, _, length = _GEOD.inv(
        route.start_lon_deg, route.start_lat_deg, route.end_lon_deg, route.end_lat_deg
    )
    return math.radians(az), float(length)


def flown_seconds(route: Route) -> int:
    """Whole seconds flown: the geodesic at ``speed_mps``, or ``duration_s`` if shorter.

    The truth's last epoch (:func:`generate`); the runs' log lines, progress bars and preflight
    checks take it from here without building the truth.
    """
    _, length = route_geometry(route)
    full = length / route.speed_mps
    duration = full if route.duration_s <= 0 else min(route.duration_s, full)
    return int(math.floor(duration + 1e-9))


def geodesic_states(route: Route, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, NED velocity and heading on the geodesic at times ``t``.

    Parameters
    ----------
    route : Route
        Route configuration.
    t : ndarray, shape (k,)
        Times since departure, s.

    Returns
    -------
    lla : ndarray, shape (k, 3)
    v_n : ndarray, shape (k, 3)
        m/s. Along the geodesic at surface speed V: d(lat)/dt = V cos(az)/R_N and
        d(lon)/dt = V sin(az)/(R_E cos(lat)); at height h, v_N = (R_N+h) d(lat)/dt and
        v_E = (R_E+h) cos(lat) d(lon)/dt.
    heading : ndarray, shape (k,)
        atan2(v_E, v_N), rad.
    """
    az0, _ = route_geometry(route)
    s = route.speed_mps * np.asarray(t, float)
    k = s.size
    lon, lat, back_az = _GEOD.fwd(
        np.full(k, route.start_lon_deg),
        np.full(k, route.start_lat_deg),
        np.full(k, math.degrees(az0)),
        s,
    )
    az = np.radians(np.asarray(back_az)) + math.pi  # forward azimuth at the point
    lat = np.radians(lat)
    h = route.height_m
    r_n, r_e = earth.radii(lat)
    v_n = np.empty((k, 3))
    v_n[:, 0] = route.speed_mps * np.cos(az) * (r_n + h) / r_n
    v_n[:, 1] = route.speed_mps * np.sin(az) * (r_e + h) / r_e
    v_n[:, 2] = 0.0
    lla = np.stack([lat, np.radians(lon), np.full(k, h)], axis=-1)
    return lla, v_n, np.arctan2(v_n[:, 1], v_n[:, 0])


@njit(cache=True)
def _inverse_mechanization(lla, v, C, dt, f_out, w_out):
    """Ideal IMU for each interval k -> k+1: the exact inverse of :func:`gravfg.strapdown._step`."""
    R_nav = np.empty((3, 3))
    R_half = np.empty((3, 3))
    T = np.empty((3, 3))
    C_bb = np.empty((3, 3))
    for k in range(lla.shape[0] - 1):
        g, w_ie, w_en = gravity_and_rates(lla[k, 0], lla[k, 2], v[k, 0], v[k, 1])
        w_in = w_ie + w_en
        # C_nb(k+1) = exp(-[w_in dt]) C_nb(k) exp([w_ib dt])  =>  exp([w_ib dt]) = ...
        _rodrigues_into(w_in[0] * dt, w_in[1] * dt, w_in[2] * dt, R_nav)
        _matmul_into(R_nav, C[k + 1], T)
        _matmul_into(C[k].T, T, C_bb)
        alpha = _so3_log(C_bb)
        w_out[k] = alpha / dt
        f_n = (v[k + 1] - v[k]) / dt - g + np.cross(2.0 * w_ie + w_en, v[k])
        # f_n = exp(-[w_in dt/2]) C_nb exp([alpha/2]) f_b
        _rodrigues_into(0.5 * w_in[0] * dt, 0.5 * w_in[1] * dt, 0.5 * w_in[2] * dt, R_nav)
        _rodrigues_into(-0.5 * alpha[0], -0.5 * alpha[1], -0.5 * alpha[2], R_half)
        _matmul_into(C[k].T, R_nav, T)
        _matmul_into(R_half, T, C_bb)
        f_out[k] = C_bb @ f_n


@functools.lru_cache(maxsize=4)
def generate(route: Route, ins: Ins) -> Truth:
    """Build the truth for a route at the IMU rate (cached per process: it is deterministic).

    Parameters
    ----------
    route : Route
        Route configuration (end points, height, speed, optional duration limit).
    ins : Ins
        Only ``rate_hz`` is used.

    Returns
    -------
    Truth
    """
    n_sec = flown_seconds(route)
    spe = int(round(ins.rate_hz))
    if abs(spe - ins.rate_hz) > 1e-9:
        raise ValueError(f"ins.rate_hz = {ins.rate_hz}: expected an integer rate in Hz")
    dt = 1.0 / spe
    t_fine = np.arange(n_sec * spe + 1) * dt
    lla, v_n, heading = geodesic_states(route, t_fine)
    C_nb = yaw_to_C_nb(heading)
    n = t_fine.size - 1
    f = np.empty((n, 3))
    w = np.empty((n, 3))
    _inverse_mechanization(lla, v_n, C_nb, dt, f, w)
    sel = slice(None, None, spe)
    return Truth(
        t=np.arange(n_sec + 1, dtype=float),
        lla=lla[sel].copy(),
        v_n=v_n[sel].copy(),
        C_nb=C_nb[sel].copy(),
        f_ib_b=f,
        omega_ib_b=w,
        dt=dt,
        length_m=route.speed_mps * n_sec,
        route_length_m=route_geometry(route)[1],
    )
