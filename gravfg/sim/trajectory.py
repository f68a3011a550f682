"""Truth trajectory: the WGS84 geodesic flown straight and level, and the ideal IMU along it.

A route with ``waypoints`` or ``turbulence`` is the manoeuvring truth of
:mod:`gravfg.sim.manoeuvre` (turns, climbs, gusts), its ideal IMU inverted from the strapdown
step in the same way; without either, everything below holds bit for bit as it did.

The route is the geodesic between the scenario's end points (pyproj.Geod). The aircraft moves
along it at constant speed over the ellipsoid surface (so the paper's 1137 km take 11,370 s) at
constant ellipsoidal height, heading along track, zero pitch and roll. The states are computed
at the IMU rate *exactly* on the geodesic (no waypoints to interpolate between), so the 100 Hz
kinematics carry no interpolation error.

The ideal IMU (specific force and angular rate in the body frame) is obtained by inverting the
strapdown update of :mod:`gravfg.strapdown` step by step, so that an error-free IMU reproduces the
truth (docs/modelling.md: Truth). Because that construction could hide a
physics error, the tests also compare it with the continuous kinematic equations
``f_n = dv_n/dt - g_n + (2 omega_ie_n + omega_en_n) x v_n`` and
``omega_ib_b = C_bn (omega_ie_n + omega_en_n) + omega_nb_b``, and the GTSAM smoother checks it
independently by integrating it in ECEF.

The scenario's ``[world]`` (:class:`gravfg.config.World`) makes the truth more realistic; both
options change only the attitude and the IMU, never the position or velocity:

- ``attitude = "coordinated"``: wings level, the ~0.0117 m/s^2 lateral specific force of
  Coriolis (``2 omega_ie x v``, to the left of the track in the northern hemisphere) is taken by
  sideslip. A coordinated aircraft banks instead so that the body-frame lateral specific force
  vanishes: with ``f_t = (f_x, f_y, f_z)`` the specific force in the level track frame
  (heading-rotated NED), ``C_nb = R_z(heading) R_x(phi)`` gives ``f_b,y = cos(phi) f_y +
  sin(phi) f_z = 0``, i.e. ``tan(phi) = f_y / (-f_z)``: about -0.07 deg (left wing down) on the
  paper's route. Pitch stays 0: the along-track specific force (~-2e-5 m/s^2 of normal gravity's
  north component and the ground-speed change at height; plus the along-track gravity
  disturbance in the full world) is thrust minus drag, felt by the accelerometers whatever the
  pitch; pitching would model an angle of attack, which this truth does not.
- ``imu_gravity = "full"``: the accelerometers feel normal gravity plus the gravity disturbance
  vector at the true position, ``f_n = dv_n/dt - (gamma_n + delta_g_n) + (2 omega_ie_n +
  omega_en_n) x v_n``; the estimators keep normal gravity, so an error-free IMU drifts as a
  Schuler-tuned INS does under a deflection of the vertical.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from numba import njit
from pyproj import Geod

from gravfg import earth
from gravfg.config import ATTITUDES, Ins, Route
from gravfg.earth.rotations import _matmul_into, _rodrigues_into, _so3_log, yaw_to_C_nb
from gravfg.sim import manoeuvre
from gravfg.strapdown import gravity_and_rates
from gravfg.types import Truth

_GEOD = Geod(ellps="WGS84")

#: The gravity disturbance of the world: ``disturbance(lat_rad, lon_rad, h_m)`` with arrays of
#: shape (n,) returns delta_g in NED, shape (n, 3), m/s^2
#: (:meth:`gravfg.maps.GravityDatabase.gravity_disturbance` has this contract).
Disturbance = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

#: Half the central-difference step of the velocity in the kinematic specific force that sets
#: the bank, s: truncation (0.5 s)^2/6 |d^3 v/dt^3| < 1e-15 m/s^2 on a geodesic, rounding
#: ~1e-14 m/s^2.
_DV_HALF_STEP_S = 0.5


def route_geometry(route: Route) -> tuple[float, float]:
    """Initial azimuth (rad) and length (m) of the route's geodesic, or of its path.

    With waypoints: the azimuth towards the first one and the length of the flown path
    (legs and turns, :func:`gravfg.sim.manoeuvre.route_plan`).
    """
    if route.waypoints:
        w = route.waypoints[0]
        az, _, _ = _GEOD.inv(route.start_lon_deg, route.start_lat_deg, w[1], w[0])
        return math.radians(az), float(manoeuvre.route_plan(route).length_m)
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


def route_states(route: Route, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, NED velocity and heading of the truth at times ``t``, for any route.

    :func:`geodesic_states` for the straight route; the manoeuvring truth's (turbulence
    included) otherwise, heading ``atan2(v_E, v_N)`` of its velocity.
    """
    if not manoeuvre.is_manoeuvring(route):
        return geodesic_states(route, t)
    kin = manoeuvre.kinematics(route, np.asarray(t, float))
    return kin.lla, kin.v_n, np.arctan2(kin.v_n[:, 1], kin.v_n[:, 0])


