"""The bound follows the world: the realistic world's errors as error states."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from gravfg import config, earth
from gravfg.analysis import bound, error_models
from gravfg.analysis.error_models import STATES, WorldErrorModel, world_error_model
from gravfg.sim import trajectory
from gravfg.sim.sensors import altimeter_times


@pytest.fixture(scope="module")
def short(paper):
    """The paper's scenario over 600 s and its truth."""
    s = paper.with_overrides({"route.duration_s": 600.0})
    return s, trajectory.generate(s.route, s.ins)


def _kalman(F, Q, P0, H, R):
    """Covariance-form Kalman filter, Joseph update; H[k], R[k] at step k + 1 (None: none)."""
    P = P0
    out = [P0]
    for k in range(F.shape[0]):
        P = F[k] @ P @ F[k].T + Q[k]
        if H[k] is not None:
            h, r = H[k], R[k]
            K = P @ h.T @ np.linalg.inv(h @ P @ h.T + r)
            I_KH = np.eye(P.shape[0]) - K @ h
            P = I_KH @ P @ I_KH.T + K @ r @ K.T
        out.append(P)
    return np.array(out)


def _ins_prior(s, tr):
    """The bound's INS model and prior, from the public error model (as route_bound builds)."""
    lla = tr.lla
    F, Q = error_models.ins_error_model(
        1.0, lla[:-1, 0], s.ins.accel_noise_density, s.ins.gyro_noise_density, v_n=tr.v_n[:-1]
    )
    sig_a, sig_g = s.ins.level_flight_bias_sigmas(float(earth.normal_gravity(lla[0, 0], lla[0, 2])))
    s0 = s.alignment.sigmas
    P0 = np.diag(np.r_[s0["position"] ** 2, s0["velocity"] ** 2, s0["attitude"] ** 2,
                       sig_a**2, sig_g**2])  # fmt: skip
    # the told attitude is a local-level one: psi = phi - theta(dp), theta the rotation of the
    # navigation frame a position error makes (north: -dN / R_N about east; east: dE / R_E
    # about north and -dE tan(lat) / R_E about down), here by finite differences of C_en
    lat, lon, h = (float(v) for v in lla[0])
    r_n, r_e = (float(r) for r in earth.radii(lat))
    T = np.zeros((3, 3))
    for j, (dlat, dlon) in enumerate(
        [(1.0 / (r_n + h), 0.0), (0.0, 1.0 / ((r_e + h) * math.cos(lat)))]
    ):
        d = earth.C_en(lat, lon).T @ earth.C_en(lat + dlat, lon + dlon)
        T[:, j] = [d[2, 1], d[0, 2], d[1, 0]]  # small rotation vector of d, per metre
    M = np.eye(15)
    M[6:9, 0:3] = -T
    return F, Q, M @ P0 @ M.T


def test_paper_world_is_the_ideal_bound_bit_for_bit(paper, short, db):
    """The paper's scenario declares no world error: no extra state, and world=True gives the
    ideal bound exactly (array_equal, not a tolerance)."""
    s, tr = short
    assert world_error_model(s, tr, db).states == ()
    a = bound.route_bound(s, tr, db, lag_s=60.0)
    b = bound.route_bound(s, tr, db, lag_s=60.0, world=False)
    for key in ("filter_sigma_m", "smoother_sigma_m", "fixed_lag_sigma_m"):
        assert np.array_equal(a[key], b[key]), key
    assert b["world"] is None and a["world"].states == ()


