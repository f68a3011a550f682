"""Earth model against published WGS84 values and independent libraries (boule, pyproj)."""

import math

import boule
import numpy as np
import pytest
from pyproj import Geod

from gravfg import earth
from gravfg.earth.geodesy import ecef_to_lla_kernel


def test_published_normal_gravity():
    # NIMA TR8350.2: equatorial and polar normal gravity; 1e-9 m/s^2 = 0.1 microGal.
    assert earth.normal_gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-9)
    assert earth.normal_gravity(math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)


@pytest.mark.parametrize("lat_deg", [0.0, 15.0, 30.0, 43.6, 53.4, 70.0, 89.0])
@pytest.mark.parametrize("h", [0.0, 3000.0, 10000.0])
def test_normal_gravity_matches_boule(lat_deg, h):
    # boule: closed form of Li & Goetze (2001); ours: J2..J8 series. 1e-8 m/s^2 = 1 microGal,
    # a thousandth of the accelerometer bias sigma.
    ref = boule.WGS84.normal_gravity((0.0, lat_deg, h), si_units=True)
    assert earth.normal_gravity(math.radians(lat_deg), h) == pytest.approx(ref, abs=1e-8)


@pytest.mark.parametrize("lat_deg", [0.0, 30.0, 53.4, 80.0])
@pytest.mark.parametrize("h", [0.0, 3000.0])
def test_normal_gradient_matches_boule_difference(lat_deg, h):
    # Vertical gradient by central difference of boule's closed form; 0.01 E is far below the
    # gradiometer's 5 E single-shot resolution.
    up = boule.WGS84.normal_gravity((0.0, lat_deg, h + 5.0), si_units=True)
    dn = boule.WGS84.normal_gravity((0.0, lat_deg, max(h - 5.0, 0.0)), si_units=True)
    ref = (dn - up) / (h + 5.0 - max(h - 5.0, 0.0))
    assert earth.normal_gradient(math.radians(lat_deg), h) == pytest.approx(ref, abs=0.01e-9)


def test_normal_gradient_textbook_value():
    # Free-air gradient 2 gamma_e / a (1 + f + m) = 3.0877e-6 s^-2 at the equator (Heiskanen &
    # Moritz 2-124); the paper quotes ~3.07e-6 at 3000 m.
    m = earth.OMEGA_E**2 * earth.A**2 * earth.B / earth.GM
    ref = 2 * earth.GAMMA_E / earth.A * (1 + earth.F + m)
    assert earth.normal_gradient(0.0, 0.0) == pytest.approx(ref, rel=2e-4)
    assert 3.07e-6 < earth.normal_gradient(math.radians(48.0), 3000.0) < 3.09e-6


def test_north_gravity_component_groves():
    # Groves (2013) eq. 2.140: g_N ~ -8.08e-9 h sin(2L) m/s^2 per metre of height; 2 % agreement.
    lat = math.radians(50.0)
    g = earth.gravity_n(lat, 3000.0)
    assert g[0] == pytest.approx(-8.08e-9 * 3000.0 * math.sin(2 * lat), rel=0.03)
    assert g[1] == 0.0


def test_radii_against_geodesic_arcs():
    # R_N from a 1e-4 rad meridian arc and R_E cos(lat) from a parallel step via pyproj.Geod;
    # 0.5 m on 6.4e6 m (relative 1e-7).
    geod = Geod(ellps="WGS84")
    for lat_deg in (0.0, 43.6, 53.4, 75.0):
        lat = math.radians(lat_deg)
        d = 1e-4
        _, _, s = geod.inv(0.0, math.degrees(lat - d / 2), 0.0, math.degrees(lat + d / 2))
        r_n, r_e = earth.radii(lat)
        assert s / d == pytest.approx(r_n, abs=0.5)
        lon_d = 1e-6
        _, _, s2 = geod.inv(0.0, lat_deg, math.degrees(lon_d), lat_deg)
        assert s2 / lon_d == pytest.approx(r_e * math.cos(lat), abs=0.5)