@njit(cache=True)
def _inverse_mechanization(lla, v, C, dt, dg_e, spe, f_out, w_out):
    """Ideal IMU for each interval k -> k+1: the exact inverse of :func:`gravfg.strapdown._step`.

    ``dg_e`` (one row per ``spe`` steps, NED, m/s^2) is the gravity disturbance the
    accelerometers feel beyond the strapdown's normal gravity, linear between its rows and taken
    at mid-interval (the interval mean of the linear interpolant); an empty ``dg_e`` is none.
    """
    R_nav = np.empty((3, 3))
    R_half = np.empty((3, 3))
    T = np.empty((3, 3))
    C_bb = np.empty((3, 3))
    has_dg = dg_e.shape[0] > 0
    for k in range(lla.shape[0] - 1):
        g, w_ie, w_en = gravity_and_rates(lla[k, 0], lla[k, 2], v[k, 0], v[k, 1])
        if has_dg:
            j = k // spe
            u = (k - j * spe + 0.5) / spe
            for c in range(3):
                g[c] += (1.0 - u) * dg_e[j, c] + u * dg_e[j + 1, c]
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


@njit(cache=True)
def _track_force(lla, v, dv_dt, heading, out):
    """Kinematic specific force with normal gravity in the level track frame: (f_y, f_z) per row.

    ``f_n = dv_n/dt - gamma_n + (2 omega_ie_n + omega_en_n) x v_n``, then
    ``f_y = -sin(heading) f_N + cos(heading) f_E`` (right of the track) and ``f_z = f_D``.
    """
    for j in range(lla.shape[0]):
        g, w_ie, w_en = gravity_and_rates(lla[j, 0], lla[j, 2], v[j, 0], v[j, 1])
        f = dv_dt[j] - g + np.cross(2.0 * w_ie + w_en, v[j])
        out[j, 0] = -math.sin(heading[j]) * f[0] + math.cos(heading[j]) * f[1]
        out[j, 1] = f[2]


