"""Regular lat/lon grid layers: netCDF I/O with validation, and numba bicubic lookups.

Layer file format (netCDF, read with xarray)
--------------------------------------------
dimensions ``lat``, ``lon`` (or ``latitude``, ``longitude``), 1-D coordinates in degrees with a
``units`` attribute (``degrees_north`` / ``degrees_east``), strictly monotonic and evenly spaced
(descending is accepted and flipped).

``disturbance`` (lat, lon)
    Disturbance of dg_z/dz (z down) with respect to the WGS84 normal field at the layer height;
    ``units`` one of ``E``, ``Eotvos``, ``s-2``, ``s^-2``, ``1/s^2``. No NaN allowed.
``disturbance_dh`` (lat, lon), optional
    Its derivative with respect to ellipsoidal height (up), ``units`` ``E m-1`` or ``s-2 m-1``
    (and spelling variants). If absent it is computed at load time by FFT
    (``harmonica.derivative_upward``, needs the ``terrain`` extra).
``land`` (lat, lon), optional, 0/1
    Land mask on the grid nodes; computed from ``global-land-mask`` at load time if the layer
    serves land only and the variable is absent.
global attributes
    ``height_m`` (required): ellipsoidal height of the grid, m. ``height_range_m`` (default
    300): the layer serves ``height_m +- height_range_m`` by a first-order Taylor step in height.
    ``serve``: ``"everywhere"`` or ``"land"``. ``layer_name`` (default: file stem).

Interpolation
-------------
Tensor-product Catmull-Rom (cubic convolution, a = -0.5) on the 4 x 4 nodes around the point:
C1-continuous, third-order accurate, and the returned horizontal gradient is the exact derivative
of the returned value (so finite differences of the values reproduce it). A layer covers the
points whose 4 x 4 stencil lies inside the grid, i.e. it loses one node at every edge.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from gravfg import earth
from gravfg.maps.errors import GridFileError

E_UNITS = {"E": 1e-9, "Eotvos": 1e-9, "eotvos": 1e-9, "s-2": 1.0, "s^-2": 1.0, "1/s^2": 1.0,
           "1/s2": 1.0}  # fmt: skip
E_PER_M_UNITS = {"E m-1": 1e-9, "E/m": 1e-9, "E m^-1": 1e-9, "s-2 m-1": 1.0, "s^-2 m^-1": 1.0,
                 "1/(s^2 m)": 1.0, "s-3": None}  # fmt: skip
DIM_NAMES = (("lat", "lon"), ("latitude", "longitude"))
DEFAULT_HEIGHT_RANGE_M = 300.0
SERVE_CHOICES = ("everywhere", "land")


@dataclass
class GridLayer:
    """One prioritised layer: a regular lat/lon grid of the dg_z/dz disturbance at a height.

    Attributes
    ----------
    name : str
        Layer name (reported in ``GravityDatabase.layer_names``).
    lat, lon : ndarray, shape (nlat,), (nlon,)
        Ascending node coordinates, rad.
    height : float
        Grid height (ellipsoidal), m.
    height_range : float
        Half-width of the served height band, m.
    disturbance, disturbance_dh : ndarray, shape (nlat, nlon)
        s^-2 and s^-2 m^-1 (float64).
    serve : str
        ``"everywhere"`` or ``"land"``.
    land : ndarray of uint8, shape (nlat, nlon), or None
        Land mask on the nodes (used when ``serve == "land"``).
    source : str
        File it came from (for messages).
    attrs : dict
        Global attributes of the file (provenance).
    """

    name: str
    lat: np.ndarray
    lon: np.ndarray
    height: float
    height_range: float
    disturbance: np.ndarray
    disturbance_dh: np.ndarray
    serve: str = "everywhere"
    land: np.ndarray | None = None
    source: str = "<memory>"
    attrs: dict = field(default_factory=dict)

    def __post_init__(self):
        self.lat = np.ascontiguousarray(self.lat, dtype=float)
        self.lon = np.ascontiguousarray(self.lon, dtype=float)
        shape = (self.lat.size, self.lon.size)
        for key in ("disturbance", "disturbance_dh"):
            arr = np.asarray(getattr(self, key), dtype=float)
            if arr.shape != shape:
                raise GridFileError(
                    f"{self.source}: variable '{key}' has shape {arr.shape}: expected {shape}"
                )
        if self.lat.size < 4 or self.lon.size < 4:
            raise GridFileError(f"{self.source}: grid {shape}: expected at least 4 x 4 nodes")
        self.dlat = (self.lat[-1] - self.lat[0]) / (self.lat.size - 1)
        self.dlon = (self.lon[-1] - self.lon[0]) / (self.lon.size - 1)
        # Packed arrays for the kernel: fields (nlat, nlon, 2) float32 with value and height
        # derivative side by side (one cache line per node pair; the grid files are float32
        # anyway), the normal field per row (2, nlat), and per-row metric (3, nlat).
        self._fields = np.ascontiguousarray(
            np.stack([self.disturbance, self.disturbance_dh], axis=-1), dtype=np.float32
        )
        nh = earth.normal_gradient(self.lat, self.height)
        d = 100.0  # earth.normal_gradient is itself a 1 m difference: keep its noise small here
        nh_dh = (
            earth.normal_gradient(self.lat, self.height + d)
            - earth.normal_gradient(self.lat, self.height - d)
        ) / (2 * d)
        self._normal = np.ascontiguousarray(np.stack([nh, nh_dh]))
        r_n, r_e = earth.radii(self.lat)
        self._rows = np.ascontiguousarray(np.stack([r_n, r_e, np.cos(self.lat)]))
        self._geom = np.array(
            [self.lat[0], self.dlat, self.lon[0], self.dlon, self.height, self.height_range]
        )
        if self.serve not in SERVE_CHOICES:
            raise GridFileError(
                f"{self.source}: attribute 'serve' = {self.serve!r}: expected one of "
                f"{list(SERVE_CHOICES)}"
            )
        if self.serve == "land":
            if self.land is None:
                raise GridFileError(f"{self.source}: serve = 'land' but no land mask given")
            self._land = np.ascontiguousarray(self.land, dtype=np.uint8)
        else:
            self._land = np.ones((1, 1), dtype=np.uint8)

    @property
    def shape(self) -> tuple[int, int]:
        """(nlat, nlon)."""
        return self.lat.size, self.lon.size

    @property
    def bounds_deg(self) -> tuple[float, float, float, float]:
        """Covered region (south, north, west, east) in degrees (one node inside the edges)."""
        return (
            math.degrees(self.lat[1]),
            math.degrees(self.lat[-2]),
            math.degrees(self.lon[1]),
            math.degrees(self.lon[-2]),
        )

    def covers(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        """True where the bicubic stencil fits (lat, lon in rad); ignores the land mask."""
        fy = (np.asarray(lat, float) - self.lat[0]) / self.dlat
        fx = (np.asarray(lon, float) - self.lon[0]) / self.dlon
        return (fy >= 1.0) & (fy <= self.lat.size - 2) & (fx >= 1.0) & (fx <= self.lon.size - 2)

    def serves(self, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
        """True where this layer would serve (coverage and, for land layers, the land mask)."""
        lat = np.asarray(lat, float)
        lon = np.asarray(lon, float)
        ok = self.covers(lat, lon)
        if self.serve == "land":
            iy = np.clip(np.rint((lat - self.lat[0]) / self.dlat), 0, self.lat.size - 1)
            ix = np.clip(np.rint((lon - self.lon[0]) / self.dlon), 0, self.lon.size - 1)
            ok &= self._land[iy.astype(np.int64), ix.astype(np.int64)] != 0
        return ok

    def nbytes(self) -> int:
        """Memory held by the layer's arrays, bytes."""
        arrays = [
            self.disturbance,
            self.disturbance_dh,
            self._fields,
            self._normal,
            self._land,
            self._rows,
        ]
        return int(sum(np.asarray(a).nbytes for a in arrays))

    def to_dataset(self, attrs: dict | None = None):
        """The layer as an ``xarray.Dataset`` in the file format (float32, E units)."""
        import xarray as xr

        data_vars = {
            "disturbance": (
                ("lat", "lon"),
                (self.disturbance / 1e-9).astype(np.float32),
                {"units": "E", "long_name": "disturbance of dg_z/dz (z down) w.r.t. WGS84 "
                 "normal gravity at height_m"},
            ),
            "disturbance_dh": (
                ("lat", "lon"),
                (self.disturbance_dh / 1e-9).astype(np.float32),
                {"units": "E m-1", "long_name": "derivative of 'disturbance' with respect to "
                 "ellipsoidal height (up)"},
            ),
        }  # fmt: skip
        if self.land is not None:
            data_vars["land"] = (("lat", "lon"), self.land.astype(np.uint8),
                                 {"units": "1", "long_name": "land mask (1 = land)"})  # fmt: skip
        ds = xr.Dataset(
            data_vars,
            coords={
                "lat": ("lat", np.degrees(self.lat), {"units": "degrees_north"}),
                "lon": ("lon", np.degrees(self.lon), {"units": "degrees_east"}),
            },
        )
        ds.attrs.update(self.attrs)
        ds.attrs.update(
            {
                "layer_name": self.name,
                "height_m": float(self.height),
                "height_range_m": float(self.height_range),
                "serve": self.serve,
                "Conventions": "CF-1.8",
            }
        )
        if attrs:
            ds.attrs.update(attrs)
        return ds


