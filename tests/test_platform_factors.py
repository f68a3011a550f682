"""The moving-gradiometer factors' Jacobians against central differences.

The attitude enters only through the axis (``C_nb M_b C_nb'``), so the rotation columns are
checked exactly; the horizontal position through the map (``dg_z/dz`` analytic, the tensor's
smooth part by 50 m central differences) and through the local frame turning under an
attitude held in ECEF (1/R rad per metre). The vertical derivative is neglected by design, as
in the ideal factor (:mod:`gravfg.factors.gradiometer`): numerical derivatives are taken
along the local north and east only.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import V, X

from gravfg import config, earth, instrument, platform
from gravfg.estimators.smoother.graph import tie_gravity
from gravfg.factors import (
    KeyframeMeasurements,
    ShotModel,
    keyframe_factor,
    platform_gradiometer_factor,
    platform_residuals,
)
from gravfg.factors.geodesy import local_basis_scalar
from gravfg.maps import GravityDatabase


@pytest.fixture(scope="module")
def setup():
    s = config.load("gravfg/scenarios/liverpool_toulouse.toml")
    return s, GravityDatabase.from_config(s.map), ShotModel.from_config(s.gradiometer)


def _moments(rng, ins=None):
    om = np.tile(rng.normal(0.0, 0.03, 3), (300, 1)) + rng.normal(0.0, 0.002, (300, 3))
    return platform.strapdown_moments(om, 0.01, np.array([1.5]), 0.16, ins)


def _pose(rng, db):
    lat = math.radians(rng.uniform(46.0, 52.0))
    lon = math.radians(rng.uniform(-2.0, 0.5))
    r = earth.lla_to_ecef(np.array([[lat, lon, 3000.0]]))[0]
    ypr = rng.uniform(-1.0, 1.0, 3) * np.array([math.pi, 0.3, 0.6])
    C_eb = earth.C_en(lat, lon) @ gtsam.Rot3.Ypr(*ypr).matrix()
    return lat, lon, gtsam.Pose3(gtsam.Rot3(C_eb), r)


def _signals(rng, db, model, lat, lon, C_eb, am):
    """A pair 0.01 off the predicted ellipse (so the distance is smooth and informative)."""
    G_t = platform.tensor_parts(db, np.array([lat]), np.array([lon]), np.array([3000.0]))
    dgz = db.evaluate(lat, lon, 3000.0).dgz_dz
    M_n = platform.project(am.M, (earth.C_en(lat, lon).T @ C_eb)[None])
    dphi = model.k_phase * platform.effective_gradient(G_t, dgz, M_n, am.rotation)[0]
    u = rng.uniform(0, 2 * math.pi)
    return math.sin(u) + 0.01, math.sin(u - dphi) - 0.01


def _err(f, key, value):
    v = gtsam.Values()
    v.insert(key, value)
    return float(f.unwhitenedError(v)[0])


def test_single_shot_factor_jacobians(setup):
    """Rotation: 1e-6 rad steps, 1e-7 relative (the ellipse distance's curvature over them);
    north/east: 1 m steps against the analytic slope, 1 % (the 50 m difference of the tensor's
    smooth part over EGM2008's 9 km waves) or 1e-10 absolute (1e-7 sigma per metre)."""
    s, db, model = setup
    rng = np.random.default_rng(11)
    for _ in range(8):
        lat, lon, pose = _pose(rng, db)
        am = _moments(rng, s.ins)
        C_eb = pose.rotation().matrix()
        s0, s1 = _signals(rng, db, model, lat, lon, C_eb, am)
        f = platform_gradiometer_factor(1, s0, s1, model, db, am)
        v = gtsam.Values()
        v.insert(1, pose)
        A = f.linearize(v).jacobian()[0] * model.sigma_s
        for i in range(3):
            d = np.zeros(6)
            d[i] = 1e-6
            num = (_err(f, 1, pose.retract(d)) - _err(f, 1, pose.retract(-d))) / 2e-6
            assert A[0, i] == pytest.approx(num, rel=1e-5, abs=1e-6)
        a = C_eb @ A[0, 3:]  # d res / d p in ECEF
        n_e, e_e, u_e = (np.asarray(x) for x in local_basis_scalar(lat, lon))
        for d in (n_e, e_e):
            p_plus = gtsam.Pose3(pose.rotation(), pose.translation() + d)
            p_minus = gtsam.Pose3(pose.rotation(), pose.translation() - d)
            num = (_err(f, 1, p_plus) - _err(f, 1, p_minus)) / 2.0
            assert a @ d == pytest.approx(num, rel=1e-2, abs=1e-10)
        assert abs(a @ u_e) < 1e-20  # the vertical is neglected


def test_factor_is_the_batched_residuals(setup):
    s, db, model = setup
    rng = np.random.default_rng(5)
    lat, lon, pose = _pose(rng, db)
    am = _moments(rng, s.ins)
    C_eb = pose.rotation().matrix()
    s0, s1 = _signals(rng, db, model, lat, lon, C_eb, am)
    res, jac, jrot, c, var = platform_residuals(
        pose.translation()[None], C_eb[None], np.array([s0]), np.array([s1]), model, db, am
    )
    f = platform_gradiometer_factor(1, s0, s1, model, db, am)
    v = gtsam.Values()
    v.insert(1, pose)
    A = f.linearize(v).jacobian()[0] * model.sigma_s
    assert float(f.unwhitenedError(v)[0]) == pytest.approx(res[0], rel=1e-12)
    np.testing.assert_allclose(A[0, :3], jrot[0], rtol=1e-10)
    np.testing.assert_allclose(A[0, 3:], C_eb.T @ jac[0], rtol=1e-10, atol=1e-22)
    assert var[0] > 0  # the gyros' errors


def test_keyframe_factor_with_axes_rotation_jacobian(setup):
    """Shots 1-4 s after a keyframe (no lever arm: the attitude moves only the axis)."""
    s, db, model = setup
    rng = np.random.default_rng(3)
    for _ in range(4):
        lat, lon, pose = _pose(rng, db)
        vel = earth.C_en(lat, lon) @ np.array([80.0, 60.0, 0.0])
        tau = np.array([1.0, 2.0, 4.0])
        om = rng.normal(0.0, 0.02, (700, 3))
        am = platform.strapdown_moments(om, 0.01, 1.5 + tau, 0.16, s.ins)
        am = platform.relative_to(am, platform.body_increments(om, 0.01, np.full(3, 1.5),
                                                               1.5 + tau))  # fmt: skip
        g = tie_gravity(pose.translation())
        sig = rng.uniform(-0.9, 0.9, (3, 2))
        meas = KeyframeMeasurements(s0=sig[:, 0], s1=sig[:, 1], shot_tau=tau, shot_sigma=1e-3,
                                    model=model, database=db, gravity_e=g, axes=am)  # fmt: skip
        f = keyframe_factor(X(0), meas, velocity_key=V(0))
        vals = gtsam.Values()
        vals.insert(X(0), pose)
        vals.insert(V(0), vel)
        A = f.linearize(vals).jacobian()[0][:, :6] * 1e-3
        for i in range(3):
            d = np.zeros(6)
            d[i] = 1e-6
            out = []
            for sgn in (1, -1):
                vv = gtsam.Values()
                vv.insert(X(0), pose.retract(sgn * d))
                vv.insert(V(0), vel)
                out.append(f.unwhitenedError(vv))
            num = (out[0] - out[1]) / 2e-6
            np.testing.assert_allclose(A[:, i], num, rtol=1e-5, atol=1e-6)
        # the rows are the batched residuals' at the tied positions, turned by the Earth's
        # rotation over tau
        p = pose.translation() + vel * tau[:, None] + 0.5 * tau[:, None] ** 2 * g
        res = platform_residuals(p, np.broadcast_to(pose.rotation().matrix(), (3, 3, 3)),
                                 sig[:, 0], sig[:, 1], model, db, am, tau)[0]  # fmt: skip
        np.testing.assert_allclose(f.unwhitenedError(vals), res, rtol=1e-9, atol=1e-12)


def test_bad_input_is_named(setup):
    s, db, model = setup
    rng = np.random.default_rng(1)
    am = _moments(rng)
    with pytest.raises(ValueError, match="moments: expected 2 shots"):
        platform_residuals(np.zeros((2, 3)) + 6.4e6, np.tile(np.eye(3), (2, 1, 1)), np.zeros(2),
                           np.zeros(2), model, db, am)  # fmt: skip
    nav = platform.gimballed_model_moments(1, 0.01, 10.0, 1.0)
    with pytest.raises(ValueError, match="needs the velocity"):
        platform_residuals(np.array([[6.4e6, 0, 0]]), np.eye(3)[None], np.zeros(1), np.zeros(1),
                           model, db, nav)  # fmt: skip
    with pytest.raises(ValueError, match="serves no disturbance tensor"):
        platform.tensor_source(object())
    assert instrument.phase_scale(s.gradiometer) == model.k_phase


def test_pf_cloud_prediction_is_the_factors(setup):
    """The PF's per-cloud shortcut (normal tensor at the INS point) against axis_field.

    Over a cloud 10 km across, strapdown and gimballed, the two predictions of Gamma_eff agree
    within 0.02 E (the normal tensor's change over 5 km, against a 5 E shot); the projection
    of the disturbance tensor equals the tensor's own contraction to rounding.
    """
    from gravfg.types import SensorData, Shots

    s, db, model = setup
    rng = np.random.default_rng(2)
    lat0, lon0 = math.radians(48.0), math.radians(-1.0)
    n = 400
    ne = rng.uniform(-5e3, 5e3, (n, 2))
    r_n, r_e = earth.radii(lat0)
    lat = lat0 + ne[:, 0] / (r_n + 3000.0)
    lon = lon0 + ne[:, 1] / ((r_e + 3000.0) * math.cos(lat0))
    h = np.full(n, 3000.0)
    C_nb = gtsam.Rot3.Ypr(0.4, 0.05, 0.3).matrix()
    x = np.concatenate([[lat0, lon0, 3000.0], [70.0, 70.0, 0.0], C_nb.ravel()])
    om = rng.normal(0.0, 0.02, (400, 3))
    shots = Shots(t=np.array([2.0]), s0=np.zeros(1), s1=np.zeros(1), failed=np.zeros(1, bool))
    data = SensorData(
        dt=0.01, f_ib_b=np.zeros((400, 3)), omega_ib_b=om, t_alt=np.zeros(0), alt_h=np.zeros(0),
        x0=x, shots=shots, x0_sigma=s.alignment.sigmas,
    )  # fmt: skip
    for mount, tilt in (("strapdown", 0.0), ("gimballed", 3.3)):
        sc = config.load("gravfg/scenarios/liverpool_toulouse.toml",
                         {"gradiometer.mount": mount, "gradiometer.tilt_deg": tilt})  # fmt: skip
        axes = platform.ShotAxes(sc, data)
        a, Mw, w, var = axes.candidates(0, x)
        dgz = db.evaluate(lat, lon, h, gradient=False).dgz_dz
        cloud = a + w * dgz + db.disturbance_projection(lat, lon, 3000.0, Mw)
        C_eb = np.einsum("mij,jk->mik", earth.C_en(lat, lon), C_nb)
        v_e = np.einsum("mij,j->mi", earth.C_en(lat, lon), x[3:6])
        am = axes.moments.take(np.zeros(n, int))
        if mount == "strapdown":
            # the same NED attitude at every candidate, as the PF holds it
            ref = platform.axis_field(db, lat, lon, h, am, C_eb, gradient=False)
        else:
            ref = platform.axis_field(db, lat, lon, h, am, v_e=v_e, gradient=False)
        np.testing.assert_allclose(cloud, ref.g_eff, rtol=0, atol=0.02e-9)
        assert var == pytest.approx(float(np.mean(ref.variance)), rel=0.01)
    T = db.disturbance_tensor(lat, lon, h)
    M = platform.project(am.M[:1], C_nb[None])[0]
    np.testing.assert_allclose(db.disturbance_projection(lat, lon, h, M),
                               np.einsum("mij,ij->m", T, M), rtol=1e-12, atol=1e-24)  # fmt: skip
