"""The manoeuvring truth: waypoints, turns, climbs, turbulence.

Each check has a reference independent of the construction where one exists: pyproj's
geodesics (legs through the waypoints, the geodesic equation integrated with zero curvature),
the path's curvature measured from ECEF positions, the continuous kinematic equations, the
coordinated-turn relation, the strapdown INS and GTSAM's ECEF preintegration integrating the
ideal IMU, Welch's PSD estimate against the Dryden forms of MIL-F-8785C, and the scenario
loader's messages. The short route ``hop`` (425 s) has two turns and a climb between them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod, Transformer
from scipy import signal

from gravfg import config, earth, strapdown
from gravfg.config import ScenarioError
from gravfg.earth import geodesy, paths, rotations
from gravfg.sim import manoeuvre, trajectory, turbulence
from gravfg.sim.imu import ERROR_FREE_OVERRIDES

GEOD = Geod(ellps="WGS84")
LOOP = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=20.0)
HOP = {
    "route.start_lat_deg": 43.80,
    "route.start_lon_deg": 6.30,
    "route.end_lat_deg": 43.70,
    "route.end_lon_deg": 6.75,
    "route.waypoints": [[43.80, 6.45, 3000.0], [43.70, 6.52, 3200.0]],
    "map.layers": [],
    "world.imu_gravity": "normal",
    # the scenario's realistic world draws an alignment error and the map's own error: the
    # truth's checks start the chains from the truth
    "alignment.draw_error": False,
    "map_error.kind": "none",
}


def hop(turb: str = "none", seed: int = 18, **extra) -> config.Scenario:
    """The short route: 121 km east, a 63 deg right turn, a climb to 3200 m, a left turn."""
    over = {**HOP, "route.turbulence": turb, "route.turbulence_seed": seed, **extra}
    return config.load("manoeuvres").with_overrides(over)


def truth_of(s: config.Scenario):
    return trajectory.generate(s.route, s.ins, attitude="coordinated")


@pytest.fixture(scope="module")
def calm():
    s = hop()
    return s, truth_of(s)


@pytest.fixture(scope="module")
def light():
    s = hop("light")
    return s, truth_of(s)


def _ins(tr):
    x = tr.initial_state.copy()
    out = strapdown.propagate(x, tr.f_ib_b, tr.omega_ib_b, tr.dt, tr.lla[1:, 2], 100, LOOP, 100)
    lla, v, C = strapdown.unpack(out)
    ne = geodesy.horizontal_error_ne(lla, tr.lla[1:])
    return np.hypot(ne[:, 0], ne[:, 1]), np.abs(v - tr.v_n[1:]), np.abs(C - tr.C_nb[1:])


# --------------------------------------------------------------------------------------------
# The path: legs, turns, heights
# --------------------------------------------------------------------------------------------


def test_zero_curvature_integration_is_pyprojs_geodesic():
    """The turn integrator with kappa = 0 solves the geodesic equation: 20 km from 43.8 N
    heading 60 deg, within 1 micrometre of pyproj's geodesic (measured 2e-9 m)."""
    prof = paths.TurnProfile(0.0, 0.0, 10e3, 0.0, 0.0)
    pieces, y = paths._integrate_turn(
        math.radians(43.8), math.radians(6.3), math.radians(60.0), prof
    )
    lon, lat, baz = GEOD.fwd(6.3, 43.8, 60.0, 20e3)
    _, _, miss = GEOD.inv(lon, lat, math.degrees(y[1]), math.degrees(y[0]))
    assert miss < 1e-6
    assert abs(paths._wrap(y[2] - math.radians(baz + 180.0))) < 1e-12
    # the dense output between steps as well
    lon, lat, _ = GEOD.fwd(6.3, 43.8, 60.0, 7321.0)
    la, lo, _ = pieces[0][2](7321.0)
    assert GEOD.inv(lon, lat, math.degrees(lo), math.degrees(la))[2] < 1e-6


def test_legs_are_geodesics_through_the_waypoints(calm):
    """Every leg leaving a turn is the geodesic through the next point (within 1 micrometre),
    and the path ends on the end point; the fly-by turns pass inside the corners."""
    s, _ = calm
    plan = manoeuvre.route_plan(s.route)
    pts = manoeuvre.route_points(s.route)
    legs = [seg for seg in plan.segments if isinstance(seg, paths._Leg)]
    assert len(legs) == len(pts) - 1
    for leg, (la, lo, _) in zip(legs, pts[1:], strict=True):
        # the leg's geodesic heads for the point (1e-11 rad: 1 micrometre at 100 km)...
        az, _, d = GEOD.inv(leg.lon0_deg, leg.lat0_deg, lo, la)
        assert abs(paths._wrap(math.radians(az - leg.az0_deg))) < 1e-11
    st = plan.evaluate(np.array([plan.length_m]))
    _, _, miss = GEOD.inv(np.degrees(st.lon[0]), np.degrees(st.lat[0]), pts[-1][1], pts[-1][0])
    assert miss < 1e-6
    st = plan.evaluate(np.arange(0.0, plan.length_m, 5.0))
    for la, lo, _ in pts[1:-1]:  # ... but the path turns inside the waypoint
        _, _, d = GEOD.inv(np.degrees(st.lon), np.degrees(st.lat), np.full(st.lat.size, lo),
                           np.full(st.lat.size, la))  # fmt: skip
        assert 100.0 < d.min() < 1000.0