@njit(cache=True)
def _bank(C, f_knots, dg_e, spe):
    """Roll each ``C_nb = R_z(heading)`` (in place) so the felt lateral specific force vanishes.

    ``f_knots`` (row i: second i - 1, from -1 to the last second + 1) holds the kinematic
    (f_y, f_z) of :func:`_track_force`, interpolated to the step by a cubic Hermite spline with
    central-difference slopes (C^1 in time: a smooth roll rate); the gravity disturbance
    ``dg_e`` (per second, linear between; empty: none) is subtracted, as the IMU feels it. Then
    ``tan(phi) = f_y / (-f_z)`` and ``C_nb = R_z(heading) R_x(phi)``.
    """
    has_dg = dg_e.shape[0] > 0
    n_sec = f_knots.shape[0] - 3
    for k in range(C.shape[0]):
        j = min(k // spe, n_sec - 1)
        u = (k - j * spe) / spe
        u2 = u * u
        u3 = u2 * u
        h00 = 2.0 * u3 - 3.0 * u2 + 1.0
        h10 = u3 - 2.0 * u2 + u
        h01 = -2.0 * u3 + 3.0 * u2
        h11 = u3 - u2
        i = j + 1  # knot of second j
        fy = 0.0
        fz = 0.0
        for c in range(2):
            m0 = 0.5 * (f_knots[i + 1, c] - f_knots[i - 1, c])
            m1 = 0.5 * (f_knots[i + 2, c] - f_knots[i, c])
            val = h00 * f_knots[i, c] + h10 * m0 + h01 * f_knots[i + 1, c] + h11 * m1
            if c == 0:
                fy = val
            else:
                fz = val
        ch = C[k, 0, 0]  # cos and sin of the heading
        sh = C[k, 1, 0]
        if has_dg:
            dn = (1.0 - u) * dg_e[j, 0] + u * dg_e[j + 1, 0]
            de = (1.0 - u) * dg_e[j, 1] + u * dg_e[j + 1, 1]
            dd = (1.0 - u) * dg_e[j, 2] + u * dg_e[j + 1, 2]
            fy -= -sh * dn + ch * de
            fz -= dd
        r = math.sqrt(fy * fy + fz * fz)
        cp = -fz / r
        sp = fy / r
        # R_z(psi) R_x(phi) = [[c, -s cp, s sp], [s, c cp, -c sp], [0, sp, cp]]
        C[k, 0, 1] = -sh * cp
        C[k, 0, 2] = sh * sp
        C[k, 1, 1] = ch * cp
        C[k, 1, 2] = -ch * sp
        C[k, 2, 1] = sp
        C[k, 2, 2] = cp


def _sample_disturbance(disturbance: Disturbance, lla: np.ndarray) -> np.ndarray:
    """The disturbance at the 1 Hz true positions, checked: shape (n, 3), finite, float."""
    n = lla.shape[0]
    # its own errors (a map's OutsideCoverageError) pass through: they name the point
    dg = np.asarray(disturbance(lla[:, 0].copy(), lla[:, 1].copy(), lla[:, 2].copy()), float)
    if dg.shape != (n, 3):
        raise ValueError(
            f"disturbance {disturbance!r} returned shape {dg.shape}: expected ({n}, 3) "
            "(NED, m/s^2, one row per point)"
        )
    if not np.all(np.isfinite(dg)):
        bad = int(np.argmax(~np.all(np.isfinite(dg), axis=1)))
        raise ValueError(
            f"disturbance {disturbance!r} is not finite at second {bad} of the route "
            f"(lat {math.degrees(lla[bad, 0]):.4f} deg, lon {math.degrees(lla[bad, 1]):.4f} deg)"
        )
    return np.ascontiguousarray(dg)


def generate(
    route: Route,
    ins: Ins,
    *,
    attitude: str | None = None,
    disturbance: Disturbance | None = None,
) -> Truth:
    """Build the truth for a route at the IMU rate (cached per process: it is deterministic).

    Parameters
    ----------
    route : Route
        Route configuration (end points, height, speed, optional duration limit).
    ins : Ins
        Only ``rate_hz`` is used.
    attitude : {"wings_level", "coordinated"}, optional
        ``[world] attitude``: level with heading along track (the paper), or banked so that the
        body-frame lateral specific force the IMU feels vanishes (about -0.07 deg, left wing
        down, on the paper's route; pitch stays 0). Module docstring. A route with waypoints or
        turbulence is flown coordinated only. Default: ``"wings_level"`` for the straight
        route, ``"coordinated"`` for a manoeuvring one (positions and velocities are the same
        in every world, so a caller that wants them need not know the world).
    disturbance : callable or None
        ``[world] imu_gravity = "full"``: ``disturbance(lat_rad, lon_rad, h_m)`` -> (n, 3)
        gravity disturbance delta_g (NED, m/s^2) at the true positions, e.g.
        ``GravityDatabase.gravity_disturbance``; the IMU feels ``gamma + delta_g``. None
        (``"normal"``): normal gravity only. Sampled once per second of flight (every 100 m
        at 100 m/s) at the true position and linear in time between samples (the mean over an
        IMU interval is the value at its middle), so the felt disturbance errs from the field
        along the track by at most ``(V T)^2 / 8 max|d^2 delta_g / ds^2|`` (V speed, T = 1 s,
        s distance along track): 1.5e-7 m/s^2 (0.015 mGal) for a 30 mGal sinusoid of 10 km
        wavelength; for the EGM2008 grid along the paper's route (up to 52 mGal) 2.7e-9 m/s^2
        measured against 10 Hz samples, the bound with its third derivatives of the potential
        (~ |grad_h dg_z/dz| <= 4.1 E/km) 5e-9 m/s^2. Either is far below the accelerometer
        bias of Table 1 (30 micro-g = 3e-4 m/s^2); 1 Hz costs a 11,371-point lookup a flight.
        The callable enters the cache key by identity (a bound method by its object and
        function): pass the same one to share the truth.

    Returns
    -------
    Truth
        ``lla`` and ``v_n`` are the same in every world; ``C_nb``, ``f_ib_b`` and
        ``omega_ib_b`` follow ``attitude`` and ``disturbance``. The defaults give the paper's
        truth bit for bit.

    Raises
    ------
    ValueError
        A non-integer IMU rate, an unknown ``attitude``, or a disturbance of the wrong shape or
        not finite on the route (the disturbance's own errors, e.g. a map's
        ``OutsideCoverageError``, pass through).
    """
    manoeuvring = manoeuvre.is_manoeuvring(route)
    if attitude is None:
        attitude = "coordinated" if manoeuvring else "wings_level"
    if attitude not in ATTITUDES:
        raise ValueError(f"attitude = {attitude!r}: expected one of {', '.join(ATTITUDES)}")
    if manoeuvring and attitude != "coordinated":
        raise ValueError(
            f"attitude = {attitude!r}: a route with waypoints or turbulence is flown "
            "coordinated (attitude = 'coordinated')"
        )
    return _generate(route, ins, attitude, disturbance)


@functools.lru_cache(maxsize=4)
def _generate(route: Route, ins: Ins, attitude: str, disturbance: Disturbance | None) -> Truth:
    n_sec = flown_seconds(route)
    spe = int(round(ins.rate_hz))
    if abs(spe - ins.rate_hz) > 1e-9:
        raise ValueError(f"ins.rate_hz = {ins.rate_hz}: expected an integer rate in Hz")
    dt = 1.0 / spe
    t_fine = np.arange(n_sec * spe + 1) * dt
    sel = slice(None, None, spe)
    if manoeuvre.is_manoeuvring(route):
        kin = manoeuvre.kinematics(route, t_fine, spe)
        lla, v_n = kin.lla, kin.v_n
        if disturbance is None:
            dg_e, felt = np.empty((0, 3)), None
        else:
            dg_e = _sample_disturbance(disturbance, lla[sel])
            felt = _felt_at_steps(dg_e, spe)
        C_nb = manoeuvre.attitude(kin, felt)
        return _finish(route, n_sec, dt, spe, lla, v_n, C_nb, dg_e)
    lla, v_n, heading = geodesic_states(route, t_fine)
    C_nb = yaw_to_C_nb(heading)
    if disturbance is None:
        dg_e = np.empty((0, 3))
    else:
        dg_e = _sample_disturbance(disturbance, lla[sel])
    if attitude == "coordinated" and n_sec > 0:
        # knots at seconds -1 .. n_sec + 1 (the geodesic extends past both ends), the velocity
        # differentiated centrally over +-0.5 s of the analytic geodesic
        t_k = np.arange(-1.0, n_sec + 2.0)
        h = _DV_HALF_STEP_S
        lla_k, v_k, hd_k = geodesic_states(route, t_k)
        _, v_lo, _ = geodesic_states(route, t_k - h)
        _, v_hi, _ = geodesic_states(route, t_k + h)
        f_knots = np.empty((t_k.size, 2))
        _track_force(lla_k, v_k, (v_hi - v_lo) / (2.0 * h), hd_k, f_knots)
        _bank(C_nb, f_knots, dg_e, spe)
    return _finish(route, n_sec, dt, spe, lla, v_n, C_nb, dg_e)


def _felt_at_steps(dg_e: np.ndarray, spe: int) -> np.ndarray:
    """The 1 Hz felt disturbance at every IMU step, linear between seconds (as the IMU's)."""
    n_sec = dg_e.shape[0] - 1
    k = np.arange(n_sec * spe + 1)
    j = np.minimum(k // spe, max(n_sec - 1, 0))
    u = ((k - j * spe) / spe)[:, None]
    nxt = np.minimum(j + 1, n_sec)
    return (1.0 - u) * dg_e[j] + u * dg_e[nxt]


def _finish(route, n_sec, dt, spe, lla, v_n, C_nb, dg_e) -> Truth:
    """The ideal IMU along the IMU-rate states, and the 1 Hz truth."""
    sel = slice(None, None, spe)
    n = lla.shape[0] - 1
    f = np.empty((n, 3))
    w = np.empty((n, 3))
    _inverse_mechanization(lla, v_n, C_nb, dt, dg_e, spe, f, w)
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


generate.cache_clear = _generate.cache_clear  # type: ignore[attr-defined]
generate.cache_info = _generate.cache_info  # type: ignore[attr-defined]