def write_layer(layer: GridLayer, path: str | Path, attrs: dict | None = None) -> Path:
    """Write a layer to netCDF (float32, zlib level 9, shuffle; 0.001 E quantisation).

    The disturbance is kept to 1e-3 E and its height derivative to 1e-6 E/m (both far below the
    0.05 E accuracy the layers are tested to), which lets zlib compress the noise-like data.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds = layer.to_dataset(attrs)
    enc = {
        "disturbance": {"zlib": True, "complevel": 9, "shuffle": True,
                        "least_significant_digit": 3},
        "disturbance_dh": {"zlib": True, "complevel": 9, "shuffle": True,
                           "least_significant_digit": 6},
    }  # fmt: skip
    if "land" in ds:
        enc["land"] = {"zlib": True, "complevel": 9}
    ds.to_netcdf(path, encoding=enc, engine="netcdf4")
    return path


def _units_factor(src: str, var: str, units, table: dict) -> float:
    if units is None:
        raise GridFileError(
            f"{src}: variable '{var}' has no 'units' attribute: expected one of {sorted(table)}"
        )
    units = str(units).strip()
    if units not in table or table[units] is None:
        raise GridFileError(
            f"{src}: variable '{var}' units = {units!r}: expected one of "
            f"{sorted(k for k, v in table.items() if v is not None)}"
        )
    return table[units]


def _check_axis(src: str, name: str, values: np.ndarray, units, expect_units: str) -> np.ndarray:
    if units is None or str(units).strip() not in (expect_units, "degrees", "degree"):
        raise GridFileError(
            f"{src}: coordinate '{name}' units = {units!r}: expected '{expect_units}'"
        )
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size < 4:
        raise GridFileError(f"{src}: coordinate '{name}' has shape {v.shape}: expected >= 4 values")
    if not np.all(np.isfinite(v)):
        raise GridFileError(f"{src}: coordinate '{name}' contains NaN/inf: expected finite degrees")
    d = np.diff(v)
    if not (np.all(d > 0) or np.all(d < 0)):
        bad = int(np.argmax((d <= 0) if d[0] > 0 else (d >= 0)))
        raise GridFileError(
            f"{src}: coordinate '{name}' is not strictly monotonic (at index {bad + 1}: "
            f"{v[bad]} then {v[bad + 1]}): expected evenly spaced values"
        )
    step = (v[-1] - v[0]) / (v.size - 1)
    dev = np.max(np.abs(d - step))
    if dev > 1e-6 * abs(step) + 1e-9:
        raise GridFileError(
            f"{src}: coordinate '{name}' is irregular (spacing varies by {dev:.3g} deg around "
            f"{step:.6g} deg): expected a regular grid"
        )
    return v


def read_layer(
    path: str | Path,
    name: str | None = None,
    serve: str | None = None,
    default_serve: str = "everywhere",
) -> GridLayer:
    """Load and validate a layer file (format in the module docstring).

    Parameters
    ----------
    path : path
        netCDF file.
    name : str, optional
        Layer name; default the file's ``layer_name`` attribute or its stem.
    serve : str, optional
        Override the file's ``serve`` attribute (``"everywhere"`` / ``"land"``).
    default_serve : str
        Used when neither ``serve`` nor the file's attribute says.

    Raises
    ------
    GridFileError
        Any problem with the file (named, with the value seen and what was expected).
    """
    import xarray as xr

    p = Path(path)
    src = str(p)
    if not p.is_file():
        raise GridFileError(f"{src}: grid file not found")
    try:
        ds = xr.open_dataset(p, engine="netcdf4", mask_and_scale=True)
    except Exception as exc:  # netCDF4 raises OSError / ValueError variants
        raise GridFileError(f"{src}: cannot be read as netCDF: {exc}") from None
    with ds:
        if "disturbance" not in ds.data_vars:
            raise GridFileError(
                f"{src}: no variable 'disturbance': expected the dg_z/dz disturbance "
                f"(found {sorted(ds.data_vars)})"
            )
        var = ds["disturbance"]
        dims = tuple(var.dims)
        if dims not in DIM_NAMES:
            raise GridFileError(
                f"{src}: variable 'disturbance' has dimensions {dims}: expected one of "
                f"{[list(d) for d in DIM_NAMES]}"
            )
        ydim, xdim = dims
        for d in dims:
            if d not in ds.coords:
                raise GridFileError(f"{src}: dimension '{d}' has no coordinate variable")
        lat = _check_axis(src, ydim, ds[ydim].values, ds[ydim].attrs.get("units"),
                          "degrees_north")  # fmt: skip
        lon = _check_axis(src, xdim, ds[xdim].values, ds[xdim].attrs.get("units"),
                          "degrees_east")  # fmt: skip
        if lat[0] < -90 or lat[-1] > 90 or lat[-1] < -90 or lat[0] > 90:
            raise GridFileError(f"{src}: latitudes {lat[0]}..{lat[-1]}: expected within +-90")
        fac = _units_factor(src, "disturbance", var.attrs.get("units"), E_UNITS)
        vals = np.asarray(var.values, dtype=float) * fac
        n_bad = int(np.count_nonzero(~np.isfinite(vals)))
        if n_bad:
            iy, ix = np.argwhere(~np.isfinite(vals))[0]
            raise GridFileError(
                f"{src}: variable 'disturbance' has {n_bad} NaN/void value(s) (first at lat "
                f"{lat[iy]:.5f}, lon {lon[ix]:.5f}): expected a complete grid (fill voids first)"
            )
        if "disturbance_dh" in ds.data_vars:
            dv = ds["disturbance_dh"]
            if tuple(dv.dims) != dims:
                raise GridFileError(
                    f"{src}: variable 'disturbance_dh' has dimensions {tuple(dv.dims)}: "
                    f"expected {dims}"
                )
            dfac = _units_factor(src, "disturbance_dh", dv.attrs.get("units"), E_PER_M_UNITS)
            dvals = np.asarray(dv.values, dtype=float) * dfac
            if not np.all(np.isfinite(dvals)):
                raise GridFileError(
                    f"{src}: variable 'disturbance_dh' has NaN/void values: expected a "
                    f"complete grid"
                )
        else:
            dvals = None
        attrs = dict(ds.attrs)
        if "height_m" not in attrs:
            raise GridFileError(
                f"{src}: no global attribute 'height_m': expected the grid's ellipsoidal height"
            )
        try:
            height = float(attrs["height_m"])
            hrange = float(attrs.get("height_range_m", DEFAULT_HEIGHT_RANGE_M))
        except (TypeError, ValueError):
            raise GridFileError(
                f"{src}: attribute 'height_m' = {attrs['height_m']!r} / 'height_range_m' = "
                f"{attrs.get('height_range_m')!r}: expected numbers in metres"
            ) from None
        if not (math.isfinite(height) and -1000 <= height <= 50000) or not hrange >= 0:
            raise GridFileError(
                f"{src}: attribute 'height_m' = {height}, 'height_range_m' = {hrange}: expected "
                f"a height in [-1000, 50000] m and a range >= 0"
            )
        serve = serve or str(attrs.get("serve", default_serve))
        if serve not in SERVE_CHOICES:
            raise GridFileError(
                f"{src}: attribute 'serve' = {serve!r}: expected one of {list(SERVE_CHOICES)}"
            )
        land = None
        if "land" in ds.data_vars:
            land = (np.asarray(ds["land"].values) > 0).astype(np.uint8)
    if lat[1] < lat[0]:
        lat = lat[::-1]
        vals = vals[::-1]
        dvals = None if dvals is None else dvals[::-1]
        land = None if land is None else land[::-1]
    if lon[1] < lon[0]:
        lon = lon[::-1]
        vals = vals[:, ::-1]
        dvals = None if dvals is None else dvals[:, ::-1]
        land = None if land is None else land[:, ::-1]
    if dvals is None:
        dvals = fft_height_derivative(vals, lat, lon, src)
    if serve == "land" and land is None:
        from gravfg.maps.landmask import land_mask_grid

        land = land_mask_grid(lat, lon)
    return GridLayer(
        name=name or str(attrs.get("layer_name", p.stem)),
        lat=np.radians(lat),
        lon=np.radians(lon),
        height=height,
        height_range=hrange,
        disturbance=np.ascontiguousarray(vals),
        disturbance_dh=np.ascontiguousarray(dvals),
        serve=serve,
        land=land,
        source=src,
        attrs=attrs,
    )


def _local_metres(lat_deg: np.ndarray, lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Easting/northing (m) of a lat/lon grid in a local equirectangular projection.

    The projection is conformal only at the mean latitude; over a few degrees the east scale is
    off by up to ~1-2 %, which is what an FFT on a lat/lon grid can do without regridding.
    """
    lat0 = math.radians(float(np.mean(lat_deg)))
    r_n, r_e = earth.radii(lat0)
    north = np.radians(lat_deg) * float(r_n)
    east = np.radians(lon_deg) * float(r_e) * math.cos(lat0)
    return east, north