def test_curvature_measured_in_ecef_is_the_designed_one(calm):
    """The path's geodesic curvature, measured independently from its ECEF points on the
    ellipsoid (pyproj; kappa_g = r'' . (-n x t) with t = r', n the surface normal, central
    differences over 3 m: truncation (h^2 / 12) kappa'' < 2e-9 /m), is the design's: 0 on the
    legs, the ramped profile in the turns, within 1e-8 /m (measured 2.3e-9; 2e-5 of the
    4.5e-4 /m of a 25 deg turn at 100 m/s)."""
    s, _ = calm
    plan = manoeuvre.route_plan(s.route)
    st = plan.evaluate(np.arange(0.0, plan.length_m, 37.0))
    h = 3.0
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

    def ecef(sv):
        p = plan.evaluate(sv)
        return np.stack(to_ecef.transform(np.degrees(p.lon), np.degrees(p.lat), 0 * p.lat), -1)

    s_k = np.arange(0.0, plan.length_m, 37.0)
    r0, rp, rm = ecef(s_k), ecef(s_k + h), ecef(s_k - h)
    t_vec = (rp - rm) / (2 * h)
    acc = (rp - 2 * r0 + rm) / h**2
    n = np.stack(
        [np.cos(st.lat) * np.cos(st.lon), np.cos(st.lat) * np.sin(st.lon), np.sin(st.lat)], -1
    )
    # NED down is -n; a right turn curves towards (down x forward) = t x n ... in NED terms
    # right = down x forward, so kappa = acc . (-n x t) / |t|^2
    kappa = np.einsum("ij,ij->i", acc, np.cross(-n, t_vec)) / np.einsum("ij,ij->i", t_vec, t_vec)
    err = kappa - st.kappa
    print(
        f"curvature: design up to {np.abs(st.kappa).max():.3e} /m, off by {np.abs(err).max():.1e}"
    )
    assert np.abs(st.kappa).max() == pytest.approx(4.52e-4, rel=0.01)
    assert np.max(np.abs(err)) < 1e-8


def test_turns_change_the_heading_as_designed(calm):
    """Each turn's heading change is the waypoint's azimuth change; its lead is symmetric."""
    s, _ = calm
    plan = manoeuvre.route_plan(s.route)
    pts = manoeuvre.route_points(s.route)
    for (s0, prof), i in zip(plan.turns, (1, 2), strict=True):
        la, lo, _ = pts[i]
        _, back, _ = GEOD.inv(pts[i - 1][1], pts[i - 1][0], lo, la)
        fwd, _, _ = GEOD.inv(lo, la, pts[i + 1][1], pts[i + 1][0])
        want = paths._wrap(math.radians(fwd - back - 180.0))
        assert prof.delta == pytest.approx(want, abs=1e-6)
        # the turn starts a lead before the waypoint and ends a lead after it
        for sv in (s0, s0 + prof.length_m):
            p = plan.evaluate(np.array([sv]))
            d = GEOD.inv(math.degrees(p.lon[0]), math.degrees(p.lat[0]), lo, la)[2]
            assert d == pytest.approx(prof.lead_m, abs=0.01)


# --------------------------------------------------------------------------------------------
# The manoeuvring truth and its ideal IMU
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["calm", "light"])
def test_ideal_imu_reproduces_the_hop(which, request):
    """An error-free IMU through the strapdown INS reproduces the hop (two turns, the climb;
    with light turbulence too): within 1 mm (measured 4.5e-5 m calm, 4.8e-5 m light: the
    trapezoidal position step in the turns), the velocity within 1e-6 m/s (4e-7) and the attitude
    within 1e-9."""
    _, tr = request.getfixturevalue(which)
    e, ev, ec = _ins(tr)
    print(f"{which}: {e.max():.2e} m, {ev.max():.2e} m/s, {ec.max():.2e}")
    assert e.max() < 1e-3 and ev.max() < 1e-6 and ec.max() < 1e-9


