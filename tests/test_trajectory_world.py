"""The truth in the realistic world (``[world]``): coordinated attitude and the gravity felt.

Each check has an independent reference: today's wings-level construction (a copy of the kernel
before the change), the continuous kinematic equations of the module docstring with the bank
computed from them, the Coriolis force of straight flight, and the analytic Schuler response of
an INS to a constant deflection of the vertical.
"""

import math

import numpy as np
import pytest
from numba import njit

from gravfg import earth, strapdown
from gravfg.earth import geodesy, rotations
from gravfg.earth.rotations import _matmul_into, _rodrigues_into, _so3_log
from gravfg.sim import trajectory
from gravfg.strapdown import gravity_and_rates

LOOP = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=20.0)
#: a constant horizontal disturbance: 20 mGal north, -30 mGal east (a ~6 arc-second
#: deflection of the vertical)
DG_CONST = np.array([2e-4, -3e-4, 0.0])
#: the smooth field's wavelength along both horizontal axes, m, and its amplitudes, m/s^2
WAVELENGTH_M = 50e3
AMPLITUDE = np.array([2.5e-4, 2.0e-4, 3.0e-4])


def constant_disturbance(lat, lon, h):
    return np.tile(DG_CONST, (np.size(lat), 1))


def zero_disturbance(lat, lon, h):
    return np.zeros((np.size(lat), 3))


def smooth_disturbance(lat, lon, h):
    """25 / 20 mGal horizontal and 30 mGal down, sinusoids of 50 km wavelength."""
    x = np.asarray(lat) * 6.371e6
    y = np.asarray(lon) * 6.371e6 * math.cos(math.radians(48.0))
    k = 2 * math.pi / WAVELENGTH_M
    return np.stack(
        [
            AMPLITUDE[0] * np.sin(k * x + 0.3) * np.cos(k * y),
            AMPLITUDE[1] * np.cos(k * x) * np.sin(k * y + 1.1),
            AMPLITUDE[2] * np.cos(k * (x + y) + 0.7),
        ],
        axis=-1,
    )


@pytest.fixture(scope="module")
def short(paper):
    """The paper's route, first 3000 s (past the Schuler half-period of 2532 s)."""
    return paper.with_overrides({"route.duration_s": 3000.0})


@njit(cache=True)
def _wings_level_kernel_before(lla, v, C, dt, f_out, w_out):
    """The inverse mechanisation as it was before the realistic world (commit 2a262d7)."""
    R_nav = np.empty((3, 3))
    R_half = np.empty((3, 3))
    T = np.empty((3, 3))
    C_bb = np.empty((3, 3))
    for k in range(lla.shape[0] - 1):
        g, w_ie, w_en = gravity_and_rates(lla[k, 0], lla[k, 2], v[k, 0], v[k, 1])
        w_in = w_ie + w_en
        _rodrigues_into(w_in[0] * dt, w_in[1] * dt, w_in[2] * dt, R_nav)
        _matmul_into(R_nav, C[k + 1], T)
        _matmul_into(C[k].T, T, C_bb)
        alpha = _so3_log(C_bb)
        w_out[k] = alpha / dt
        f_n = (v[k + 1] - v[k]) / dt - g + np.cross(2.0 * w_ie + w_en, v[k])
        _rodrigues_into(0.5 * w_in[0] * dt, 0.5 * w_in[1] * dt, 0.5 * w_in[2] * dt, R_nav)
        _rodrigues_into(-0.5 * alpha[0], -0.5 * alpha[1], -0.5 * alpha[2], R_half)
        _matmul_into(C[k].T, R_nav, T)
        _matmul_into(R_half, T, C_bb)
        f_out[k] = C_bb @ f_n


def test_defaults_are_todays_truth_bit_for_bit(short):
    """Defaults, explicit defaults and a zero disturbance all give the truth of before."""
    route, ins = short.route, short.ins
    t_fine = np.arange(3000 * 100 + 1) * 0.01
    lla, v, hd = trajectory.geodesic_states(route, t_fine)
    C = rotations.yaw_to_C_nb(hd)
    f = np.empty((t_fine.size - 1, 3))
    w = np.empty_like(f)
    _wings_level_kernel_before(lla, v, C, 0.01, f, w)
    before = dict(lla=lla[::100], v_n=v[::100], C_nb=C[::100], f_ib_b=f, omega_ib_b=w)
    now = trajectory.generate(route, ins)
    assert trajectory.generate(route, ins, attitude="wings_level", disturbance=None) is now
    zero = trajectory.generate(route, ins, disturbance=zero_disturbance)
    for key, ref in before.items():
        for truth in (now, zero):
            a = getattr(truth, key)
            assert a.dtype == ref.dtype and a.shape == ref.shape and a.tobytes() == ref.tobytes()


