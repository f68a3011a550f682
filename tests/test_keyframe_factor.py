"""The keyframe factor (every measurement of one keyframe in one callback), independently checked.

- Its Jacobians with respect to the pose, the velocity and the error states against central
  differences of its own error (the SineMap is analytic and height-independent, so the
  gradiometer's neglected vertical derivative is exactly zero there);
- at ``tau = 0`` it is the per-measurement altimeter and gradiometer factors stacked;
- between keyframes its rows are the batch smoother's tie (``Problem.predicted_positions``)
  evaluated by the batched residual functions: the same placement from two codes;
- bad input is refused with the argument named.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import E, V, X
from test_factors import MAP, MODEL, random_poses, shot_near_ellipse

from gravfg import earth
from gravfg.estimators.smoother.graph import tie_gravity
from gravfg.factors import (
    KeyframeMeasurements,
    altimeter_factor,
    altimeter_residuals,
    geodetic,
    gradiometer_factor,
    gradiometer_residuals,
    keyframe_factor,
    position_to_pose_jacobian,
)


def _case(rng, pose, vel, n_alt=2, n_shot=4, tau_max=4.0):
    """Measurements after a keyframe at ``pose`` moving at ``vel``, near their predictions."""
    C = pose.rotation().matrix()
    g = tie_gravity(pose.translation())
    tau_a = np.sort(rng.uniform(0.0, tau_max, n_alt))
    tau_s = np.sort(rng.uniform(0.0, tau_max, n_shot))
    off_a = rng.normal(0.0, 20.0, (n_alt, 3))
    off_s = rng.normal(0.0, 20.0, (n_shot, 3))

    def place(tau, off):
        return pose.translation() + vel * tau[:, None] + off @ C.T + 0.5 * tau[:, None] ** 2 * g

    h = geodetic(place(tau_a, off_a))[:, 2] + rng.normal(0.0, 3.0, n_alt)
    lla = geodetic(place(tau_s, off_s))
    dgz = np.asarray(MAP.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz)
    s = np.array([shot_near_ellipse(rng, float(d)) for d in dgz])
    return dict(alt_h=h, alt_tau=tau_a, alt_offset_b=off_a, alt_sigma=2.0, s0=s[:, 0],
                s1=s[:, 1], shot_tau=tau_s, shot_offset_b=off_s, shot_sigma=1e-3, model=MODEL,
                database=MAP, gravity_e=g)  # fmt: skip


def _values(pose, vel, e=None):
    v = gtsam.Values()
    v.insert(X(0), pose)
    v.insert(V(0), vel)
    if e is not None:
        v.insert(E(0), e)
    return v


def test_jacobians_match_central_differences(rng):
    """Pose, velocity and error-state Jacobians against central differences.

    Steps: 1e-3 rad (a 20 m lever moves 2 cm), 1 m, 0.5 m/s (up to 2 m at 4 s), 1e-3 m and
    1e-11 s^-2 (0.01 E) of error states. The geodetic height is exact to about 1e-6 m
    (Bowring's iteration), so over metre steps the differences of the altimeter rows carry
    ~1e-6 of noise; the map's wavelength is 20 km, so the curvature over the steps is ~1e-7
    of the slope. The bound, 2e-5 relative plus 1e-11 absolute (a Gauss-Newton slope error of
    1e-8 sigma per metre), is far below what would move an estimate.
    """
    alt_row = np.array([1.0, 0.0])
    map_row = np.array([0.0, 1.0])
    for pose in random_poses(rng, 15):
        vel = rng.normal(0.0, 100.0, 3)
        e = np.array([rng.normal(0.0, 5.0), rng.normal(0.0, 2e-9)])
        case = _case(rng, pose, vel)
        meas = KeyframeMeasurements(**case, alt_row=alt_row, map_row=map_row)
        f = keyframe_factor(X(0), meas, velocity_key=V(0), error_key=E(0))
        vals = _values(pose, vel, e)
        A = f.linearize(vals).jacobian()[0] * f.noiseModel().sigmas()[:, None]
        m = f.dim()
        num = np.empty((m, 11))
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-3 if i < 3 else 1.0
            ep = f.unwhitenedError(_values(pose.retract(d), vel, e))
            em = f.unwhitenedError(_values(pose.retract(-d), vel, e))
            num[:, i] = (ep - em) / (2 * d[i])
        for i in range(3):
            d = np.zeros(3)
            d[i] = 0.5
            ep = f.unwhitenedError(_values(pose, vel + d, e))
            em = f.unwhitenedError(_values(pose, vel - d, e))
            num[:, 6 + i] = (ep - em) / (2 * d[i])
        for i, step in enumerate((1e-3, 1e-11)):
            d = np.zeros(2)
            d[i] = step
            ep = f.unwhitenedError(_values(pose, vel, e + d))
            em = f.unwhitenedError(_values(pose, vel, e - d))
            num[:, 9 + i] = (ep - em) / (2 * step)
        np.testing.assert_allclose(A, num, rtol=2e-5, atol=1e-11)


def test_at_the_keyframe_it_is_the_per_measurement_factors(rng):
    """tau = 0: the rows and Jacobians of altimeter_factor and gradiometer_factor, stacked."""
    for pose in random_poses(rng, 10):
        case = _case(rng, pose, np.zeros(3), n_alt=1, n_shot=1, tau_max=0.0)
        case.update(alt_tau=None, alt_offset_b=None, shot_tau=None, shot_offset_b=None,
                    gravity_e=None)  # fmt: skip
        f = keyframe_factor(X(0), KeyframeMeasurements(**case))
        assert f.keys() == [X(0)]  # no velocity key when nothing lies after the keyframe
        fa = altimeter_factor(X(0), float(case["alt_h"][0]), 2.0)
        fs = gradiometer_factor(X(0), float(case["s0"][0]), float(case["s1"][0]), MODEL, MAP)
        v = gtsam.Values()
        v.insert(X(0), pose)
        want = np.r_[fa.unwhitenedError(v), fs.unwhitenedError(v)]
        np.testing.assert_allclose(f.unwhitenedError(v), want, rtol=1e-13, atol=1e-15)
        A = f.linearize(v).jacobian()[0] * f.noiseModel().sigmas()[:, None]
        Aa = fa.linearize(v).jacobian()[0] * 2.0
        As = fs.linearize(v).jacobian()[0] * MODEL.sigma_s
        np.testing.assert_allclose(A, np.vstack([Aa, As]), rtol=1e-10, atol=1e-18)


def test_between_keyframes_it_is_the_batch_tie(rng):
    """Rows and pose Jacobians against the batch's placement and batched residual functions."""
    for pose in random_poses(rng, 10):
        vel = rng.normal(0.0, 100.0, 3)
        case = _case(rng, pose, vel)
        f = keyframe_factor(X(0), KeyframeMeasurements(**case), velocity_key=V(0))
        C = pose.rotation().matrix()
        g = (
            earth.gravitation_e(pose.translation())
            + earth.OMEGA_E**2 * np.r_[pose.translation()[:2], 0.0]
        )
        rows, jacs = [], []
        for kind in ("alt", "shot"):
            tau, off = case[f"{kind}_tau"], case[f"{kind}_offset_b"]
            p = pose.translation() + vel * tau[:, None] + off @ C.T + 0.5 * tau[:, None] ** 2 * g
            if kind == "alt":
                r, j = altimeter_residuals(p, case["alt_h"])
            else:
                r, j = gradiometer_residuals(p, case["s0"], case["s1"], MODEL, MAP)
            rows.append(r)
            jacs.append(position_to_pose_jacobian(j, np.broadcast_to(C, (r.size, 3, 3)), off))
        vals = _values(pose, vel)
        # 1e-8 (m for the altimeter, signal units for the shots, 1e-5 of their sigma): the
        # factor's compiled scalar geodetic conversion and numpy's round differently (1e-9 m)
        np.testing.assert_allclose(f.unwhitenedError(vals), np.concatenate(rows), rtol=0,
                                   atol=1e-8)  # fmt: skip
        A = f.linearize(vals).jacobian()[0] * f.noiseModel().sigmas()[:, None]
        np.testing.assert_allclose(A[:, :6], np.vstack(jacs), rtol=1e-9, atol=1e-15)


def test_outside_coverage_gives_zero_rows(rng):
    pose = gtsam.Pose3(gtsam.Rot3(), earth.lla_to_ecef(np.array([[0.1, 0.1, 3000.0]]))[0])
    meas = KeyframeMeasurements(s0=[0.1], s1=[0.2], shot_sigma=1e-3, model=MODEL, database=MAP)
    f = keyframe_factor(X(0), meas)
    v = gtsam.Values()
    v.insert(X(0), pose)
    assert f.unwhitenedError(v)[0] == 0.0
    np.testing.assert_array_equal(f.linearize(v).jacobian()[0], 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(), "no altimeter reading and no shot"),
        (dict(alt_h=[1.0], alt_sigma=0.0), "alt_sigma"),
        (dict(alt_h=[np.nan], alt_sigma=1.0), "alt_h"),
        (dict(alt_h=[1.0], alt_sigma=1.0, alt_tau=[-1.0]), "altimeter tau"),
        (dict(alt_h=[1.0], alt_sigma=1.0, alt_tau=[1.0]), "need velocity_key and gravity_e"),
        (dict(s0=[0.1], s1=[0.2, 0.3], shot_sigma=1e-3, model=MODEL, database=MAP), "s0, s1"),
        (dict(s0=[0.1], s1=[0.2], shot_sigma=1e-3, database=MAP), "model"),
        (dict(alt_h=[1.0], alt_sigma=1.0), "reads no state"),
        (dict(alt_h=[1.0], alt_sigma=1.0, shot_offset_b=[[0, 0, 0]]), "shot offset_b"),
        # each value the compiled checks must refuse: inf, NaN, a negative time, a zero or
        # infinite sigma, in a scalar and in an array
        (dict(alt_h=[np.inf], alt_sigma=1.0), "alt_h"),
        (dict(alt_h=[1.0], alt_sigma=1.0, alt_tau=[np.nan]), "altimeter tau"),
        (dict(alt_h=[1.0], alt_sigma=1.0, alt_tau=[-1e-300]), "altimeter tau"),
        (dict(alt_h=[1.0], alt_sigma=1.0, alt_offset_b=[[0.0, np.inf, 0.0]]), "altimeter off"),
        (dict(alt_h=[1.0, 2.0], alt_sigma=[1.0, np.inf]), "alt_sigma"),
        (dict(alt_h=[1.0, 2.0], alt_sigma=[1.0, -0.0]), "alt_sigma"),
        (dict(alt_h=[1.0], alt_sigma=np.nan), "alt_sigma"),
        (dict(alt_h=[1.0], alt_sigma=-1.0), "alt_sigma"),
        (dict(alt_h=[1.0], alt_sigma=np.inf), "alt_sigma"),
        (dict(s0=[0.1], s1=[np.nan], shot_sigma=1e-3, model=MODEL, database=MAP), "s0, s1"),
        (dict(s0=[0.1], s1=[0.2], shot_sigma=[0.0], model=MODEL, database=MAP), "shot_sigma"),
        (
            dict(alt_h=[1.0], alt_sigma=1.0, alt_tau=[1.0], gravity_e=[0.0, np.nan, 0.0]),
            "gravity_e",
        ),
    ],
)
def test_bad_input_is_refused_with_its_name(kwargs, match):
    # the error key is the one argument the refusal of "reads no state" needs
    error_key = E(0) if match == "reads no state" else None
    with pytest.raises(ValueError, match=match):
        keyframe_factor(X(0), KeyframeMeasurements(**kwargs), error_key=error_key)


