"""The manoeuvring truth: a route through waypoints, flown with turns, climbs and turbulence.

Used by :func:`gravfg.sim.trajectory.generate` when ``[route]`` has ``waypoints`` or
``turbulence``; the straight geodesic without turbulence keeps the original construction.

Path (:mod:`gravfg.earth.paths`): geodesic legs joined by coordinated turns of ramped
curvature, climbs with smooth rate ramps; flown at the constant ground speed V over the
ellipsoid surface, so the path's arc length is ``s = V t`` and (as for the straight route) the
velocity at height h is ``v_N = V cos(az) (R_N + h) / R_N``, ``v_E = V sin(az) (R_E + h) /
R_E``, ``v_D = -V dh/ds``. Its acceleration is analytic (no differencing):
``d(az)/dt = V (sin(az) tan(lat) / R_E + kappa(s))``, ``d(lat)/dt = V cos(az) / R_N``.

Attitude of the nominal path (no turbulence): heading and pitch along its velocity (``psi =
atan2(v_E, v_N)``, pitch = flight-path angle ``theta = atan2(-v_D, |v_h|)``), and the bank of a
coordinated flight, the body's lateral specific force zero: with ``f_n = dv_n/dt - g_n +
(2 omega_ie + omega_en) x v_n`` (g the gravity the IMU feels) expressed in the velocity frame,
``f_w = R_y(theta)^T R_z(psi)^T f_n``, and ``C_nb = R_z(psi) R_y(theta) R_x(phi)``, the body
y component ``cos(phi) f_w,y + sin(phi) f_w,z`` vanishes for ``tan(phi) = f_w,y / (-f_w,z)``:
the straight route's ``[world] attitude = "coordinated"`` rule, generalised to a pitched
velocity. In a steady turn it is the textbook ``tan(phi) = V^2 kappa / g = V psi' / g``.

Turbulence (:mod:`gravfg.sim.turbulence`) adds the aircraft's response: displacements along
track, across it and in height ``(dx, dy, dh)(t)``, laid on the nominal path in its local
frame, ``lat = lat_0 + d_N / R_N``, ``lon = lon_0 + d_E / (R_E cos(lat_0))``, ``h = h_0 + dh``
with ``(d_N, d_E) = R(az) (dx, dy)`` (radii at the nominal point, surface-scale metres), the
velocity their exact time derivative (the chain rule through ``az(t)`` and the radii), and body
rotations ``C_nb = C_nb,0 R_z(yaw) R_y(pitch) R_x(roll)``. The nominal attitude is unchanged by
the gusts, so turbulence shows as sideslip, angle of attack and lateral force.

Every series is an analytic (or dense-output) function of time, so positions are C^4 and the
attitude C^2: the ideal IMU, the exact inverse of the strapdown step as for the straight route,
agrees with the continuous kinematic equations and reproduces the truth through any
mechanisation (tests/test_manoeuvre.py).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from gravfg import earth
from gravfg.config import Route
from gravfg.earth import paths
from gravfg.sim.turbulence import Turbulence

#: The turbulence series the truth uses.
_TURB = ("dx", "dy", "dh", "vx", "vy", "vh", "roll", "pitch", "yaw")


def is_manoeuvring(route: Route) -> bool:
    """Whether ``route`` has waypoints or turbulence (else: the straight geodesic)."""
    return bool(route.waypoints) or route.turbulence != "none"


def route_points(route: Route) -> tuple:
    """Start, waypoints and end as ``(lat_deg, lon_deg, height_m)`` (:attr:`Route.points`)."""
    return route.points


def route_plan(route: Route) -> paths.Plan:
    """The route's path (:func:`gravfg.earth.paths.plan`, cached)."""
    return paths.plan(
        route_points(route),
        route.speed_mps,
        route.bank_limit_deg,
        route.roll_rate_deg_s,
        route.climb_rate_mps,
    )


@functools.lru_cache(maxsize=8)
def route_turbulence(route: Route) -> Turbulence | None:
    """The route's turbulence realisation (period: the whole route, whole seconds), or None."""
    if route.turbulence == "none":
        return None
    period = int(math.floor(route_plan(route).length_m / route.speed_mps)) + 1
    return Turbulence(route.turbulence, route.turbulence_seed, route.height_m, route.speed_mps,
                      period)  # fmt: skip


@dataclass(frozen=True)
class Kinematics:
    """Positions and velocities of the manoeuvring truth at times t, each time-first.

    Attributes
    ----------
    lla, v_n : ndarray, shape (k, 3)
        The truth (turbulence included).
    lla0, v0, a0 : ndarray, shape (k, 3)
        The nominal path's position, velocity and acceleration (NED, m/s and m/s^2).
    turb : ndarray, shape (k, 3)
        Body rotations (roll, pitch, yaw) of the turbulence, rad (zeros without).
    """

    lla: np.ndarray
    v_n: np.ndarray
    lla0: np.ndarray
    v0: np.ndarray
    a0: np.ndarray
    turb: np.ndarray