def _bank_reference(route, tm, disturbance=None, e_v=0.5, e_rot=0.5):
    """C_nb, f_n and w_ib_b from the continuous kinematics at time tm.

    At tm and tm +- e_rot: f_n = dv/dt - g + (2 w_ie + w_en) x v, g = gamma (+ delta_g at the
    point), dv/dt by central differences over +- e_v (s); the bank tan(phi) = f_y / (-f_z) in
    the level track frame and C_nb = R_z(heading) R_x(phi); then
    w_ib_b = C_bn (w_ie + w_en) + vee(C_bn dC_nb/dt), dC_nb/dt by central differences over
    +- e_rot. Steps of 0.5 s: the bank and the heading change over hours (truncation
    < 1e-14), and differencing the velocity twice over 1 ms would leave 1e-9 rad/s of rounding
    in the roll rate.
    """
    t = np.array([tm - e_rot, tm, tm + e_rot])
    lla, v, yaw = trajectory.geodesic_states(route, t)
    _, v_lo, _ = trajectory.geodesic_states(route, t - e_v)
    _, v_hi, _ = trajectory.geodesic_states(route, t + e_v)
    C = np.empty((3, 3, 3))
    f_n = np.empty((3, 3))
    for i in range(3):
        dv = (v_hi[i] - v_lo[i]) / (2 * e_v)
        g = earth.gravity_n(lla[i, 0], lla[i, 2])
        if disturbance is not None:
            g = g + disturbance(lla[i : i + 1, 0], lla[i : i + 1, 1], lla[i : i + 1, 2])[0]
        w_ie = earth.earth_rate_n(lla[i, 0])
        w_en = earth.transport_rate_n(lla[i], v[i])
        f_n[i] = dv - g + np.cross(2 * w_ie + w_en, v[i])
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        phi = math.atan2(-s * f_n[i, 0] + c * f_n[i, 1], -f_n[i, 2])
        cp, sp = math.cos(phi), math.sin(phi)
        C[i] = rotations.yaw_to_C_nb(yaw[i]) @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    W = C[1].T @ (C[2] - C[0]) / (2 * e_rot)
    w_nb_b = np.array([W[2, 1], W[0, 2], W[1, 0]])
    w_in = earth.earth_rate_n(lla[1, 0]) + earth.transport_rate_n(lla[1], v[1])
    return C[1], f_n[1], C[1].T @ w_in + w_nb_b


def test_coordinated_flight_banks_against_coriolis(paper):
    """No lateral force in the body; the bank of straight flight against 2 Omega sin(L) V.

    Wings level the accelerometers' y axis feels the Coriolis force of straight flight,
    -2 Omega sin(L) V (to the left in the northern hemisphere): -0.0117 m/s^2 at Liverpool,
    -0.0101 at Toulouse. Banked, it is gone to |f_y| < 1e-6 m/s^2 (0.1 micro-g; measured
    9e-10); the roll is negative (left wing down, the lift leaning left to hold the
    geodesic), within 1 % of -atan(2 Omega sin(L) V / g) (the rest: the ellipsoid and the
    height), and pitch stays 0.
    """
    level = trajectory.generate(paper.route, paper.ins)
    coord = trajectory.generate(paper.route, paper.ins, attitude="coordinated")
    assert np.max(np.abs(coord.f_ib_b[:, 1])) < 1e-6
    assert level.f_ib_b[:, 1].min() == pytest.approx(-0.0117, abs=1e-4)
    assert level.f_ib_b[:, 1].max() == pytest.approx(-0.0101, abs=1e-4)
    ypr = rotations.euler_from_C_nb(coord.C_nb)
    lat = coord.lla[:, 0]
    g = earth.gravity_n(lat, coord.lla[:, 2])[:, 2]
    speed = np.linalg.norm(coord.v_n, axis=1)
    coriolis = -np.arctan(2 * earth.OMEGA_E * np.sin(lat) * speed / g)
    assert np.all(ypr[:, 2] < 0)
    assert np.max(np.abs(ypr[:, 2] / coriolis - 1)) < 0.01
    assert math.degrees(ypr[0, 2]) == pytest.approx(-0.0685, abs=5e-4)
    assert np.all(ypr[:, 1] == 0.0)
    # same heading, position and velocity as wings level
    assert np.allclose(ypr[:, 0], rotations.euler_from_C_nb(level.C_nb)[:, 0], rtol=0, atol=1e-15)
    assert coord.lla.tobytes() == level.lla.tobytes()
    assert coord.v_n.tobytes() == level.v_n.tobytes()