def _reference_imu(route, k: int, dt: float):
    """f_b and w_b of interval k from the continuous kinematics: their interval means.

    At each of 5 Gauss-Legendre nodes of the interval: f_n = dv/dt - g + (2 w_ie + w_en) x v
    with dv/dt by central differences (+-0.1 ms) of the truth's velocity, in the body frame
    (``C_bn f_n``, what an accelerometer integrates), and w_ib_b = C_bn (w_ie + w_en) +
    vee(C_bn dC_nb/dt) with dC_nb/dt by central differences (+-0.1 ms); their means.
    """
    x, wq = np.polynomial.legendre.leggauss(5)
    nodes = (k + 0.5 + 0.5 * x) * dt
    f_b = np.zeros(3)
    w_b = np.zeros(3)
    e = 1e-4
    for tn, wt in zip(nodes, wq, strict=True):
        lla, v, C = manoeuvre.states(route, np.array([tn - e, tn, tn + e]))
        dv = (v[2] - v[0]) / (2 * e)
        g = earth.gravity_n(lla[1, 0], lla[1, 2])
        w_ie = earth.earth_rate_n(lla[1, 0])
        w_in = w_ie + earth.transport_rate_n(lla[1], v[1])
        f_b += 0.5 * wt * (C[1].T @ (dv - g + np.cross(w_ie + w_in, v[1])))
        W = C[1].T @ (C[2] - C[0]) / (2 * e)
        w_b += 0.5 * wt * (C[1].T @ w_in + np.array([W[2, 1], W[0, 2], W[1, 0]]))
    return f_b, w_b


@pytest.mark.parametrize(
    ("which", "tol_f", "tol_w"),
    [
        # the strapdown takes gravity and Coriolis at the start of the interval: (dt/2) times
        # the rate of change of (2 w_ie + w_en) x v is 3e-6 m/s^2 in a 25 deg turn (measured
        # 2.6e-6); the rotation vector of a step differs from the mean rate by its coning,
        # (dt^2 / 12) |w x dw/dt| (measured 7e-9 rad/s in the roll ramps)
        ("calm", 1e-5, 2e-8),
        # gusts: the step's one attitude at mid-interval departs from the body-frame mean by
        # (dt^2 / 24) |d^2 (C_bn f_n) / dt^2| ~ (dt^2 / 24) |dw/dt| g, 1e-5 m/s^2 for the
        # gusts' ~0.3 rad/s^2 (measured 1.3e-5), the rates by their coning (measured 5e-8
        # rad/s): 1/10 of Table 1's accelerometer bias (3e-4 m/s^2), 1/400 of the gyro's noise
        # in one 10 ms sample (2e-5 rad/s)
        ("light", 3e-5, 2e-7),
    ],
)
def test_imu_matches_continuous_kinematics(which, tol_f, tol_w, request):
    """f_n = dv_n/dt - g_n + (2 w_ie + w_en) x v_n and w_ib_b = C_bn (w_ie + w_en) + w_nb_b,
    interval means, at intervals on the straight, in the ramps and the arc of the first turn,
    in the climb's transitions and steady part, and in the second turn."""
    s, tr = request.getfixturevalue(which)
    plan = manoeuvre.route_plan(s.route)
    (s1, p1), (s2, p2) = plan.turns
    c = plan.climbs[0]
    at_m = [
        5e3,
        s1 + 0.5 * p1.ramp_m,
        s1 + p1.ramp_m + 0.5 * p1.arc_m,
        s1 + p1.length_m - 300,
        c.s0 + 0.3 * c.ramp_m,
        c.s0 + c.ramp_m + 0.5 * c.steady_m,
        c.s0 + c.length_m - 0.5 * c.ramp_m,
        s2 + 0.5 * p2.ramp_m,
        s2 + p2.length_m - 10,
    ]
    worst_f = worst_w = 0.0
    for sm in at_m:
        k = int(sm / s.route.speed_mps / tr.dt)
        f_ref, w_ref = _reference_imu(s.route, k, tr.dt)
        worst_f = max(worst_f, np.max(np.abs(tr.f_ib_b[k] - f_ref)))
        worst_w = max(worst_w, np.max(np.abs(tr.omega_ib_b[k] - w_ref)))
    print(f"{which}: f off by {worst_f:.2e} m/s^2, w by {worst_w:.2e} rad/s")
    assert worst_f < tol_f and worst_w < tol_w


def test_velocity_is_the_time_derivative_of_position():
    """With turbulence the velocity is the chain rule through the path's azimuth and radii:
    a 5-point stencil of the positions (+-2 ms) gives it within 1e-5 m/s (measured 1.4e-7; the
    turbulent displacement's azimuth term alone is ~0.5 m/s in a turn)."""
    s = hop("light")
    plan = manoeuvre.route_plan(s.route)
    (s1, p1), _ = plan.turns
    for tm in (37.3, (s1 + p1.ramp_m) / 100.0 + 3.7, 171.17):
        e = 2e-3
        kin = manoeuvre.kinematics(s.route, tm + e * np.array([-2, -1, 0, 1, 2]))
        lla = kin.lla
        d = (lla[0] - 8 * lla[1] + 8 * lla[3] - lla[4]) / (12 * e)
        r_n, r_e = earth.radii(lla[2, 0])
        h = lla[2, 2]
        v_num = np.array([(r_n + h) * d[0], (r_e + h) * math.cos(lla[2, 0]) * d[1], -d[2]])
        assert np.max(np.abs(v_num - kin.v_n[2])) < 1e-5, v_num - kin.v_n[2]