def fft_height_derivative(
    values: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray, src: str = "<grid>"
) -> np.ndarray:
    """Vertical (upward) derivative of a gridded harmonic field by FFT (harmonica).

    Uses ``harmonica.derivative_upward`` on a local equirectangular projection of the grid
    (see :func:`_local_metres`), with harmonica's default padding against edge effects.
    Returns an array like ``values`` in its units per metre.
    """
    try:
        import harmonica as hm
        import xarray as xr
    except ImportError:
        raise GridFileError(
            f"{src}: no variable 'disturbance_dh' and harmonica is not installed: expected "
            f"either the derivative in the file or pip install 'gravfg[terrain]'"
        ) from None
    east, north = _local_metres(lat_deg, lon_deg)
    grid = xr.DataArray(values, coords={"northing": north, "easting": east},
                        dims=("northing", "easting"))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # xrft/harmonica deprecation chatter
        return np.asarray(hm.derivative_upward(grid).values, dtype=float)


def upward_continue(
    values: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray, dh: float
) -> np.ndarray:
    """Upward-continue a gridded harmonic field by ``dh`` metres (FFT, harmonica).

    This is how a surface grid (e.g. a gradient grid given on the topography or at sea level)
    is brought to flight altitude; harmonica's ``upward_continuation`` rather than our own FFT
    (it pads the grid to reduce edge effects). Projection as in :func:`_local_metres`.
    """
    import harmonica as hm
    import xarray as xr

    east, north = _local_metres(lat_deg, lon_deg)
    grid = xr.DataArray(values, coords={"northing": north, "easting": east},
                        dims=("northing", "easting"))  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return np.asarray(hm.upward_continuation(grid, dh).values, dtype=float)