@pytest.mark.parametrize(
    ("disturbance", "tol_f", "tol_w"),
    [
        # the strapdown's own discretisation (gravity and rates at the start of the interval,
        # the kinematics at its middle: (dt/2) d(gamma_D)/dt = 3.8e-9 m/s^2, (dt/2) d(w_ie)/dt
        # = 5e-12 rad/s), as for the wings-level truth
        (None, 1e-8, 1e-11),
        (constant_disturbance, 1e-8, 1e-11),
        # plus the field sampled once a second (100 m) and linear between: the felt value errs
        # by <= (100 m)^2/8 |A| k^2 = 6e-9 m/s^2 (k = 2 pi / 50 km; measured 5.8e-9 in all),
        # the roll rate by <= (0.5 s) (V k)^2 |A| / g = 2.4e-9 rad/s (measured 1.6e-9)
        (smooth_disturbance, 2e-8, 5e-9),
    ],
    ids=["normal", "constant", "smooth"],
)
def test_coordinated_imu_matches_continuous_kinematics(short, disturbance, tol_f, tol_w):
    """f_b = C_bn (dv/dt - g + (2 w_ie + w_en) x v) and w_ib_b = C_bn (w_ie + w_en) + w_nb_b.

    g = gamma + delta_g (the felt gravity) and the bank from the same kinematics, at
    mid-interval; in every world the felt lateral force vanishes (< 1e-6 m/s^2).
    """
    route = short.route
    truth = trajectory.generate(route, short.ins, attitude="coordinated", disturbance=disturbance)
    assert np.max(np.abs(truth.f_ib_b[:, 1])) < 1e-6
    for k in (0, 12345, 99_999, 150_050, 299_999):
        tm = (k + 0.5) * truth.dt
        C, f_n, w_b = _bank_reference(route, tm, disturbance)
        f_b = C.T @ f_n
        assert abs(f_b[1]) < 1e-8
        assert np.allclose(truth.f_ib_b[k], f_b, rtol=0, atol=tol_f), truth.f_ib_b[k] - f_b
        assert np.allclose(truth.omega_ib_b[k], w_b, rtol=0, atol=tol_w), truth.omega_ib_b[k] - w_b


def test_full_gravity_wings_level_matches_continuous_kinematics(short):
    """Wings level in the full world: the IMU feels -(gamma + delta_g), no bank."""
    route = short.route
    truth = trajectory.generate(route, short.ins, disturbance=constant_disturbance)
    level = trajectory.generate(route, short.ins)
    assert truth.C_nb.tobytes() == level.C_nb.tobytes()
    assert truth.omega_ib_b.tobytes() == level.omega_ib_b.tobytes()
    # the felt specific force differs by -C_bn delta_g (heading at mid-interval), to rounding
    psi = trajectory.geodesic_states(route, (np.arange(truth.f_ib_b.shape[0]) + 0.5) * 0.01)[2]
    c, s = np.cos(psi), np.sin(psi)
    dg_b = np.stack(
        [c * DG_CONST[0] + s * DG_CONST[1], -s * DG_CONST[0] + c * DG_CONST[1], 0 * psi], axis=-1
    )
    assert np.max(np.abs(truth.f_ib_b - level.f_ib_b + dg_b)) < 1e-9


def test_error_free_ins_reproduces_coordinated_truth(paper):
    """The whole banked flight with ideal sensors, normal gravity: within 1 cm (measured 0.5 mm)."""
    tr = trajectory.generate(paper.route, paper.ins, attitude="coordinated")
    x = tr.initial_state.copy()
    out = strapdown.propagate(x, tr.f_ib_b, tr.omega_ib_b, tr.dt, tr.lla[1:, 2], 100, LOOP, 100)
    lla, v, C = strapdown.unpack(out)
    ne = geodesy.horizontal_error_ne(lla, tr.lla[1:])
    assert np.max(np.hypot(ne[:, 0], ne[:, 1])) < 0.01
    assert np.max(np.abs(v - tr.v_n[1:])) < 1e-6
    assert np.max(np.abs(C - tr.C_nb[1:])) < 1e-9