def test_bank_roll_rate_turn_rate_and_climb_rate(calm):
    """Without turbulence: the bank never exceeds bank_limit_deg (25; measured 24.85), the
    roll rate never roll_rate_deg_s (5; measured 4.9), in the turns' arcs the heading rate is
    g tan(phi) / V within 0.5 % (measured 0.37 %) and within 3e-4 once the Earth's share is
    taken out (Coriolis 2 Omega V sin(L) = 0.010 m/s^2 of the 4.5 m/s^2 lateral force, the
    Eotvos effect 2 Omega V cos(L) sin(psi) = 0.011 m/s^2 of g), the climb holds
    climb_rate_mps (to 1e-9 m/s), pitch is the flight-path angle, and the body's lateral
    specific force stays below 1e-5 m/s^2 (1 micro-g; the strapdown's start-of-interval
    Coriolis: measured 2.7e-6)."""
    s, tr = calm
    r = s.route
    t = np.arange(0.0, tr.duration_s, 0.01)
    lla, v, C = manoeuvre.states(r, t)
    ypr = rotations.euler_from_C_nb(C)
    roll = ypr[:, 2]
    assert np.degrees(np.abs(roll)).max() <= r.bank_limit_deg
    assert np.degrees(np.abs(roll)).max() > r.bank_limit_deg - 0.5
    roll_rate = np.degrees(np.gradient(roll, t))
    print(f"bank {np.degrees(np.abs(roll)).max():.3f} deg, roll rate {np.abs(roll_rate).max():.3f}")
    assert np.abs(roll_rate).max() <= r.roll_rate_deg_s
    assert np.abs(roll_rate).max() > 0.9 * r.roll_rate_deg_s
    gamma = np.arctan2(-v[:, 2], np.hypot(v[:, 0], v[:, 1]))
    assert np.max(np.abs(ypr[:, 1] - gamma)) < 1e-12
    psi = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    psi_dot = np.gradient(psi, t)
    g = np.linalg.norm(earth.gravity_n(lla[:, 0], lla[:, 2]), axis=-1)
    speed = np.hypot(v[:, 0], v[:, 1])
    plan = manoeuvre.route_plan(r)
    for s0, prof in plan.turns:
        arc = (t > (s0 + prof.ramp_m + 50) / r.speed_mps) & (
            t < (s0 + prof.ramp_m + prof.arc_m - 50) / r.speed_mps
        )
        ratio = psi_dot[arc] * speed[arc] / (g[arc] * np.tan(roll[arc]))
        # the Earth's share: V psi' = f_y + 2 Omega V sin(L) (Coriolis) + V^2 sin(psi) tan(L)
        # / R_E (the geodesic's own turning), and -f_z = g - 2 Omega V cos(L) sin(psi)
        # (Eotvos) - V^2 / R (the Earth's curvature), with f_y = -f_z tan(phi)
        lat, vh, ps = lla[arc, 0], speed[arc], np.arctan2(v[arc, 1], v[arc, 0])
        r_n, r_e = earth.radii(lat)
        lateral = 2 * earth.OMEGA_E * np.sin(lat) * vh + vh**2 * np.sin(ps) * np.tan(lat) / r_e
        vertical = 2 * earth.OMEGA_E * np.cos(lat) * vh * np.sin(ps) + vh**2 / np.sqrt(r_n * r_e)
        share = lateral / (g[arc] * np.tan(roll[arc])) - vertical / g[arc]
        print(f"turn {math.degrees(prof.delta):.1f} deg: V psi'/(g tan phi) - 1 in "
              f"[{ratio.min() - 1:.2e}, {ratio.max() - 1:.2e}], the Earth's share out "
              f"{np.abs(ratio - 1 - share).max():.1e}")  # fmt: skip
        assert np.max(np.abs(ratio - 1)) < 5e-3
        assert np.max(np.abs(ratio - 1 - share)) < 3e-4
    c = plan.climbs[0]
    steady = (t > (c.s0 + c.ramp_m) / r.speed_mps) & (
        t < (c.s0 + c.ramp_m + c.steady_m) / r.speed_mps
    )
    assert np.max(np.abs(-v[steady, 2] - r.climb_rate_mps)) < 1e-9
    assert np.max(-v[:, 2]) == pytest.approx(r.climb_rate_mps, abs=1e-9)
    assert tr.lla[-1, 2] == pytest.approx(3200.0, abs=1e-9)
    assert np.max(np.abs(tr.f_ib_b[:, 1])) < 1e-5