def test_the_measurements_must_be_a_bundle():
    """The keyword arguments of the factor are the bundle's: anything else is named."""
    with pytest.raises(ValueError, match="measurements = .*: expected a KeyframeMeasurements"):
        keyframe_factor(X(0), dict(alt_h=[1.0], alt_sigma=1.0))


def test_jacobians_through_the_smoothed_map_match_central_differences(rng):
    """Shots read through the statistically linearised map (the realistic world's online
    smoother): of a quadratic field the smoothed map is quadratic too and its fitted slope is
    its exact gradient (the 5 x 5 rule is exact there), so the compiled nodes, fits and rows
    must give Jacobians that match central differences (1 m steps, curvature ~3e-14 s^-2/m^2:
    relative errors ~1e-4 of the slope at most, the bound 1e-3)."""
    from test_linearisation import H0, LAT0, LON0, SIGMA, _Quadratic

    from gravfg.estimators.smoother.linearisation import SmoothedMap

    smap = SmoothedMap(_Quadratic(), SIGMA)
    r0 = earth.lla_to_ecef(np.array([[LAT0, LON0, H0]]))[0]
    for _ in range(5):
        pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(0.0, 1.0, 3)),
                           r0 + rng.normal(0.0, 2000.0, 3))  # fmt: skip
        vel = rng.normal(0.0, 100.0, 3)
        case = _case(rng, pose, vel)
        lla = geodetic(pose.translation()[None])
        dgz = float(smap.evaluate(lla[0, 0], lla[0, 1], lla[0, 2]).dgz_dz)
        s = np.array([shot_near_ellipse(rng, dgz) for _ in range(4)])
        case.update(s0=s[:, 0], s1=s[:, 1], database=smap)
        f = keyframe_factor(X(0), KeyframeMeasurements(**case), velocity_key=V(0))
        vals = _values(pose, vel)
        A = f.linearize(vals).jacobian()[0] * f.noiseModel().sigmas()[:, None]
        num = np.empty((f.dim(), 9))
        for i in range(9):
            d = np.zeros(9)
            d[i] = 1e-3 if i < 3 else (1.0 if i < 6 else 0.5)
            plus = _values(pose.retract(d[:6]), vel + d[6:])
            minus = _values(pose.retract(-d[:6]), vel - d[6:])
            num[:, i] = (f.unwhitenedError(plus) - f.unwhitenedError(minus)) / (2 * d[i])
        scale = np.abs(num).max(axis=1, keepdims=True)
        np.testing.assert_allclose(A, num, rtol=1e-3, atol=1e-6 * float(scale.min()))
        assert np.any(A[2:] != 0.0)  # the shots' rows do read the smoothed map