def schuler_response(t, lat, g, radius, dg_ne):
    """Horizontal position error (N, E) of an INS under a constant horizontal delta_g.

    The INS integrates f + gamma = a - delta_g: with z = dN + i dE,
    ``z'' - 2 i Omega sin(L) z' + w_s^2 z = -(dg_N + i dg_E)``, w_s^2 = g / R, from rest.
    Without the Earth-rate (Foucault) term this is -(delta_g / g) R (1 - cos(w_s t)).
    """
    ws2 = g / radius
    wf = -earth.OMEGA_E * np.sin(lat)
    big = np.sqrt(ws2 + wf**2)
    s1, s2 = -1j * wf + 1j * big, -1j * wf - 1j * big
    zp = -(dg_ne[0] + 1j * dg_ne[1]) / ws2
    z = zp - zp * s2 / (s2 - s1) * np.exp(s1 * t) + zp * s1 / (s2 - s1) * np.exp(s2 * t)
    plain = -(dg_ne[None] / ws2[:, None]) * (1 - np.cos(np.sqrt(ws2) * t))[:, None]
    return np.stack([z.real, z.imag], axis=-1), plain


def test_full_gravity_drifts_as_schuler_predicts(short):
    """Error-free IMU in a world with a constant horizontal delta_g, through the normal-gravity INS.

    The INS takes the deflection for an acceleration and Schuler-oscillates about
    -(delta_g/g) R = 234 m (N: -130 m, E: +195 m), peaking at twice that at half the 84.4-min
    period (2532 s). Over 1000-3000 s the drift matches the analytic response with the
    Earth-rate coupling within 2.5 % of its 469 m peak (latitude, and with it R, g and the
    Foucault rate, changes along the route), and the plain -(dg/g) R (1 - cos(w_s t)) within
    12 % (the Foucault rotation, Omega sin(L) t = 0.16 rad at 3000 s). The height stays on the
    altimeter (< 5 cm).
    """
    tr = trajectory.generate(
        short.route, short.ins, attitude="coordinated", disturbance=constant_disturbance
    )
    x = tr.initial_state.copy()
    out = strapdown.propagate(x, tr.f_ib_b, tr.omega_ib_b, tr.dt, tr.lla[1:, 2], 100, LOOP, 100)
    lla, _, _ = strapdown.unpack(out)
    ne = geodesy.horizontal_error_ne(lla, tr.lla[1:])
    t, lat, h = tr.t[1:], tr.lla[1:, 0], tr.lla[1:, 2]
    g = earth.gravity_n(lat, h)[:, 2]
    r_n, r_e = earth.radii(lat)
    coupled, plain = schuler_response(t, lat, g, np.sqrt(r_n * r_e) + h, DG_CONST[:2])
    peak = np.max(np.hypot(coupled[:, 0], coupled[:, 1]))
    assert peak == pytest.approx(2 * 234, abs=5)
    assert 2 * math.pi / math.sqrt(g[0] / (math.sqrt(r_n[0] * r_e[0]) + h[0])) / 60 == (
        pytest.approx(84.4, abs=0.3)
    )
    late = t >= 1000
    err_coupled = np.max(np.hypot(*(ne - coupled)[late].T))
    err_plain = np.max(np.hypot(*(ne - plain)[late].T))
    print(f"Schuler peak {peak:.1f} m; off by {err_coupled:.2f} m coupled, {err_plain:.2f} m plain")
    assert err_coupled < 0.025 * peak
    assert err_plain < 0.12 * peak
    assert np.max(np.abs(lla[:, 2] - h)) < 0.05


def test_bad_arguments_are_refused(short):
    with pytest.raises(ValueError, match="attitude = 'banked'"):
        trajectory.generate(short.route, short.ins, attitude="banked")
    with pytest.raises(ValueError, match=r"expected \(3001, 3\)"):
        trajectory.generate(short.route, short.ins, disturbance=lambda la, lo, h: np.zeros(3))
    with pytest.raises(ValueError, match="not finite at second 0"):
        trajectory.generate(
            short.route, short.ins, disturbance=lambda la, lo, h: np.full((la.size, 3), np.nan)
        )