def _ecef_chain_error(s, tr) -> tuple[float, float]:
    """Horizontal (m) and final velocity (m/s) error of GTSAM's ECEF chain of the ideal IMU."""
    from gravfg.estimators.smoother.imu_model import ImuChain, ImuNoise, navstate_from_packed
    from gravfg.sim import sensors

    s = s.with_overrides(ERROR_FREE_OVERRIDES)
    data = sensors.simulate(s, tr, 0)
    noise = ImuNoise.from_config(s.ins, float(earth.normal_gravity(data.x0[0], data.x0[2])))
    states = ImuChain(data, noise, 1.0).predict(navstate_from_packed(data.x0))
    lla = earth.ecef_to_lla(np.array([st.position() for st in states]))
    err = np.hypot(*geodesy.horizontal_error_ne(lla, tr.lla[: len(states)]).T)
    v_true = earth.C_en(tr.lla[-1, 0], tr.lla[-1, 1]) @ tr.v_n[-1]
    return float(err.max()), float(np.linalg.norm(states[-1].velocity() - v_true))


def test_gtsam_ecef_preintegration_reproduces_the_hop(light):
    """The independent check: GTSAM's ECEF preintegration (the smoother's) of the error-free
    IMU reproduces the turbulent hop within 1 m (measured 0.009 m over 424 s; the straight
    route's test allows 1 m over 1000 s)."""
    err, dv = _ecef_chain_error(*light)
    print(f"ECEF chain: {err:.3f} m, {dv:.1e} m/s")
    assert err < 1.0 and dv < 0.01


def test_gtsam_ecef_preintegration_reproduces_the_scenario_hour():
    """The same over the manoeuvres scenario's hour (four turns, the climb, light gusts):
    within 2.5 m (measured 1.1 m; 1.2 m calm). The two integrators' discretisations differ in
    the turns: the chain's error is 1.5 cm at 1250 s, after the 124 deg turn it grows with the
    Schuler loop to a metre 40 min later (the straight route: 1.3 cm in 1000 s)."""
    s = config.load("manoeuvres", {"map.layers": [], "world.imu_gravity": "normal",
                                   "alignment.draw_error": False})  # fmt: skip
    err, dv = _ecef_chain_error(s, truth_of(s))
    print(f"ECEF chain, the hour: {err:.3f} m, {dv:.1e} m/s")
    assert err < 2.5 and dv < 0.05


def test_felt_gravity_is_coordinated_too():
    """In the full world the bank coordinates the felt force: the lateral force stays below
    1e-5 m/s^2 with a 20/-30 mGal disturbance, and position and velocity are unchanged."""
    s = hop()

    def dist(lat, lon, h):
        return np.tile([2e-4, -3e-4, 1e-4], (np.size(lat), 1))

    tr = trajectory.generate(s.route, s.ins, attitude="coordinated", disturbance=dist)
    calm_tr = truth_of(s)
    assert np.max(np.abs(tr.f_ib_b[:, 1])) < 1e-5
    assert tr.lla.tobytes() == calm_tr.lla.tobytes() and tr.v_n.tobytes() == calm_tr.v_n.tobytes()
    assert np.max(np.abs(tr.C_nb - calm_tr.C_nb)) > 1e-5  # the bank moved by ~3e-5 rad


def test_whole_scenario_hour_is_reproduced():
    """The manoeuvres scenario's whole hour (3573 s, four turns, the climb, light turbulence),
    normal gravity: an error-free INS stays within 1 m of it (measured 6e-5 m)."""
    s = config.load("manoeuvres", {"map.layers": [], "world.imu_gravity": "normal",
                                   "alignment.draw_error": False})  # fmt: skip
    tr = truth_of(s)
    assert tr.duration_s == 3573.0
    e, ev, _ = _ins(tr)
    print(f"hour: {e.max():.2e} m, {ev.max():.2e} m/s")
    assert e.max() < 1.0 and ev.max() < 1e-4


# --------------------------------------------------------------------------------------------
# Turbulence
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gusts():
    tb = turbulence.Turbulence("light", 7, 3000.0, 100.0, 3600)
    return tb, tb.grid(turbulence.GUSTS + ("vh", "p"), 10, 36000)


@pytest.mark.parametrize("comp", ["u", "v", "w", "p", "q", "r"])
def test_gust_spectrum_is_drydens(gusts, comp):
    """Welch's estimate (Hann, 409.6 s segments, 10 Hz) of each gust of one hour, averaged
    over third-octave bands from 0.02 to 1.6 Hz, is the Dryden PSD (MIL-F-8785C at 3000 m,
    100 m/s) within 15 % (measured 5.5-9.6 %: the spectral lines, 1/3600 Hz apart, beat inside each
    Welch segment)."""
    tb, x = gusts
    f, pxx = signal.welch(x[f"{comp}_g"], fs=10.0, nperseg=4096)
    model = 2 * math.pi * turbulence.dryden_psd(comp, 2 * math.pi * f, tb.sigma, 100.0)
    edges = 0.02 * 2.0 ** (np.arange(0, 20) / 3.0)
    worst = 0.0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (f >= lo) & (f < hi)
        worst = max(worst, abs(pxx[m].mean() / model[m].mean() - 1))
    print(f"{comp}: worst band {worst:.3f}")
    assert worst < 0.15