def test_ecef_conversions_match_pyproj():
    """Both directions against pyproj (PROJ's own WGS84 geocentric transform), from below the
    ellipsoid to geostationary height, poles and antimeridian included. PROJ's inverse agrees
    to 3e-12 rad and 3e-5 m (20-30 um: it converges to ~2e-12 rad and ~2e-5 m, while ours
    returns the input of the forward transform to 1e-14 rad and 1e-7 m), far below any sensor
    error."""
    from pyproj import Transformer

    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    to_lla = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    rng = np.random.default_rng(7)
    lla = np.column_stack(
        [
            rng.uniform(-np.pi / 2, np.pi / 2, 300),
            rng.uniform(-np.pi, np.pi, 300),
            rng.uniform(-500, 4e4, 300),
        ]
    )
    poles = [[np.pi / 2, 0.3, 10.0], [-np.pi / 2, 0.0, 0.0], [0.0, np.pi, 3.6e7],
             [math.radians(89.999), -np.pi, 3000.0]]  # fmt: skip
    lla = np.vstack([lla, poles])
    ref = np.column_stack(
        to_ecef.transform(np.degrees(lla[:, 1]), np.degrees(lla[:, 0]), lla[:, 2])
    )
    np.testing.assert_allclose(earth.lla_to_ecef(lla), ref, atol=1e-6, rtol=0)
    lon, lat, h = to_lla.transform(ref[:, 0], ref[:, 1], ref[:, 2])
    got = earth.ecef_to_lla(ref)
    np.testing.assert_allclose(got[:, 0], np.radians(lat), atol=3e-12, rtol=0)
    np.testing.assert_allclose(got[:, 0], lla[:, 0], atol=1e-14, rtol=0)
    ok = np.abs(lat) < 89.9999  # longitude is undefined at the poles
    dlon = np.angle(np.exp(1j * (got[ok, 1] - np.radians(lon[ok]))))
    np.testing.assert_allclose(dlon, 0.0, atol=3e-12)
    np.testing.assert_allclose(got[:, 2], h, atol=3e-5, rtol=0)
    np.testing.assert_allclose(got[:, 2], lla[:, 2], atol=1e-7, rtol=0)
    for row, want in zip(ref[::37], got[::37], strict=True):
        np.testing.assert_allclose(earth.ecef_to_lla_scalar(*row), want, atol=1e-15, rtol=1e-15)
        # the compiled twin (the keyframe factor's): the same operations; heights to 1e-8 m
        # (compiled rounding of the 6.4e6 m terms)
        np.testing.assert_allclose(ecef_to_lla_kernel(*row), want, atol=1e-8, rtol=1e-15)


def test_ecef_roundtrip_and_kernel():
    lla = np.array([[math.radians(53.4), math.radians(-2.97), 3000.0], [0.1, 2.0, -50.0]])
    r = earth.lla_to_ecef(lla)
    for row, ref in zip(lla, r, strict=True):
        assert np.allclose(earth.lla_to_ecef_kernel(*row), ref, atol=1e-6)
    back = earth.ecef_to_lla(r)
    assert np.allclose(back[:, :2], lla[:, :2], atol=1e-12)
    assert np.allclose(back[:, 2], lla[:, 2], atol=1e-6)


def test_C_en_columns_are_ned_axes():
    lat, lon = math.radians(45.0), math.radians(10.0)
    C = earth.C_en(lat, lon)
    assert np.allclose(C @ C.T, np.eye(3), atol=1e-14)
    # the down axis is minus the ellipsoid normal: moving down lowers the geodetic height
    r0 = earth.lla_to_ecef(np.array([lat, lon, 100.0]))
    r1 = earth.lla_to_ecef(np.array([lat, lon, 101.0]))
    assert np.allclose((r0 - r1), C[:, 2], atol=1e-8)


def test_transport_rate_is_rotation_of_ned():
    # omega_en_n from the finite-difference rotation rate of C_en along a path: C_ne dC_en/dt.
    lla = np.array([math.radians(50.0), math.radians(1.0), 3000.0])
    v = np.array([70.0, -70.0, 0.0])
    r_n, r_e = earth.radii(lla[0])
    dt = 1e-2
    rate = np.array([v[0] / (r_n + lla[2]), v[1] / ((r_e + lla[2]) * math.cos(lla[0])), 0.0])
    C0 = earth.C_en(*(lla - rate * dt)[:2])
    C1 = earth.C_en(*(lla + rate * dt)[:2])
    Om = earth.C_en(*lla[:2]).T @ (C1 - C0) / (2 * dt)
    w = np.array([Om[2, 1], Om[0, 2], Om[1, 0]])
    assert np.allclose(w, earth.transport_rate_n(lla, v), atol=1e-12)


def test_schuler_period():
    assert earth.schuler_period() / 60 == pytest.approx(84.4, abs=0.2)
