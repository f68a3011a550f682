"""Paths on the WGS84 ellipsoid: geodesic legs through waypoints, joined by ramped turns.

A route through waypoints ``P_0`` (start), ``P_1 .. P_n`` (the waypoints), ``P_n+1`` (end) is
flown as geodesic legs (pyproj.Geod, as the straight route) joined by *fly-by* turns: the turn
at ``P_i`` starts on the inbound geodesic a lead distance before ``P_i`` and ends on the
outbound geodesic as far after it, never passing through ``P_i`` itself. Every leg after a
turn is the geodesic that passes exactly through the next point.

Turns. The horizontal path is defined by its geodesic curvature ``kappa(s)`` (s: arc length
over the ellipsoid surface, m; positive turns right, i.e. clockwise seen from above):

    d(lat)/ds   = cos(az) / R_N(lat)
    d(lon)/ds   = sin(az) / (R_E(lat) cos(lat))
    d(az)/ds    = sin(az) tan(lat) / R_E(lat) + kappa(s)

``kappa = 0`` is the geodesic equation on an ellipsoid of revolution (Clairaut's relation
``R_E cos(lat) sin(az) = const`` differentiated; R_E the prime-vertical radius). A turn is a
ramp-in of length ``L_r``, an arc of constant curvature ``kappa_m`` and length ``L_c``, and a
ramp-out: ``kappa = kappa_m S(u)`` on the ramp-in (u from 0 to 1), ``kappa_m`` on the arc,
``kappa_m S(1 - u)`` on the ramp-out, with the smootherstep ``S(u) = 6u^5 - 15u^4 + 10u^3``
(``S' = S'' = 0`` at both ends). The curvature is C^2, so the heading is C^3 and the position
C^4 in s: a clothoid-like entry whose bank is continuous, its roll rate C^1 and bounded.
The heading change of a turn is ``kappa_m (L_r + L_c)``.

A coordinated turn at ground speed V and bank phi has curvature ``kappa = g tan(phi) / V^2``
(lift tilted by phi balances gravity vertically and supplies the centripetal force
``V^2 kappa = g tan(phi)``; radius ``V^2 / (g tan(phi))``, rate ``g tan(phi) / V``: e.g.
Etkin & Reid, Dynamics of Flight, 3rd ed., sec. 6.5; Stevens & Lewis, Aircraft Control and
Simulation, 2nd ed., sec. 3.6). The design bank ``phi_d`` keeps a margin below
``bank_limit_deg`` for what the truth's coordinated bank adds (Coriolis ``2 Omega V``, the
height's ``(R + h) / R`` and the Earth's curvature ``V^2 / R`` in the vertical): ``tan(phi_d) =
tan(phi_max) (1 - 5e-3) (1 - V^2 / (g R)) - 2 Omega V / g`` with g the route's smallest normal
gravity. With ``T = tan(phi_d)`` the bank along a ramp is ``atan(T S(u))``, its roll rate
``T S'(u) (V / L_r) / (1 + T^2 S(u)^2)``; ``L_r`` makes its peak 98 % of
``roll_rate_deg_s``. A turn too small for two full ramps keeps ``L_r`` and flies a smaller
peak curvature ``|Delta| / L_r`` (no arc).

The lead distance of a turn of heading change ``Delta`` is that of the same curvature profile
on a plane (the turn is symmetric; its tangents meet at ``P_i``): ``d = y_e / sin|Delta|``
with ``(x_e, y_e)`` the end of the planar curve (Gauss-Legendre quadrature). On the ellipsoid
:func:`plan` integrates the turn (scipy's DOP853, relative tolerance 1e-13, dense output) from
the inbound leg and adjusts the heading change (secant iteration, to 1e-14 rad) so that the
geodesic leaving the turn passes through the next point. The planar lead is right to
``(d / R)^2 d``, a millimetre for kilometre turns; the adjustment is of that order.

Heights. Each waypoint gives the height at which it is passed; the start is at the route's
``height_m`` and the end at the last waypoint's height. A height change between ``P_j`` and
``P_j+1`` is flown on that leg, starting where the turn at ``P_j`` ends (at the start for the
first leg): the climb rate ramps up by a smootherstep over ``T_t``, holds ``climb_rate_mps``,
and ramps down (h is C^3 in s). ``T_t = (15/8) c / a_v`` keeps the vertical acceleration at
most ``a_v`` = :data:`CLIMB_ACCEL_MPS2` (0.05 g, a gentle pitch-over); a change too small to
reach the full rate climbs at ``sqrt(|dh| a_v / (15/8))``. Legs are flown at constant ground
speed over the ellipsoid surface, so a climb lengthens no leg.

:func:`design` checks a route from its waypoints alone (planar turns, the polyline of
geodesics between the points; no integration) and is what the scenario loader calls;
:func:`plan` builds the path and :meth:`Plan.evaluate` gives its states at any arc length;
:func:`max_latitude_deg` finds the most extreme latitude of the geodesics through the points
(the scenario loader's check against the pole).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from gravfg.earth.geodesy import E2, OMEGA_E, A
from gravfg.earth.gravity import GAMMA_E

#: Largest heading change of one fly-by turn, deg: its lead distance grows as tan(Delta / 2)
#: (3.7 turn radii at 150 deg); a reversal needs two waypoints.
MAX_TURN_DEG = 150.0
#: Largest vertical acceleration of a climb's entry and exit, m/s^2 (about 0.05 g).
CLIMB_ACCEL_MPS2 = 0.5
#: Fraction of ``roll_rate_deg_s`` the ramps are designed for.
ROLL_RATE_MARGIN = 0.98
#: Relative margin of the design bank's tangent below the limit (module docstring).
BANK_MARGIN = 5e-3
#: Peak of the smootherstep's slope, S'(1/2).
_S1_MAX = 15.0 / 8.0
#: Relative and absolute tolerances of the turn integration (lat, lon, az in rad).
_RTOL = 1e-13
_ATOL = 1e-15
#: How well a turn's exit geodesic is aimed at the next point, rad (0.1 micrometre at 100 km).
_AIM_TOL = 1e-12

_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)


class PathError(ValueError):
    """A route that cannot be flown; ``what`` names the limiting setting."""

    def __init__(self, message: str, what: str = "waypoints"):
        super().__init__(message)
        self.what = what


# --------------------------------------------------------------------------------------------
# The smootherstep and its integral
# --------------------------------------------------------------------------------------------


def smootherstep(u):
    """``S(u) = 6u^5 - 15u^4 + 10u^3``, and 0 / 1 outside [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def smootherstep_slope(u):
    """``S'(u) = 30 u^2 (1 - u)^2`` on [0, 1], 0 outside."""
    u = np.clip(u, 0.0, 1.0)
    return 30.0 * u * u * (1.0 - u) ** 2


def smootherstep_integral(u):
    """``I(u) = int_0^u S = u^4 (5/2 - 3u + u^2)`` on [0, 1] (``I(1) = 1/2``)."""
    u = np.clip(u, 0.0, 1.0)
    return u**4 * (2.5 + u * (-3.0 + u))


# --------------------------------------------------------------------------------------------
# Turn and climb profiles
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TurnProfile:
    """The curvature profile of one turn (planar quantities; module docstring).

    Attributes
    ----------
    delta : float
        Signed heading change, rad (positive: right).
    kappa : float
        Signed peak geodesic curvature, 1/m.
    ramp_m, arc_m : float
        Lengths of each ramp and of the arc, m.
    lead_m : float
        Distance from the turn's start to the waypoint along the inbound leg (and from the
        waypoint to its end along the outbound one), m.
    """

    delta: float
    kappa: float
    ramp_m: float
    arc_m: float
    lead_m: float

    @property
    def length_m(self) -> float:
        """Arc length of the turn, m."""
        return 2.0 * self.ramp_m + self.arc_m

    def curvature(self, sigma: np.ndarray) -> np.ndarray:
        """Geodesic curvature at ``sigma`` metres from the turn's start, 1/m."""
        sigma = np.asarray(sigma, float)
        lr, lc = self.ramp_m, self.arc_m
        up = smootherstep(sigma / lr)
        down = smootherstep((self.length_m - sigma) / lr)
        return self.kappa * np.where(sigma < lr + 0.5 * lc, up, down)

    def heading(self, sigma: np.ndarray) -> np.ndarray:
        """Heading change from the turn's start at ``sigma``, planar, rad."""
        sigma = np.asarray(sigma, float)
        lr, lc, k = self.ramp_m, self.arc_m, self.kappa
        ramp_in = k * lr * smootherstep_integral(sigma / lr)
        arc = k * (0.5 * lr + np.clip(sigma - lr, 0.0, lc))
        u = np.clip((sigma - lr - lc) / lr, 0.0, 1.0)
        ramp_out = k * lr * (u - smootherstep_integral(u))
        return np.where(sigma <= lr, ramp_in, arc + ramp_out)


def design_bank_tan(bank_limit_deg: float, speed_mps: float, g_min: float) -> float:
    """``tan`` of the design bank: the limit less the Coriolis, height and curvature margins."""
    v = speed_mps
    return (
        math.tan(math.radians(bank_limit_deg))
        * (1.0 - BANK_MARGIN)
        * (1.0 - v * v / (g_min * 6.3e6))
        - 2.0 * OMEGA_E * v / g_min
    )


def ramp_length(tan_bank: float, speed_mps: float, roll_rate_deg_s: float) -> float:
    """Length of a curvature ramp to ``tan_bank`` that keeps the roll rate in its limit, m."""
    u = np.linspace(0.0, 1.0, 4001)
    s = smootherstep(u)
    peak = float(np.max(tan_bank * smootherstep_slope(u) / (1.0 + (tan_bank * s) ** 2)))
    return speed_mps * peak / (ROLL_RATE_MARGIN * math.radians(roll_rate_deg_s))


def turn_profile(delta: float, kappa_max: float, ramp_m: float) -> TurnProfile:
    """The profile of a turn of heading change ``delta`` (rad) at most ``kappa_max`` (1/m).

    Two ramps of ``ramp_m`` and an arc at ``kappa_max``; a turn smaller than the two ramps turn
    alone (``kappa_max ramp_m``) has no arc and a lower peak curvature. The lead distance is
    that of the planar curve.
    """
    mag = abs(delta)
    sign = 1.0 if delta >= 0 else -1.0
    if mag >= kappa_max * ramp_m:
        k, arc = kappa_max, mag / kappa_max - ramp_m
    else:
        k, arc = mag / ramp_m, 0.0
    prof = TurnProfile(delta, sign * k, ramp_m, arc, 0.0)
    # planar end point by Gauss-Legendre over each piece (heading a polynomial in sigma)
    xe = ye = 0.0
    for a, b in ((0.0, ramp_m), (ramp_m, ramp_m + arc), (ramp_m + arc, prof.length_m)):
        if b <= a:
            continue
        sig = 0.5 * (b - a) * _GL_X + 0.5 * (a + b)
        th = np.abs(prof.heading(sig))
        xe += 0.5 * (b - a) * float(np.dot(_GL_W, np.cos(th)))
        ye += 0.5 * (b - a) * float(np.dot(_GL_W, np.sin(th)))
    lead = ye / math.sin(mag) if mag > 1e-12 else 0.5 * prof.length_m
    return TurnProfile(delta, sign * k, ramp_m, arc, lead)


@dataclass(frozen=True)
class Climb:
    """One height change on a leg: smootherstep ramps of the climb rate around a steady part.

    Attributes
    ----------
    s0 : float
        Arc length where the climb starts, m.
    ramp_m, steady_m : float
        Horizontal length of each ramp and of the steady part, m.
    h0, dh : float
        Height before, and the change, m.
    """

    s0: float
    ramp_m: float
    steady_m: float
    h0: float
    dh: float

    @property
    def length_m(self) -> float:
        """Horizontal length of the climb, m."""
        return 2.0 * self.ramp_m + self.steady_m

    @property
    def slope(self) -> float:
        """dh/ds of the steady part (the climb rate over the ground speed)."""
        return self.dh / (self.ramp_m + self.steady_m)


def climb_profile(s0: float, h0: float, dh: float, speed_mps: float, rate_mps: float) -> Climb:
    """A climb (or descent) of ``dh`` metres from ``s0`` at ``rate_mps`` (module docstring)."""
    if dh == 0.0:
        return Climb(s0, 0.0, 0.0, h0, 0.0)
    rate = min(rate_mps, math.sqrt(abs(dh) * CLIMB_ACCEL_MPS2 / _S1_MAX))
    t_ramp = _S1_MAX * rate / CLIMB_ACCEL_MPS2
    t_steady = max(abs(dh) / rate - t_ramp, 0.0)
    return Climb(s0, speed_mps * t_ramp, speed_mps * t_steady, h0, dh)


def _climb_eval(c: Climb, s: np.ndarray, h, dh, d2h) -> None:
    """Add the climb's height and its first two s-derivatives at ``s`` (in place)."""
    if c.dh == 0.0:
        return
    k, lr, ls = c.slope, c.ramp_m, c.steady_m
    x = s - c.s0
    u_in = x / lr
    u_out = (x - lr - ls) / lr
    h += k * lr * smootherstep_integral(u_in)
    h += k * np.clip(x - lr, 0.0, ls)
    u = np.clip(u_out, 0.0, 1.0)
    h += k * lr * (u - smootherstep_integral(u))
    rising = x < lr + 0.5 * ls
    dh += k * np.where(rising, smootherstep(u_in), smootherstep(1.0 - u_out))
    d2h += (k / lr) * np.where(rising, smootherstep_slope(u_in), -smootherstep_slope(1.0 - u_out))


# --------------------------------------------------------------------------------------------
# Design from the waypoints alone (the scenario loader's check)
# --------------------------------------------------------------------------------------------


def _geod():
    from pyproj import Geod

    return Geod(ellps="WGS84")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Design:
    """A route's turns and climbs as designed from its points (planar turns).

    Attributes
    ----------
    legs_m : tuple of float
        Geodesic distance between consecutive points, m.
    turns : tuple of TurnProfile or None
        The turn at each waypoint (None where the route goes straight on).
    climbs_m : tuple of float
        Horizontal length of each leg's climb (0: level), m.
    length_m : float
        Length of the flown path, m (planar turns).
    kappa_max : float
        Curvature of a full-bank turn, 1/m.
    ramp_m : float
        Length of every turn's curvature ramps, m.
    """

    legs_m: tuple
    turns: tuple
    climbs_m: tuple
    length_m: float
    kappa_max: float
    ramp_m: float


def _point_label(i: int, n: int, pts) -> str:
    lat, lon = pts[i][0], pts[i][1]
    name = "the start" if i == 0 else "the end" if i == n - 1 else f"waypoint {i}"
    return f"{name} ({lat:g}, {lon:g})"


@functools.lru_cache(maxsize=64)
def design(
    points: tuple,
    speed_mps: float,
    bank_limit_deg: float,
    roll_rate_deg_s: float,
    climb_rate_mps: float,
) -> Design:
    """Check that a route through ``points`` can be flown, and design its turns and climbs.

    Parameters
    ----------
    points : tuple of (lat_deg, lon_deg, height_m)
        Start, waypoints, end (the end's height is the last waypoint's).
    speed_mps : float
        Ground speed over the ellipsoid surface, m/s.
    bank_limit_deg, roll_rate_deg_s, climb_rate_mps : float
        The aircraft's limits (module docstring).

    Returns
    -------
    Design

    Raises
    ------
    PathError
        Two consecutive points closer than 1 m, a turn of more than :data:`MAX_TURN_DEG`, or a
        leg too short for its turns and climb; the message names the points and the lengths,
        ``what`` the key to change.
    """
    n = len(points)
    geod = _geod()
    heights = [p[2] for p in points]
    heights[-1] = heights[-2]  # the end is reached at the last waypoint's height
    h_max = max(heights)
    g_min = GAMMA_E * (1.0 - 2.0 * max(h_max, 0.0) / A)  # at the equator, free-air in height
    tan_d = design_bank_tan(bank_limit_deg, speed_mps, g_min)
    if tan_d <= 0.0:
        raise PathError(
            f"at speed_mps = {speed_mps:g} the Coriolis force alone needs more bank than "
            f"bank_limit_deg = {bank_limit_deg:g}: expected a larger bank limit or a lower speed",
            "bank_limit_deg",
        )
    kappa_max = tan_d * g_min / speed_mps**2
    ramp = ramp_length(tan_d, speed_mps, roll_rate_deg_s)
    legs, fwd_az, back_az = [], [], []
    for i in range(n - 1):
        (la1, lo1, _), (la2, lo2, _) = points[i], points[i + 1]
        az12, az21, d = geod.inv(lo1, la1, lo2, la2)
        if not d >= 1.0:
            raise PathError(
                f"{_point_label(i, n, points)} and {_point_label(i + 1, n, points)} are "
                f"{d:.3g} m apart: expected distinct points"
            )
        legs.append(float(d))
        fwd_az.append(math.radians(az12))
        back_az.append(math.radians(az21) + math.pi)  # forward azimuth on arrival
    turns = [None]
    for i in range(1, n - 1):
        delta = _wrap(fwd_az[i] - back_az[i - 1])
        if abs(delta) > math.radians(MAX_TURN_DEG):
            raise PathError(
                f"the turn at {_point_label(i, n, points)} changes the heading by "
                f"{math.degrees(delta):.1f} deg: expected at most {MAX_TURN_DEG:g} deg per "
                "waypoint (a fly-by turn's lead grows as tan(delta / 2)); add a waypoint to "
                "split it"
            )
        turns.append(turn_profile(delta, kappa_max, ramp) if abs(delta) > 1e-9 else None)
    turns.append(None)
    climbs, length = [], 0.0
    for j in range(n - 1):
        h_to = heights[j + 1]
        c = climb_profile(0.0, heights[j], h_to - heights[j], speed_mps, climb_rate_mps)
        climbs.append(c.length_m)
        lead_out = turns[j].lead_m if turns[j] else 0.0
        lead_in = turns[j + 1].lead_m if turns[j + 1] else 0.0
        need = lead_out + c.length_m + lead_in
        if need > legs[j]:
            parts = []
            if lead_out:
                parts.append(f"{lead_out / 1e3:.2f} km leaving the turn at its start")
            if c.length_m:
                parts.append(
                    f"{c.length_m / 1e3:.2f} km to change height from {heights[j]:g} to "
                    f"{h_to:g} m (climb_rate_mps = {climb_rate_mps:g})"
                )
            if lead_in:
                parts.append(f"{lead_in / 1e3:.2f} km entering the turn at its end")
            what = "climb_rate_mps" if c.length_m > max(lead_out, lead_in) else "waypoints"
            raise PathError(
                f"the leg from {_point_label(j, n, points)} to "
                f"{_point_label(j + 1, n, points)} is {legs[j] / 1e3:.2f} km long, but it "
                f"needs {need / 1e3:.2f} km: " + ", ".join(parts) + " (turns at "
                f"bank_limit_deg = {bank_limit_deg:g}, roll_rate_deg_s = {roll_rate_deg_s:g}, "
                f"speed_mps = {speed_mps:g}: radius {1e-3 / kappa_max:.2f} km): expected "
                "waypoints further apart, smaller turns, a steeper bank or climb, or a "
                "lower speed",
                what,
            )
        length += legs[j] - lead_out - lead_in
    length += sum(t.length_m for t in turns if t)
    return Design(
        tuple(legs), tuple(turns), tuple(climbs), float(length), float(kappa_max), float(ramp)
    )


def max_latitude_deg(points, budget_m: float = math.inf) -> tuple[float, float, float]:
    """The flown route's length (m), its most extreme latitude (deg) and where (m from start).

    The route is the geodesic between ``points[0]`` and ``points[-1]`` or, with points
    between, the geodesics joining consecutive points (the turns cut the corners by at most a
    few kilometres, which moves no latitude extreme that matters for a limit; the length here
    is along the geodesics). The latitude is the one of largest magnitude (signed). The flown
    part is the route's first ``budget_m`` metres. Each geodesic is sampled every 10 km
    (pyproj.Geod), then around its extreme every 5 m.

    Parameters
    ----------
    points : sequence of (lat_deg, lon_deg, ...)
        Start, the points flown by, end; anything after a point's longitude is ignored.
    budget_m : float
        Length flown, m (``math.inf``: the whole route).

    Returns
    -------
    flown_m : float
        Length of the flown part, m.
    lat_deg : float
        Its latitude of largest magnitude, deg.
    at_m : float
        Where it is reached, m from the start.
    """
    geod = _geod()
    if len(points) > 2:
        return _polyline_max_latitude_deg(geod, points, budget_m)
    (lat0, lon0), (lat1, lon1) = points[0][:2], points[-1][:2]
    az, _, length = geod.inv(lon0, lat0, lon1, lat1)
    flown = min(length, budget_m)
    if not flown > 0:
        return float(flown), float(lat0), 0.0
    lat, at = _geodesic_max_latitude(geod, lat0, lon0, az, flown)
    return float(flown), lat, at


def _geodesic_max_latitude(geod, lat0: float, lon0: float, az: float, flown: float):
    """Most extreme latitude (deg) on a geodesic's first ``flown`` metres, and where (m)."""

    def lat_at(d: np.ndarray) -> np.ndarray:
        n = d.size
        _, lat, _ = geod.fwd(np.full(n, lon0), np.full(n, lat0), np.full(n, az), d)
        return np.asarray(lat, float)

    step = 10e3
    d = np.linspace(0.0, flown, max(2, math.ceil(flown / step) + 1))
    k = int(np.argmax(np.abs(lat_at(d))))
    lo, hi = d[max(k - 1, 0)], d[min(k + 1, d.size - 1)]
    fine = np.linspace(lo, hi, max(2, math.ceil((hi - lo) / 5.0) + 1))
    lat = lat_at(fine)
    j = int(np.argmax(np.abs(lat)))
    return float(lat[j]), float(fine[j])


def _polyline_max_latitude_deg(geod, points, budget_m: float) -> tuple[float, float, float]:
    """:func:`max_latitude_deg` along the geodesics between more than two points."""
    pts = [(p[0], p[1]) for p in points]
    total, best, best_at = 0.0, float(pts[0][0]), 0.0
    for (la1, lo1), (la2, lo2) in zip(pts[:-1], pts[1:], strict=True):
        az, _, length = geod.inv(lo1, la1, lo2, la2)
        flown = min(length, budget_m - total)
        if not flown > 0:
            break
        lat, at = _geodesic_max_latitude(geod, la1, lo1, az, flown)
        if abs(lat) > abs(best):
            best, best_at = lat, total + at
        total += flown
    return float(total), best, best_at


# --------------------------------------------------------------------------------------------
# The path on the ellipsoid
# --------------------------------------------------------------------------------------------


def radii_slopes(lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slopes of the radii of curvature, dR_N/dlat and dR_E/dlat, m/rad."""
    s = np.sin(lat)
    c = np.cos(lat)
    w = 1.0 - E2 * s * s
    return 3.0 * A * (1.0 - E2) * E2 * s * c / w**2.5, A * E2 * s * c / w**1.5


@dataclass(frozen=True)
class _Leg:
    s0: float
    lat0_deg: float
    lon0_deg: float
    az0_deg: float


@dataclass(frozen=True)
class _Turn:
    s0: float
    profile: TurnProfile
    pieces: tuple  # (sigma_begin, sigma_end, dense solution of (lat, lon, az)) per piece


@dataclass(frozen=True)
class PathState:
    """A path's state at arc lengths s (module docstring), each shape (k,).

    ``lat``, ``lon`` (rad), ``az`` (rad, forward azimuth of the path), ``kappa`` (geodesic
    curvature, 1/m), ``h`` (m) and its derivatives ``dh`` (dh/ds) and ``d2h`` (d^2h/ds^2, 1/m).
    """

    lat: np.ndarray
    lon: np.ndarray
    az: np.ndarray
    kappa: np.ndarray
    h: np.ndarray
    dh: np.ndarray
    d2h: np.ndarray


@dataclass(frozen=True)
class Plan:
    """A route through waypoints on the ellipsoid (:func:`plan`).

    Attributes
    ----------
    length_m : float
        Arc length from the start to the end point, m.
    segments : tuple
        Legs and turns in order of their start ``s0``; the first leg extends backwards and the
        last one forwards, so :meth:`evaluate` is defined for every s.
    climbs : tuple of Climb
    h_start : float
        Height at the start, m.
    """

    length_m: float
    segments: tuple
    climbs: tuple
    h_start: float

    @property
    def turns(self) -> tuple:
        """The turns, in order: (start arc length m, :class:`TurnProfile`)."""
        return tuple((seg.s0, seg.profile) for seg in self.segments if isinstance(seg, _Turn))

    def evaluate(self, s: np.ndarray) -> PathState:
        """The path's state at arc lengths ``s`` (m from the start; any real value)."""
        s = np.atleast_1d(np.asarray(s, float))
        k = s.size
        lat, lon, az, kap = (np.empty(k) for _ in range(4))
        starts = np.array([seg.s0 for seg in self.segments])
        which = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(starts) - 1)
        geod = _geod()
        for j in np.unique(which):
            m = which == j
            seg = self.segments[j]
            d = s[m] - seg.s0
            if isinstance(seg, _Leg):
                n = d.size
                lo, la, baz = geod.fwd(
                    np.full(n, seg.lon0_deg), np.full(n, seg.lat0_deg), np.full(n, seg.az0_deg), d
                )
                lat[m] = np.radians(la)
                lon[m] = np.radians(lo)
                az[m] = np.radians(np.asarray(baz)) + math.pi
                kap[m] = 0.0
            else:
                out = np.empty((3, d.size))
                for a, b, sol in seg.pieces:
                    mm = (d >= a) & (d <= b) if b == seg.pieces[-1][1] else (d >= a) & (d < b)
                    if mm.any():
                        out[:, mm] = sol(d[mm])
                lat[m], lon[m], az[m] = out
                kap[m] = seg.profile.curvature(d)
        h = np.full(k, self.h_start)
        dh = np.zeros(k)
        d2h = np.zeros(k)
        for c in self.climbs:
            _climb_eval(c, s, h, dh, d2h)
        far = np.abs(lon) > math.pi
        lon[far] = (lon[far] + math.pi) % (2.0 * math.pi) - math.pi
        return PathState(lat, lon, az, kap, h, dh, d2h)


def _integrate_turn(lat0: float, lon0: float, az0: float, prof: TurnProfile) -> tuple:
    """The turn's (lat, lon, az) pieces by DOP853 from its start state (all rad)."""
    from scipy.integrate import solve_ivp

    lr, lc, k, total = prof.ramp_m, prof.arc_m, prof.kappa, prof.length_m

    def kappa_in(sigma):
        u = min(max(sigma / lr, 0.0), 1.0)
        return k * u * u * u * (10.0 + u * (-15.0 + 6.0 * u))

    def kappa_out(sigma):
        return kappa_in(total - sigma)

    def rhs_of(kappa):
        def rhs(sigma, y):
            lat, _, az = y
            sl = math.sin(lat)
            cl = math.cos(lat)
            w2 = 1.0 - E2 * sl * sl
            r_e = A / math.sqrt(w2)
            r_n = A * (1.0 - E2) / (w2 * math.sqrt(w2))
            sa, ca = math.sin(az), math.cos(az)
            return [ca / r_n, sa / (r_e * cl), sa * sl / (cl * r_e) + kappa(sigma)]

        return rhs

    bounds = [
        (0.0, lr, kappa_in),
        (lr, lr + lc, lambda sigma: k),
        (lr + lc, total, kappa_out),
    ]
    y = np.array([lat0, lon0, az0])
    pieces = []
    for a, b, kappa in bounds:
        if b <= a:
            continue
        sol = solve_ivp(
            rhs_of(kappa),
            (a, b),
            y,
            method="DOP853",
            rtol=_RTOL,
            atol=_ATOL,
            dense_output=True,
            max_step=max((b - a) / 8.0, 1.0),
        )
        if not sol.success:  # pragma: no cover - a smooth, bounded right-hand side
            raise PathError(f"the turn could not be integrated: {sol.message}")
        pieces.append((a, b, sol.sol))
        y = sol.y[:, -1]
    return tuple(pieces), y


@functools.lru_cache(maxsize=16)
def plan(
    points: tuple,
    speed_mps: float,
    bank_limit_deg: float,
    roll_rate_deg_s: float,
    climb_rate_mps: float,
) -> Plan:
    """The path through ``points`` (arguments as :func:`design`, which it calls first).

    Returns
    -------
    Plan

    Raises
    ------
    PathError
        As :func:`design`.
    """
    des = design(points, speed_mps, bank_limit_deg, roll_rate_deg_s, climb_rate_mps)
    geod = _geod()
    n = len(points)
    heights = [p[2] for p in points]
    heights[-1] = heights[-2]
    lat_c, lon_c = points[0][0], points[0][1]
    az_c = geod.inv(lon_c, lat_c, points[1][1], points[1][0])[0]
    ramp = des.ramp_m
    segments = [_Leg(0.0, lat_c, lon_c, az_c)]
    climbs = []
    s_leg = 0.0  # arc length at the current leg's start (lat_c, lon_c)
    climb_from = 0.0  # where the current leg's climb may start
    for i in range(1, n):
        la_w, lo_w = points[i][0], points[i][1]
        _, az21, dist = geod.inv(lon_c, lat_c, lo_w, la_w)
        climb = climb_profile(
            climb_from, heights[i - 1], heights[i] - heights[i - 1], speed_mps, climb_rate_mps
        )
        if climb.dh:
            climbs.append(climb)
        if i == n - 1:
            length = s_leg + dist
            break
        turn = des.turns[i]
        if turn is None:  # straight on: the same geodesic continues through the waypoint
            climb_from = s_leg + dist
            continue
        la_n, lo_n = points[i + 1][0], points[i + 1][1]
        az_in = math.radians(az21) + math.pi

        def aim(delta, dist=dist, la_n=la_n, lo_n=lo_n, lat_c=lat_c, lon_c=lon_c, az_c=az_c):
            prof = turn_profile(delta, des.kappa_max, ramp)
            ell = dist - prof.lead_m
            lo_s, la_s, baz = geod.fwd(lon_c, lat_c, az_c, ell)
            pieces, y = _integrate_turn(
                math.radians(la_s), math.radians(lo_s), math.radians(baz) + math.pi, prof
            )
            lat_e, lon_e, az_e = (float(v) for v in y)
            az_next = geod.inv(math.degrees(lon_e), math.degrees(lat_e), lo_n, la_n)[0]
            miss = _wrap(math.radians(az_next) - az_e)
            return miss, (prof, ell, pieces, lat_e, lon_e, az_e)

        x0 = _wrap(math.radians(geod.inv(lo_w, la_w, lo_n, la_n)[0]) - az_in)
        f0, res = aim(x0)
        best = (abs(f0), res)
        x1 = x0 + f0
        for _ in range(12):
            if best[0] < _AIM_TOL:
                break
            f1, res1 = aim(x1)
            if abs(f1) < best[0]:
                best = (abs(f1), res1)
            if f1 == f0:
                break
            x0, f0, x1 = x1, f1, x1 - f1 * (x1 - x0) / (f1 - f0)
        if best[0] > 1e-9:  # pragma: no cover - the planar lead is right to a millimetre
            raise PathError(
                f"the turn at waypoint {i} could not be aimed at the next point "
                f"(missed by {best[0]:.3g} rad)"
            )
        prof, ell, pieces, lat_e, lon_e, az_e = best[1]
        if s_leg + ell < climb_from + climb.length_m - 1e-6:  # pragma: no cover - design()
            raise PathError(f"the leg before waypoint {i} is too short for its turn and climb")
        s_turn = s_leg + ell
        segments.append(_Turn(s_turn, prof, pieces))
        s_leg = climb_from = s_turn + prof.length_m
        lat_c, lon_c, az_c = math.degrees(lat_e), math.degrees(lon_e), math.degrees(az_e)
        segments.append(_Leg(s_leg, lat_c, lon_c, az_c))
    return Plan(float(length), tuple(segments), tuple(climbs), float(heights[0]))