def test_gust_variance_is_the_stated_sigma(gusts):
    """Over its period the variance of each linear gust is exactly the Dryden variance in the
    band [1/T, 2 Hz] (the sum of the modes' powers; quad of the PSD within 0.2 %), which is
    98.5 % (u) and 97.1 % (v, w) of sigma^2: the stated sigma 1.842 m/s (MIL-F-8785C fig. 7,
    light, 9843 ft) within 1.5 %."""
    from scipy.integrate import quad

    tb, x = gusts
    assert tb.sigma == pytest.approx(6.044 * 0.3048, abs=1e-3)
    for comp in ("u", "v", "w"):
        var = float(np.var(x[f"{comp}_g"]))
        assert var == pytest.approx(tb.variance(f"{comp}_g"), rel=1e-9)
        band, _ = quad(
            lambda w, c=comp: turbulence.dryden_psd(c, w, tb.sigma, 100.0),
            tb.omega[0] - 0.5 * (tb.omega[1] - tb.omega[0]),
            tb.omega[-1],
            limit=400,
        )
        assert var == pytest.approx(band, rel=2e-3)
        assert math.sqrt(var) == pytest.approx(tb.sigma, rel=0.015)


def test_direct_sum_and_fft_agree(gusts):
    """The two evaluations of the series (the truth's grid and any time) are the same."""
    tb, x = gusts
    k = np.array([0, 17, 12345, 35999])
    direct = tb.at(("w_g", "p"), k / 10.0)
    assert np.allclose(direct["w_g"], x["w_g"][k], rtol=0, atol=1e-12)
    assert np.allclose(direct["p"], x["p"][k], rtol=0, atol=1e-14)


def test_response_spectrum_through_the_truth():
    """The truth's vertical velocity minus the calm route's is the gust through the plunge
    and the height hold: Welch vs |H|^2 S_w within 15 % in third-octave bands 0.02-1.6 Hz."""
    s = config.load("manoeuvres", {"map.layers": [], "world.imu_gravity": "normal",
                                   "alignment.draw_error": False})  # fmt: skip
    t = np.arange(0.0, 3500.0, 0.1)
    kin = manoeuvre.kinematics(s.route, t)
    tb = manoeuvre.route_turbulence(s.route)
    dvd = kin.v_n[:, 2] - kin.v0[:, 2]
    f, pxx = signal.welch(dvd, fs=10.0, nperseg=4096)
    om = 2 * math.pi * f
    h = (1j * om * turbulence.TAU_HOLD_S / (1 + 1j * om * turbulence.TAU_HOLD_S)) / (
        1 + 1j * om * turbulence.TAU_VERTICAL_S
    )
    model = 2 * math.pi * np.abs(h) ** 2 * turbulence.dryden_psd("w", om, tb.sigma, 100.0)
    edges = 0.02 * 2.0 ** (np.arange(0, 20) / 3.0)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (f >= lo) & (f < hi)
        assert pxx[m].mean() / model[m].mean() == pytest.approx(1.0, abs=0.15), (lo, hi)


def test_seed_is_the_realisation():
    """The same seed gives the same truth bit for bit; another seed another one."""
    a = truth_of(hop("light", seed=3))
    trajectory.generate.cache_clear()
    manoeuvre.route_turbulence.cache_clear()
    b = truth_of(hop("light", seed=3))
    c = truth_of(hop("light", seed=4))
    assert a is not b and a.f_ib_b.tobytes() == b.f_ib_b.tobytes()
    assert a.lla.tobytes() == b.lla.tobytes()
    assert np.max(np.abs(a.lla[:, 2] - c.lla[:, 2])) > 0.5
    assert np.max(np.abs(a.omega_ib_b - c.omega_ib_b)) > 1e-3