def test_shot_rows_are_the_numpy_forms_to_the_bit(rng):
    """The compiled shot rows (residual, map slopes, d res / d dgz_dz; 0 outside coverage,
    the map-error offset added) are those of the ellipse solver and the map as numpy combines
    them, to the bit: the batch smoother's gradiometer_residuals serves both smoothers."""
    from gravfg import instrument

    lla = np.vstack([geodetic(p.translation()[None]) for p in random_poses(rng, 12)])
    lla[3, :2] = 0.1  # outside the map
    dgz = np.asarray(MAP.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], strict=False).dgz_dz)
    s = np.array([shot_near_ellipse(rng, float(d)) if np.isfinite(d) else (0.3, 0.4)
                  for d in dgz])  # fmt: skip
    off = rng.normal(0.0, 1e-9, 12)
    r = earth.lla_to_ecef(lla)
    res, jac, c = gradiometer_residuals(r, s[:, 0], s[:, 1], MODEL, MAP, dgz_offset=off,
                                        with_offset_jacobian=True)  # fmt: skip
    mv = MAP.evaluate(*geodetic(r).T, strict=False)
    ok = np.isfinite(mv.dgz_dz)
    k = MODEL.k_phase
    dphi = k * np.where(ok, mv.dgz_dz + off, 0.5 * np.pi / k)
    ed = instrument.ellipse_distance(s[:, 0], s[:, 1], dphi, MODEL.bias0, MODEL.bias1)
    c_ref = np.where(ok, ed.d_signed_d_dphi * k, 0.0)
    np.testing.assert_array_equal(res, np.where(ok, ed.signed, 0.0))
    np.testing.assert_array_equal(c, c_ref)
    n_e, e_e, _ = (earth.C_en(*geodetic(r)[:, :2].T)[..., :, j] for j in range(3))
    cn, ce = np.where(ok, c_ref * mv.d_north, 0.0), np.where(ok, c_ref * mv.d_east, 0.0)
    np.testing.assert_array_equal(jac, cn[:, None] * n_e + ce[:, None] * e_e)
    assert res[3] == 0.0 and c[3] == 0.0 and np.all(jac[3] == 0.0)