def kinematics(route: Route, t: np.ndarray, rate_hz: int = 100) -> Kinematics:
    """The truth's positions and velocities at times ``t`` (module docstring).

    Parameters
    ----------
    route : Route
        With waypoints or turbulence (any route works: the geodesic is a path too).
    t : array_like, shape (k,)
        Times since departure, s; may lie outside the flight (the path extends).
    rate_hz : int
        Times on a ``1 / rate_hz`` grid take the turbulence from its inverse FFT at that rate
        (:meth:`Turbulence.sample`), others from direct summation.

    Returns
    -------
    Kinematics
    """
    t = np.atleast_1d(np.asarray(t, float))
    v = route.speed_mps
    st = route_plan(route).evaluate(v * t)
    lat0, az, h0 = st.lat, st.az, st.h
    r_n, r_e = earth.radii(lat0)
    dr_n, dr_e = paths.radii_slopes(lat0)
    sa, ca = np.sin(az), np.cos(az)
    c0, s0 = np.cos(lat0), np.sin(lat0)
    lat_dot = v * ca / r_n
    az_dot = v * (sa * s0 / (c0 * r_e) + st.kappa)
    h_dot = v * st.dh
    h_ddot = v * v * st.d2h
    # the nominal path
    v0 = np.stack([v * ca * (r_n + h0) / r_n, v * sa * (r_e + h0) / r_e, -h_dot], axis=-1)
    gn = h_dot / r_n - h0 * dr_n * lat_dot / r_n**2
    ge = h_dot / r_e - h0 * dr_e * lat_dot / r_e**2
    a0 = np.stack(
        [
            v * (-sa * az_dot * (r_n + h0) / r_n + ca * gn),
            v * (ca * az_dot * (r_e + h0) / r_e + sa * ge),
            -h_ddot,
        ],
        axis=-1,
    )
    lla0 = np.stack([lat0, st.lon, h0], axis=-1)
    tb = route_turbulence(route)
    if tb is None:
        return Kinematics(lla0, v0, lla0, v0, a0, np.zeros((t.size, 3)))
    d = tb.sample(_TURB, t, rate_hz)
    dn = d["dx"] * ca - d["dy"] * sa
    de = d["dx"] * sa + d["dy"] * ca
    dn_dot = d["vx"] * ca - d["vy"] * sa - az_dot * de
    de_dot = d["vx"] * sa + d["vy"] * ca + az_dot * dn
    lat = lat0 + dn / r_n
    lon = st.lon + de / (r_e * c0)
    h = h0 + d["dh"]
    lon_dot0 = v * sa / (r_e * c0)
    lat_dot_t = lat_dot + dn_dot / r_n - dn * dr_n * lat_dot / r_n**2
    lon_dot_t = (
        lon_dot0 + de_dot / (r_e * c0) - de * (dr_e * c0 - r_e * s0) * lat_dot / (r_e * c0) ** 2
    )
    rn_t, re_t = earth.radii(lat)
    v_n = np.stack(
        [(rn_t + h) * lat_dot_t, (re_t + h) * np.cos(lat) * lon_dot_t, -(h_dot + d["vh"])],
        axis=-1,
    )
    lla = np.stack([lat, lon, h], axis=-1)
    turb = np.stack([d["roll"], d["pitch"], d["yaw"]], axis=-1)
    return Kinematics(lla, v_n, lla0, v0, a0, turb)


def _rot(axis: int, a: np.ndarray) -> np.ndarray:
    """Rotations by angles ``a`` (k,) about body axis 0 (x), 1 (y) or 2 (z), shape (k, 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.size, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[:, axis, axis] = 1.0
    out[:, i, i] = c
    out[:, j, j] = c
    out[:, i, j] = -s
    out[:, j, i] = s
    return out


def attitude(kin: Kinematics, felt_dg_n: np.ndarray | None = None) -> np.ndarray:
    """The truth's ``C_nb`` from its kinematics (module docstring), shape (k, 3, 3).

    Parameters
    ----------
    kin : Kinematics
    felt_dg_n : ndarray, shape (k, 3), optional
        The gravity disturbance the IMU feels at each time (NED, m/s^2): the bank coordinates
        the felt specific force. None: normal gravity.
    """
    lla0, v0 = kin.lla0, kin.v0
    g = earth.gravity_n(lla0[:, 0], lla0[:, 2])
    if felt_dg_n is not None:
        g = g + felt_dg_n
    w_ie = earth.earth_rate_n(lla0[:, 0])
    w_en = earth.transport_rate_n(lla0, v0)
    f = kin.a0 - g + np.cross(2.0 * w_ie + w_en, v0)
    psi = np.arctan2(v0[:, 1], v0[:, 0])
    theta = np.arctan2(-v0[:, 2], np.hypot(v0[:, 0], v0[:, 1]))
    cp, sp = np.cos(psi), np.sin(psi)
    ft_x = cp * f[:, 0] + sp * f[:, 1]
    ft_y = -sp * f[:, 0] + cp * f[:, 1]
    fw_z = np.sin(theta) * ft_x + np.cos(theta) * f[:, 2]
    phi = np.arctan2(ft_y, -fw_z)
    C = _rot(2, psi) @ _rot(1, theta) @ _rot(0, phi)
    if np.any(kin.turb):
        roll, pitch, yaw = kin.turb.T
        C = C @ (_rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll))
    return C


def states(route: Route, t: np.ndarray, rate_hz: int = 100) -> tuple[np.ndarray, np.ndarray,
                                                                      np.ndarray]:  # fmt: skip
    """Position, NED velocity and attitude of the manoeuvring truth at times ``t`` (normal g).

    Returns
    -------
    lla : ndarray, shape (k, 3)
    v_n : ndarray, shape (k, 3)
    C_nb : ndarray, shape (k, 3, 3)
    """
    kin = kinematics(route, t, rate_hz)
    return kin.lla, kin.v_n, attitude(kin)