# ---------------------------------------------------------------------------- numba kernels
_FAST = {"contract", "reassoc", "arcp", "nsz"}  # no 'nnan': NaN inputs must stay NaN


@njit(cache=True, fastmath=_FAST)
def layer_kernel(
    lat, lon, h, geom, fields, normal, rows, land, land_only, index, gradient, out, which
):
    """Serve the points not yet served (``which < 0``) that this layer covers.

    Parameters
    ----------
    lat, lon, h : ndarray, shape (n,)
        rad, rad, m.
    geom : ndarray, shape (6,)
        lat0, dlat, lon0, dlon (rad), grid height (m), height range (m).
    fields : ndarray of float32, shape (nlat, nlon, 2)
        Disturbance at the grid height (s^-2) and its height derivative (s^-2/m).
    normal : ndarray, shape (2, nlat)
        Normal gradient at the grid height on each row and its height derivative.
    rows : ndarray, shape (3, nlat)
        R_N, R_E (m) and cos(lat) on each row, interpolated linearly (relative error < 1e-8
        at arc-minute spacing).
    land : ndarray of uint8, shape (nlat, nlon) or (1, 1)
        Land mask (used when ``land_only``).
    index : int
        Layer number written into ``which``.
    gradient : bool
        Also fill the horizontal gradient.
    out : ndarray, shape (4, n)
        dgz_dz, disturbance, d_north, d_east (written for the points served here).
    which : ndarray of int64, shape (n,)
        Serving layer per point (-1 = none yet; -2 = covered but outside the height range).
    """
    lat0, dlat, lon0, dlon, h0, hr = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5]
    nlat = fields.shape[0]
    nlon = fields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        fy = (lat[k] - lat0) / dlat
        fx = (lon[k] - lon0) / dlon
        if not (fy >= 1.0 and fy <= nlat - 2 and fx >= 1.0 and fx <= nlon - 2):
            continue
        if land_only:
            if land[int(fy + 0.5), int(fx + 0.5)] == 0:
                continue
        dh = h[k] - h0
        if not abs(dh) <= hr:
            which[k] = -2
            continue
        iy = min(int(fy), nlat - 3)
        ix = min(int(fx), nlon - 3)
        ty = fy - iy
        tx = fx - ix
        # Catmull-Rom weights and their derivatives
        t2 = tx * tx
        t3 = t2 * tx
        wx0 = 0.5 * (-t3 + 2.0 * t2 - tx)
        wx1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wx2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + tx)
        wx3 = 0.5 * (t3 - t2)
        dx0 = 0.5 * (-3.0 * t2 + 4.0 * tx - 1.0)
        dx1 = 0.5 * (9.0 * t2 - 10.0 * tx)
        dx2 = 0.5 * (-9.0 * t2 + 8.0 * tx + 1.0)
        dx3 = 0.5 * (3.0 * t2 - 2.0 * tx)
        t2 = ty * ty
        t3 = t2 * ty
        wy0 = 0.5 * (-t3 + 2.0 * t2 - ty)
        wy1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wy2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + ty)
        wy3 = 0.5 * (t3 - t2)
        dy0 = 0.5 * (-3.0 * t2 + 4.0 * ty - 1.0)
        dy1 = 0.5 * (9.0 * t2 - 10.0 * ty)
        dy2 = 0.5 * (-9.0 * t2 + 8.0 * ty + 1.0)
        dy3 = 0.5 * (3.0 * t2 - 2.0 * ty)
        v = 0.0
        vy = 0.0
        vx = 0.0
        for a in range(4):
            row = iy - 1 + a
            c = ix - 1
            f0 = fields[row, c, 0] + dh * fields[row, c, 1]
            f1 = fields[row, c + 1, 0] + dh * fields[row, c + 1, 1]
            f2 = fields[row, c + 2, 0] + dh * fields[row, c + 2, 1]
            f3 = fields[row, c + 3, 0] + dh * fields[row, c + 3, 1]
            sv = (wx0 * f0 + wx1 * f1) + (wx2 * f2 + wx3 * f3)
            sx = (dx0 * f0 + dx1 * f1) + (dx2 * f2 + dx3 * f3)
            if a == 0:
                wa, da = wy0, dy0
            elif a == 1:
                wa, da = wy1, dy1
            elif a == 2:
                wa, da = wy2, dy2
            else:
                wa, da = wy3, dy3
            v += wa * sv
            vy += da * sv
            vx += wa * sx
        r0 = iy - 1
        n0 = normal[0, r0] + dh * normal[1, r0]
        n1 = normal[0, r0 + 1] + dh * normal[1, r0 + 1]
        n2 = normal[0, r0 + 2] + dh * normal[1, r0 + 2]
        n3 = normal[0, r0 + 3] + dh * normal[1, r0 + 3]
        out[0, k] = (wy0 * n0 + wy1 * n1) + (wy2 * n2 + wy3 * n3) + v
        out[1, k] = v
        if gradient:
            ny = (dy0 * n0 + dy1 * n1) + (dy2 * n2 + dy3 * n3)
            r_n = rows[0, iy] + ty * (rows[0, iy + 1] - rows[0, iy])
            r_e = rows[1, iy] + ty * (rows[1, iy + 1] - rows[1, iy])
            cl = rows[2, iy] + ty * (rows[2, iy + 1] - rows[2, iy])
            out[2, k] = (vy + ny) / (dlat * (r_n + h[k]))
            out[3, k] = vx / (dlon * (r_e + h[k]) * cl)
        which[k] = index