def _outputs(f, values):
    """The factor's whitened Jacobian and right-hand side, and its unwhitened error."""
    a, b = f.linearize(values).jacobian()
    return a, b, f.unwhitenedError(values)


def test_a_repeated_point_gives_the_fresh_factors_outputs_and_any_change_recomputes(rng):
    """The factor keeps its last call's outputs for a call at the same values (iSAM2 often
    linearises twice in a row at one point): every call, repeated or after a change of any
    one of its variables, must give bit for bit what a new factor gives at that point. Each
    change is large enough to move the outputs (1 mm/s over 4 s, 1e-6 rad over a 20 m lever,
    1 mm of altimeter error, 1e-3 m of position), so an output kept across it fails."""
    pose = random_poses(rng, 1)[0]
    vel = rng.normal(0.0, 100.0, 3)
    e = np.array([rng.normal(0.0, 5.0), rng.normal(0.0, 2e-9)])
    case = _case(rng, pose, vel)
    rows = dict(alt_row=np.array([1.0, 0.0]), map_row=np.array([0.0, 1.0]))
    meas = KeyframeMeasurements(**case, **rows)
    keys = dict(velocity_key=V(0), error_key=E(0))
    f = keyframe_factor(X(0), meas, **keys)
    base = _values(pose, vel, e)
    moved = {
        "velocity": _values(pose, vel + 1e-3, e),
        "rotation": _values(pose.retract(np.r_[1e-6, 0, 0, 0, 0, 0]), vel, e),
        "position": _values(pose.retract(np.r_[0, 0, 0, 1e-3, 0, 0]), vel, e),
        "error state": _values(pose, vel, e + np.array([1e-3, 0.0])),
    }
    ref = _outputs(keyframe_factor(X(0), meas, **keys), base)
    for name, values in moved.items():
        for got, want in zip(_outputs(f, base), ref, strict=True):
            np.testing.assert_array_equal(got, want)  # a call at the same point
        for got, want in zip(_outputs(f, base), ref, strict=True):
            np.testing.assert_array_equal(got, want)  # and again
        fresh = _outputs(keyframe_factor(X(0), meas, **keys), values)
        assert not np.array_equal(fresh[2], ref[2]), name  # the change moves the error
        for got, want in zip(_outputs(f, values), fresh, strict=True):
            np.testing.assert_array_equal(got, want, err_msg=name)
    # an error without Jacobians, then the Jacobians at the same point
    f = keyframe_factor(X(0), meas, **keys)
    np.testing.assert_array_equal(f.unwhitenedError(base), ref[2])
    for got, want in zip(_outputs(f, base), ref, strict=True):
        np.testing.assert_array_equal(got, want)
