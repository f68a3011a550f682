"""Truth trajectory: geodesic geometry (pyproj) and IMU consistency with continuous kinematics."""

import math

import numpy as np
import pytest
from pyproj import Geod

from gravfg import earth
from gravfg.earth import rotations
from gravfg.sim import trajectory


def test_route_length_and_duration(paper, paper_truth, capsys):
    # The paper: ~1137 km, 11,370 s at 100 m/s.
    _, _, length = Geod(ellps="WGS84").inv(-2.967853, 53.407579, 1.444209, 43.604652)
    assert paper_truth.route_length_m == pytest.approx(length, abs=1e-3)
    assert paper_truth.route_length_m / 1e3 == pytest.approx(1137, abs=1)
    assert paper_truth.duration_s == pytest.approx(11370, abs=5)
    print(f"route {paper_truth.route_length_m / 1e3:.1f} km, {paper_truth.duration_s:.0f} s")
    assert paper_truth.t.size == paper_truth.duration_s + 1
    assert paper_truth.f_ib_b.shape == (int(paper_truth.duration_s) * 100, 3)


def test_ends_and_heading_follow_the_geodesic(paper_truth):
    geod = Geod(ellps="WGS84")
    lla = paper_truth.lla
    # the last epoch is within one second of flight (100 m) of Toulouse
    _, _, d_end = geod.inv(math.degrees(lla[-1, 1]), math.degrees(lla[-1, 0]), 1.444209, 43.604652)
    assert d_end < 100.0
    # heading equals the geodesic azimuth to the destination at every 1000th epoch (1e-6 rad)
    yaw = np.arctan2(paper_truth.C_nb[:, 1, 0], paper_truth.C_nb[:, 0, 0])
    for k in range(0, lla.shape[0] - 100, 1000):
        az, _, _ = geod.inv(math.degrees(lla[k, 1]), math.degrees(lla[k, 0]), 1.444209, 43.604652)
        assert abs(np.angle(np.exp(1j * (yaw[k] - math.radians(az))))) < 1e-6
    # straight and level at constant height; speed is 100 m/s on the ellipsoid surface
    assert np.all(lla[:, 2] == 3000.0)
    assert np.allclose(np.linalg.norm(paper_truth.v_n, axis=1), 100.0, atol=0.06)
    assert np.allclose(paper_truth.v_n[:, 2], 0.0)


def test_imu_matches_continuous_kinematics(paper):
    """f_n = dv/dt - g + (2 w_ie + w_en) x v and w_ib_b = C_bn (w_ie + w_en) + w_nb_b.

    Evaluated from the continuous geodesic kinematics (central differences of the analytic
    velocity and heading) at mid-interval; agreement to 1e-8 m/s^2 (0.001 micro-g) and
    1e-11 rad/s (2e-6 deg/h), far below the sensor errors. The differences are the strapdown's
    own: it takes gravity and the rates at the start of the interval, so its exact inverse
    differs from the mid-interval kinematics by (dt/2) d(gamma_D)/dt = 3.7e-9 m/s^2 and
    (dt/2) d(omega_ie)/dt = 5e-12 rad/s (measured). Absolute tolerances only (numpy's default
    rtol of 1e-5 would allow 1e-4 m/s^2 on the vertical axis).
    """
    route = paper.route
    truth = trajectory.generate(route, paper.ins)
    dt = truth.dt
    for k in (12345, 400_000, 1_000_000):
        tm = (k + 0.5) * dt
        e = 1e-3
        lla, v, yaw = trajectory.geodesic_states(route, np.array([tm - e, tm, tm + e]))
        dv = (v[2] - v[0]) / (2 * e)
        dyaw = np.angle(np.exp(1j * (yaw[2] - yaw[0]))) / (2 * e)
        g = earth.gravity_n(lla[1, 0], lla[1, 2])
        w_ie = earth.earth_rate_n(lla[1, 0])
        w_en = earth.transport_rate_n(lla[1], v[1])
        f_n = dv - g + np.cross(2 * w_ie + w_en, v[1])
        C_nb = rotations.yaw_to_C_nb(yaw[1])
        f_b = C_nb.T @ f_n
        w_b = C_nb.T @ (w_ie + w_en) + np.array([0, 0, dyaw])
        assert np.allclose(truth.f_ib_b[k], f_b, rtol=0, atol=1e-8), (truth.f_ib_b[k], f_b)
        assert np.allclose(truth.omega_ib_b[k], w_b, rtol=0, atol=1e-11), (truth.omega_ib_b[k], w_b)


def test_duration_limit(paper):
    s = paper.with_overrides({"route.duration_s": 60.0})
    t = trajectory.generate(s.route, s.ins)
    assert t.duration_s == 60.0 and t.f_ib_b.shape == (6000, 3)