def test_rms_body_rates_as_documented(light):
    """The light turbulence's rms body rates in the truth (the hop's calm rates removed) are
    the module's: 1.28 deg/s roll, 0.76 pitch, 0.55 yaw (1.59 deg/s in all) at 100 m/s, 3000 m
    (one period's exact numbers: turbulence.rms_summary); the hop's realisation has the hop's
    period (425 s), so its 424 s hold one period: within 2 % (measured 0.2 %)."""
    s, tr = light
    calm_tr = truth_of(hop())
    d = np.degrees(tr.omega_ib_b - calm_tr.omega_ib_b)
    rms = np.sqrt(np.mean(d**2, axis=0))
    want = turbulence.rms_summary("light")
    print(f"rms body rates {rms.round(3)} deg/s; documented {want}")
    assert want["p_deg_s"] == pytest.approx(1.28, abs=0.01)
    assert want["rate_deg_s"] == pytest.approx(1.59, abs=0.01)
    assert want["sigma_mps"] == pytest.approx(1.842, abs=1e-3)
    for got, key in zip(rms, ("p_deg_s", "q_deg_s", "r_deg_s"), strict=True):
        assert got == pytest.approx(want[key], rel=0.02)
    mod = turbulence.rms_summary("moderate")
    assert mod["sigma_mps"] == pytest.approx(2.879, abs=1e-3)
    assert mod["rate_deg_s"] == pytest.approx(2.48, abs=0.01)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def test_default_route_is_todays_bit_for_bit(paper):
    """The new keys' defaults give today's geodesic: no waypoints, no turbulence, the old
    construction (route_states is geodesic_states; the lengths and the latitude check too)."""
    r = paper.route
    assert r.waypoints == [] and r.turbulence == "none" and not manoeuvre.is_manoeuvring(r)
    t = np.arange(0.0, 500.0, 0.37)
    a, b = trajectory.route_states(r, t), trajectory.geodesic_states(r, t)
    assert all(x.tobytes() == y.tobytes() for x, y in zip(a, b, strict=True))
    az, _, length = GEOD.inv(r.start_lon_deg, r.start_lat_deg, r.end_lon_deg, r.end_lat_deg)
    assert trajectory.route_geometry(r) == (math.radians(az), length)
    explicit = paper.with_overrides({"route.waypoints": [], "route.turbulence": "none",
                                     "route.bank_limit_deg": 25.0})  # fmt: skip
    assert explicit.route == r and hash(explicit.route) == hash(r)
    for name in ("liverpool_toulouse", "liverpool_toulouse_realistic", "provence", "cold_start"):
        assert not manoeuvre.is_manoeuvring(config.load(name).route)


def test_waypoints_round_trip_and_hash(tmp_path):
    s = config.load("manoeuvres")
    p = tmp_path / "m.toml"
    p.write_text(config.to_toml(s))
    again = config.load(p)
    assert again.to_dict() == s.to_dict() and again.route == s.route
    assert hash(again.route) == hash(s.route)
    assert s.route.waypoints[3] == [43.56, 6.20, 3250.0]
    # a circuit may end where it started
    loop = s.with_overrides({"route.start_lat_deg": 43.8, "route.start_lon_deg": 6.3,
                             "route.end_lat_deg": 43.8, "route.end_lon_deg": 6.3,
                             "route.waypoints": [[43.8, 6.6, 3e3], [43.6, 6.6, 3e3],
                                                 [43.6, 6.3, 3e3]]})  # fmt: skip
    assert manoeuvre.route_plan(loop.route).length_m == pytest.approx(88.4e3, rel=0.02)


