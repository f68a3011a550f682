"""Grid layers: bicubic interpolation consistency and validation of layer files."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from gravfg.maps import GravityDatabase, GridFileError, GridLayer, read_layer, write_layer


def _layer(func, dfunc=None, n=(41, 61), lat=(44.0, 46.0), lon=(0.0, 3.0), **kw):
    la = np.radians(np.linspace(*lat, n[0]))
    lo = np.radians(np.linspace(*lon, n[1]))
    yy, xx = np.meshgrid(la, lo, indexing="ij")
    d = func(yy, xx)
    dd = dfunc(yy, xx) if dfunc else np.zeros_like(d)
    return GridLayer(name="t", lat=la, lon=lo, height=3000.0, height_range=300.0,
                     disturbance=d, disturbance_dh=dd, **kw)  # fmt: skip


def _wavy(y, x):
    return 20e-9 * np.sin(40 * y) * np.cos(55 * x) + 5e-9 * np.cos(90 * x + 30 * y)


def test_gradient_matches_finite_differences():
    # d_north/d_east must be the derivatives of the returned dgz_dz (the smoother's Jacobians
    # rely on it). Central differences over 1 m; tolerance 1e-4 relative + 1e-16 s^-2/m
    # (0.0001 E/km), i.e. the difference can only come from the FD truncation/round-off.
    from gravfg import earth

    db = GravityDatabase([_layer(_wavy, lambda y, x: 1e-12 * np.cos(70 * x))])
    rng = np.random.default_rng(1)
    lat = np.radians(rng.uniform(44.1, 45.9, 200))
    lon = np.radians(rng.uniform(0.1, 2.9, 200))
    h = rng.uniform(2800, 3200, 200)
    v = db.evaluate(lat, lon, h)
    r_n, r_e = earth.radii(lat)
    step = 1.0
    dlat = step / (r_n + h)
    dlon = step / ((r_e + h) * np.cos(lat))
    fd_n = (db.evaluate(lat + dlat, lon, h).dgz_dz - db.evaluate(lat - dlat, lon, h).dgz_dz) / 2
    fd_e = (db.evaluate(lat, lon + dlon, h).dgz_dz - db.evaluate(lat, lon - dlon, h).dgz_dz) / 2
    np.testing.assert_allclose(v.d_north, fd_n, rtol=1e-4, atol=1e-16)
    np.testing.assert_allclose(v.d_east, fd_e, rtol=1e-4, atol=1e-16)
    assert np.max(np.abs(v.d_north)) > 1e-13  # ~0.1 E/km or more: a real gradient was tested


def test_interpolation_reproduces_quadratics_and_converges():
    # Catmull-Rom reproduces quadratics exactly (1e-20 s^-2 ~ round-off) ...
    def quad(y, x):
        return 1e-9 * (3 + 40 * (y - 0.78) + 25 * (x - 0.02) ** 2 - 30 * (y - 0.78) * (x - 0.02))

    ly = _layer(quad)
    db = GravityDatabase([ly])
    rng = np.random.default_rng(2)
    lat = np.radians(rng.uniform(44.1, 45.9, 100))
    lon = np.radians(rng.uniform(0.1, 2.9, 100))
    v = db.evaluate(lat, lon, 3000.0)
    np.testing.assert_allclose(v.disturbance, quad(lat, lon), atol=1e-20)
    # ... and is third-order accurate on a smooth field: halving the step cuts the error ~8x.
    errs = []
    for n in ((21, 31), (41, 61), (81, 121)):
        v = GravityDatabase([_layer(_wavy, n=n)]).evaluate(lat, lon, 3000.0)
        errs.append(np.max(np.abs(v.disturbance - _wavy(lat, lon))))
    assert errs[1] < errs[0] / 5 and errs[2] < errs[1] / 5


def test_height_taylor_step_and_normal_field():
    # Disturbance follows d + dd * (h - h0); total = normal gradient (earth.py) + disturbance.
    # Normal part tolerance 1e-4 E: linear-in-h normal gradient over +-300 m (its curvature
    # 24 GM/r^5 gives ~4e-5 E) plus cubic interpolation in latitude.
    from gravfg import earth

    ly = _layer(lambda y, x: 0 * y + 2e-9, lambda y, x: 0 * y + 1e-12)
    db = GravityDatabase([ly])
    lat = np.radians(np.array([44.5, 45.2, 45.7]))
    lon = np.radians(np.array([1.0, 2.0, 2.5]))
    for h in (2700.0, 3000.0, 3300.0):
        v = db.evaluate(lat, lon, h)
        np.testing.assert_allclose(v.disturbance, 2e-9 + 1e-12 * (h - 3000.0), rtol=1e-6)
        normal = earth.normal_gradient(lat, h)
        np.testing.assert_allclose((v.dgz_dz - v.disturbance) * 1e9, normal * 1e9, atol=1e-4)


def test_write_read_roundtrip(tmp_path):
    ly = _layer(_wavy, lambda y, x: 1e-12 * np.sin(30 * x))
    p = write_layer(ly, tmp_path / "w.nc", attrs={"command": "test"})
    back = read_layer(p)
    # float32 with 0.001 E / 1e-6 E/m quantisation
    np.testing.assert_allclose(back.disturbance, ly.disturbance, atol=1e-12)
    np.testing.assert_allclose(back.disturbance_dh, ly.disturbance_dh, atol=1e-15)
    assert back.attrs["command"] == "test" and back.height == 3000.0
    ds = xr.open_dataset(p)
    assert ds["disturbance"].attrs["units"] == "E" and ds["disturbance"].dtype == np.float32


# ------------------------------------------------------------------- bad files
def _ds(**over):
    lat = np.linspace(44, 45, 11)
    lon = np.linspace(1, 2, 11)
    data = np.ones((11, 11), dtype=np.float32)
    ds = xr.Dataset(
        {"disturbance": (("lat", "lon"), data, {"units": "E"})},
        coords={"lat": ("lat", lat, {"units": "degrees_north"}),
                "lon": ("lon", lon, {"units": "degrees_east"})},
        attrs={"height_m": 3000.0},
    )  # fmt: skip
    return ds


def _write(ds, tmp_path, name="bad.nc"):
    p = tmp_path / name
    ds.to_netcdf(p)
    return p


def test_nan_void_rejected(tmp_path):
    ds = _ds()
    ds["disturbance"].values[3, 4] = np.nan
    p = _write(ds, tmp_path, "voids.nc")
    with pytest.raises(GridFileError, match=r"voids\.nc: variable 'disturbance' has 1 NaN"):
        read_layer(p)


def test_fill_value_void_rejected(tmp_path):
    ds = _ds()
    ds["disturbance"].values[0, 0] = -32768
    ds["disturbance"].encoding["_FillValue"] = np.float32(-32768)
    p = _write(ds, tmp_path, "fill.nc")
    with pytest.raises(GridFileError, match="fill.nc: .*NaN/void"):
        read_layer(p)


def test_non_monotonic_coordinates(tmp_path):
    ds = _ds()
    lat = ds["lat"].values.copy()
    lat[[4, 5]] = lat[[5, 4]]
    ds = ds.assign_coords(lat=("lat", lat, {"units": "degrees_north"}))
    with pytest.raises(GridFileError, match="coordinate 'lat' is not strictly monotonic"):
        read_layer(_write(ds, tmp_path))


def test_irregular_coordinates(tmp_path):
    ds = _ds()
    lon = ds["lon"].values.copy()
    lon[6] += 0.02
    ds = ds.assign_coords(lon=("lon", lon, {"units": "degrees_east"}))
    with pytest.raises(GridFileError, match="bad.nc: coordinate 'lon' is irregular"):
        read_layer(_write(ds, tmp_path))


def test_missing_units(tmp_path):
    ds = _ds()
    del ds["disturbance"].attrs["units"]
    with pytest.raises(GridFileError, match="variable 'disturbance' has no 'units' attribute"):
        read_layer(_write(ds, tmp_path))
    ds = _ds()
    ds["disturbance"].attrs["units"] = "mGal"
    with pytest.raises(GridFileError, match="units = 'mGal': expected one of"):
        read_layer(_write(ds, tmp_path, "mgal.nc"))
    ds = _ds()
    del ds["lat"].attrs["units"]
    with pytest.raises(GridFileError, match="coordinate 'lat' units = None"):
        read_layer(_write(ds, tmp_path, "latunits.nc"))


def test_wrong_dimension_names(tmp_path):
    ds = _ds().rename({"lat": "y", "lon": "x"})
    with pytest.raises(GridFileError, match=r"dimensions \('y', 'x'\): expected one of"):
        read_layer(_write(ds, tmp_path))


def test_missing_height_and_not_netcdf(tmp_path):
    ds = _ds()
    del ds.attrs["height_m"]
    with pytest.raises(GridFileError, match="no global attribute 'height_m'"):
        read_layer(_write(ds, tmp_path))
    junk = tmp_path / "junk.nc"
    junk.write_text("not a grid")
    with pytest.raises(GridFileError, match="junk.nc: cannot be read as netCDF"):
        read_layer(junk)


def test_descending_latitudes_are_flipped(tmp_path):
    ds = _ds()
    ds["disturbance"].values[:] = np.arange(11, dtype=np.float32)[:, None]
    ds = ds.isel(lat=slice(None, None, -1))
    ds["disturbance"].attrs["units"] = "E"
    ly = read_layer(_write(ds, tmp_path))
    assert np.all(np.diff(ly.lat) > 0) and ly.disturbance[0, 0] == pytest.approx(0.0)


def test_missing_derivative_from_fft(tmp_path):
    # No disturbance_dh: derived by FFT (harmonica.derivative_upward). A field
    # cos(k x) decays as exp(-k h), so d/dh = -k * field away from the edges (10 % tolerance:
    # padding/edge effects of the FFT on a small grid).
    pytest.importorskip("harmonica")
    from gravfg.maps.spectral import _local_metres

    lat = np.linspace(44, 45, 61)
    lon = np.linspace(1, 2.4, 81)
    east, _ = _local_metres(lat, lon)
    k = 2 * np.pi / 20000.0
    data = np.tile(np.cos(k * (east - east[0])), (61, 1)).astype(np.float32)
    ds = _ds().drop_vars(["disturbance", "lat", "lon"])
    ds["disturbance"] = (("lat", "lon"), data, {"units": "E"})
    ds = ds.assign_coords(lat=("lat", lat, {"units": "degrees_north"}),
                          lon=("lon", lon, {"units": "degrees_east"}))  # fmt: skip
    ly = read_layer(_write(ds, tmp_path))
    inner = ly.disturbance_dh[20:40, 30:50]
    np.testing.assert_allclose(inner, -k * ly.disturbance[20:40, 30:50], atol=0.1 * k * 1e-9)


def test_upward_continuation_of_a_surface_grid():
    # A harmonic field cos(k x) continued up by dh is multiplied by exp(-k dh). Interior
    # tolerance 3 % of the amplitude (FFT padding/edge effects on a small grid).
    pytest.importorskip("harmonica")
    from gravfg.maps.spectral import _local_metres, upward_continue

    lat = np.linspace(44, 45, 61)
    lon = np.linspace(1, 2.4, 81)
    east, _ = _local_metres(lat, lon)
    k = 2 * np.pi / 15000.0
    surf = np.tile(np.cos(k * (east - east[0])), (61, 1))
    up = upward_continue(surf, lat, lon, 3000.0)
    np.testing.assert_allclose(
        up[20:40, 30:50], np.exp(-k * 3000.0) * surf[20:40, 30:50], atol=0.03
    )