def test_altimeter_states_equal_an_independent_kalman_filter(short, db):
    """Altimeter bias (random constant) and Gauss-Markov error, no shots: the bound is the
    Kalman filter of the 17-state model assembled here from the public INS error model, each
    reading measuring height + bias + GM. 1e-6 relative: two algebraic forms of the same
    Riccati recursion over 600 steps (round-off only)."""
    s, tr = short
    alt = {"bias_m": 15.0, "markov_sigma_m": 10.0, "markov_tau_s": 200.0}
    s = s.with_overrides({f"altimeter.{k}": v for k, v in alt.items()})
    none = np.zeros(tr.t.size - 1, bool)
    got = bound.route_bound(s, tr, db, valid=none)
    assert got["world"].states == ("alt_bias", "alt_markov")
    F0, Q0, P00 = _ins_prior(s, tr)
    m, n = F0.shape[0], F0.shape[1]
    F = np.zeros((m, n + 2, n + 2))
    Q = np.zeros_like(F)
    F[:, :n, :n], Q[:, :n, :n] = F0, Q0
    F[:, n, n] = 1.0
    phi = math.exp(-1.0 / 200.0)
    F[:, n + 1, n + 1] = phi
    Q[:, n + 1, n + 1] = 100.0 * (1 - phi**2)
    P0 = np.zeros((n + 2, n + 2))
    P0[:n, :n] = P00
    P0[n, n], P0[n + 1, n + 1] = 225.0, 100.0
    h = np.zeros((1, n + 2))
    h[0, STATES.index("dD")], h[0, n], h[0, n + 1] = -1.0, 1.0, 1.0  # height is -dD
    t_alt = altimeter_times(s, m * 100, 0.01)
    read = np.isin(np.arange(1, m + 1), np.round(t_alt).astype(int))
    H = [h if r else None for r in read]
    R = [np.eye(1) * s.altimeter.noise_m**2] * m
    P = _kalman(F, Q, P0, H, R)
    np.testing.assert_allclose(got["filter_sigma_m"], np.sqrt(P[:, 0, 0] + P[:, 1, 1]), rtol=1e-6)


def test_altimeter_error_limits(short, db):
    """A per-flight bias, however large, leaves the altimeter's *relative* information (the
    height changes, through which it observes the Eotvos term): the horizontal bound moves by
    under 1 %. A Gauss-Markov error far larger than the noise and fast (10 km, 5 s) leaves
    nothing: the bound of an altimeter of 1 km noise (no altimeter), within 1 %."""
    s, tr = short
    ref = bound.route_bound(s, tr, db)["smoother_rms_m"]
    big_bias = bound.route_bound(s.with_overrides({"altimeter.bias_m": 1e4}), tr, db)
    assert big_bias["smoother_rms_m"] == pytest.approx(ref, rel=0.01)
    no_alt = bound.route_bound(s.with_overrides({"altimeter.noise_m": 1e3}), tr, db)
    fast = s.with_overrides({"altimeter.markov_sigma_m": 1e4, "altimeter.markov_tau_s": 5.0})
    got = bound.route_bound(fast, tr, db)
    assert no_alt["smoother_rms_m"] > 1.05 * ref  # the altimeter matters on this route
    assert got["smoother_rms_m"] == pytest.approx(no_alt["smoother_rms_m"], rel=0.01)


def test_map_error_state_limits(paper, db):
    """The map's Gauss-Markov error over 1800 s (where the shots matter): with sigma -> 0
    (1e-6 E) the bound is today's (1e-6 relative); with sigma large (1e4 E over 5 km) the
    shots no longer locate the aircraft and the bound is the INS-and-altimeter bound without
    shots (within 0.5 %)."""
    s = paper.with_overrides({"route.duration_s": 1800.0})
    tr = trajectory.generate(s.route, s.ins)
    ideal = bound.route_bound(s, tr, db)
    none = bound.route_bound(s, tr, db, valid=np.zeros(tr.t.size - 1, bool))
    tiny = WorldErrorModel(map_error_rms_E=1e-6, map_error_half_value_km=5.0)
    huge = WorldErrorModel(map_error_rms_E=1e4, map_error_half_value_km=5.0)
    a = bound.route_bound(s, tr, db, world=tiny)
    b = bound.route_bound(s, tr, db, world=huge)
    assert a["world"].states == ("map_E",)
    for key in ("filter_rms_m", "smoother_rms_m"):
        assert a[key] == pytest.approx(ideal[key], rel=1e-6)
        assert b[key] == pytest.approx(none[key], rel=5e-3)
        assert ideal[key] < 0.9 * none[key]  # the shots do matter here