@pytest.mark.parametrize(
    ("over", "words"),
    [
        ({"route.waypoints": 5}, ["'waypoints'", "list of [lat_deg, lon_deg, height_m]"]),
        ({"route.waypoints": [[43.8, 6.5]]}, ["'waypoints'", "waypoint 1", "three numbers"]),
        ({"route.waypoints": [[95.0, 6.5, 3000.0]]}, ["waypoint 1 latitude 95.0", "[-89, 89]"]),
        ({"route.waypoints": [[43.8, 366.5, 3e3]]}, ["longitude 366.5", "e.g. 6.5"]),
        ({"route.waypoints": [[43.8, 6.5, "high"]]}, ["waypoint 1 height 'high'", "number"]),
        ({"route.waypoints": [[43.8, 6.5, True]]}, ["waypoint 1 height True", "number"]),
        (
            {"route.waypoints": [[43.8, 6.5, 3e3], [43.8, 6.5, 3e3]]},
            ["'waypoints'", "waypoint 1", "waypoint 2", "distinct"],
        ),
        (
            {"route.waypoints": [[43.88, 6.6, 3e3], [43.86, 6.2, 3e3]]},
            ["'waypoints'", "waypoint 1", "at most 150 deg"],
        ),
        (
            {"route.waypoints": [[43.8, 6.5, 3e3], [43.79, 6.505, 3e3]]},
            ["'waypoints'", "the leg from waypoint 1", "needs", "bank_limit_deg = 25"],
        ),
        (
            {"route.waypoints": [[43.8, 6.5, 3e3], [43.5, 6.55, 5000.0]]},
            ["'climb_rate_mps'", "from 3000 to 5000 m", "climb_rate_mps = 5"],
        ),
        (
            {"world.attitude": "wings_level"},
            ["[world] key 'attitude' = 'wings_level'", "coordinated"],
        ),
        (
            {"route.height_m": 500.0, "route.waypoints": [[43.8, 6.5, 500.0]]},
            ["'turbulence' = 'light'", "2000 ft", "500 m"],
        ),
        ({"route.speed_mps": 20.0, "route.climb_rate_mps": 5.0}, ["'turbulence'", "frozen"]),
        ({"route.climb_rate_mps": 40.0}, ["'climb_rate_mps' = 40", "a third"]),
        ({"route.bank_limit_deg": 80.0}, ["'bank_limit_deg' = 80.0", "[1.0, 60.0]"]),
        ({"route.roll_rate_deg_s": 0.0}, ["'roll_rate_deg_s' = 0.0", "[0.1, 30.0]"]),
        ({"route.turbulence": "severe"}, ["'turbulence' = 'severe'", "'light', 'moderate'"]),
        ({"route.turbulence_seed": -1}, ["'turbulence_seed' = -1", "integer >= 0"]),
        ({"route.turbulence_seed": 1.5}, ["'turbulence_seed' = 1.5", "integer"]),
    ],
)
def test_bad_manoeuvres_are_refused_naming_the_key(tmp_path, over, words):
    """Through the loader (a file, then --set on the command line): a ScenarioError naming
    the file and the key, and what would work; exit 2 without a traceback."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    from gravfg import cli

    base = config.load("manoeuvres", {"map.layers": []})
    d = config.apply_overrides(base.to_dict(), over, "x")
    p = tmp_path / "bad.toml"
    # write the file by hand (the values may be invalid): the base, with [route] / [world]
    lines = []
    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {_toml(v)}")
    for sec, v in d.items():
        if isinstance(v, dict):
            lines.append(f"[{sec}]")
            lines += [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ScenarioError) as exc:
        config.load(p)
    msg = str(exc.value)
    assert msg.startswith(str(p)), msg
    for w in words:
        assert w in msg, msg
    err = io.StringIO()
    sets = [a for k, v in over.items() for a in ("--set", f"{k}={_toml(v)}")]
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main(["validate", "manoeuvres", "--set", "map.layers=[]", *sets])
    assert code == 2 and "Traceback" not in err.getvalue(), err.getvalue()
    assert err.getvalue().startswith("gravfg: error: ") and words[0] in err.getvalue()


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def test_generate_flies_manoeuvres_coordinated(calm):
    """A manoeuvring route's truth is the coordinated one by default; wings level is refused."""
    s, tr = calm
    again = trajectory.generate(s.route, s.ins)
    assert again.C_nb.tobytes() == tr.C_nb.tobytes()
    assert again.omega_ib_b.tobytes() == tr.omega_ib_b.tobytes()
    with pytest.raises(ValueError, match="coordinated"):
        trajectory.generate(s.route, s.ins, attitude="wings_level")


# --------------------------------------------------------------------------------------------
# The shipped scenario
# --------------------------------------------------------------------------------------------


def test_manoeuvres_scenario_is_an_hour_inside_the_terrain_tiles():
    """The shipped scenario: 3573 s at 100 m/s over the SRTM tiles (43-44 N, 6-8 E) more than
    10 km from their edges, four turns, one climb 3000 -> 3250 m, light turbulence, the PF
    among its estimators, and [world] as the realistic scenario's."""
    s = config.load("manoeuvres")
    r = s.route
    assert trajectory.flown_seconds(r) == 3573
    assert r.turbulence == "light" and r.speed_mps == 100.0
    assert {"ins", "pf"} <= set(s.montecarlo.estimators)
    assert (s.world.imu_gravity, s.world.attitude) == ("full", "coordinated")
    assert s.ins == config.load("provence").ins and s.map.layers == ["srtm_provence"]
    t = np.arange(0.0, 3574.0)
    lla, _, _ = trajectory.route_states(r, t)
    lat, lon, h = np.degrees(lla[:, 0]), np.degrees(lla[:, 1]), lla[:, 2]
    km_lat = 111.1
    km_lon = 111.3 * math.cos(math.radians(44.0))
    assert (lat.min() - 43.0) * km_lat > 10 and (44.0 - lat.max()) * km_lat > 10
    assert (lon.min() - 6.0) * km_lon > 10 and (8.0 - lon.max()) * km_lon > 10
    assert h.min() > 2950.0 and h.max() < 3300.0  # the EGM2008 grid's band, gusts included
    plan = manoeuvre.route_plan(r)
    assert len(plan.turns) == 4 and len(plan.climbs) == 1
    assert [round(math.degrees(p.delta)) for _, p in plan.turns] == [124, 56, -65, -111]


def test_manoeuvres_run_end_to_end(tmp_path):
    """`gravfg run manoeuvres` with the INS and the PF, 60 s of one flight, on the embedded
    grid (a clone without the SRTM layer; the layer's run is in the README)."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    from gravfg import cli

    out = tmp_path / "run"
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = cli.main(["run", "manoeuvres", "--flights", "1", "--estimators", "ins,pf",
                         "--set", "route.duration_s=60", "--set", "map.layers=[]",
                         "--set", "pf.particles=100", "--set", "map_error.kind=none",
                         "--workers", "1", "--quiet",
                         "--out", str(out)])  # fmt: skip
    assert code == 0, err.getvalue()
    assert (out / "summary.json").is_file() and (out / "flights.nc").is_file()