def test_disturbance_states_match_the_exact_discretisation(short, db):
    """The felt disturbance as a Gauss-Markov acceleration per NED axis: augment_world drives
    the INS through its accelerometer-bias columns, neglecting the decay within the step; the
    exact Van Loan discretisation of the continuous augmented model (built here) gives the
    same unaided bound within 1e-3 (dt / 2 tau = 5e-4 at 100 km and 100 m/s)."""
    s, tr = short
    sig = (10e-5, 25e-5, 20e-5)
    w = WorldErrorModel(disturbance_rms_mps2=sig, disturbance_distance_km=100.0)
    F0, Q0, P0 = _ins_prior(s, tr)
    speed = np.hypot(tr.v_n[:-1, 0], tr.v_n[:-1, 1])
    Fa, Qa, P0a = error_models.augment_world(F0, Q0, P0, w, 1.0, speed)
    n, m = F0.shape[1], F0.shape[0]
    N = n + 3
    Fe, Qe = np.empty((m, N, N)), np.empty((m, N, N))
    G = np.zeros((N, 9))
    G[3:6, 0:3] = G[6:9, 3:6] = G[n:, 6:9] = np.eye(3)
    for k in range(m):
        la = tr.lla[k, 0]
        g = float(earth.normal_gravity(la, 0.0))
        r_n, r_e = earth.radii(la)
        A = np.zeros((N, N))
        A[:n, :n] = error_models._psi_matrices(float(la), tr.v_n[k], g, math.sqrt(r_n * r_e))
        A[3:6, n:] = np.eye(3)
        tau = 100e3 / speed[k]
        A[n:, n:] = -np.eye(3) / tau
        q = [s.ins.accel_noise_density**2] * 3 + [s.ins.gyro_noise_density**2] * 3
        q += [2 * x**2 / tau for x in sig]
        M = np.zeros((2 * N, 2 * N))
        M[:N, :N], M[:N, N:], M[N:, N:] = -A, G @ np.diag(q) @ G.T, A.T
        E = expm(M)
        Fe[k] = E[N:, N:].T
        Qe[k] = Fe[k] @ E[:N, N:]
    infos = np.zeros((m, N, N))
    infos[:, 2, 2] = 1.0 / s.altimeter.noise_m**2
    Pa = bound.pcrb_smoother(Fa, Qa, P0a, infos)
    Pe = bound.pcrb_smoother(Fe, 0.5 * (Qe + np.swapaxes(Qe, 1, 2)), P0a, infos)
    np.testing.assert_allclose(
        np.sqrt(Pa[:, 0, 0] + Pa[:, 1, 1]), np.sqrt(Pe[:, 0, 0] + Pe[:, 1, 1]), rtol=1e-3
    )


def test_world_statistics_of_the_declared_kinds(short, db):
    """random_field: its RMS, and the Gaussian correlation's half-value distance L sqrt(2 ln 2)
    (exact); the Gauss-Markov distance is that over ln 2."""
    s, tr = short
    rf = s.with_overrides(
        {"map_error.kind": "random_field", "map_error.amplitude_E": 2.0,
         "map_error.correlation_km": 10.0}
    )  # fmt: skip
    w = world_error_model(rf, tr, db)
    assert w.map_error_rms_E == 2.0
    assert w.map_error_half_value_km == pytest.approx(10.0 * math.sqrt(2 * math.log(2)), rel=1e-15)
    assert w.map_error_markov_distance_m == pytest.approx(10e3 * math.sqrt(2 / math.log(2)))
    assert w.states == ("map_E",)


def test_realistic_world_bound_exceeds_the_ideal(db):
    """The realistic world (1800 s): every declared error source present as a state, and the
    smoothing and filtering bounds above the ideal world's (strictly: each source only removes
    information); the linearised INS model agrees with the psi model within 3 % (as ideal)."""
    from gravfg.sim.world import world_truth

    s = config.load("liverpool_toulouse_realistic", {"route.duration_s": 1800})
    tr = world_truth(s, db)
    w = world_error_model(s, tr, db)
    assert w.states == error_models.WORLD_STATES
    ideal = bound.route_bound(s, tr, db, world=False)
    real = bound.route_bound(s, tr, db)
    print(
        f"\n1800 s realistic: ideal filter {ideal['filter_rms_m']:.1f} m smoother "
        f"{ideal['smoother_rms_m']:.1f} m; world filter {real['filter_rms_m']:.1f} m smoother "
        f"{real['smoother_rms_m']:.1f} m; world {w.as_dict()}"
    )
    assert real["smoother_rms_m"] > ideal["smoother_rms_m"]
    assert real["filter_rms_m"] > ideal["filter_rms_m"]
    assert np.all(real["smoother_sigma_m"] >= ideal["smoother_sigma_m"] - 1e-9)
    short = s.with_overrides({"route.duration_s": 1200.0})
    tr2 = world_truth(short, db)
    a = bound.route_bound(short, tr2, db, model="psi")
    b = bound.route_bound(short, tr2, db, model="linearised")
    assert b["smoother_rms_m"] == pytest.approx(a["smoother_rms_m"], rel=0.03)
