"""Spectral operations on a grid layer: vertical derivative and upward continuation by FFT."""

from __future__ import annotations

import math
import warnings

import numpy as np

from gravfg import earth
from gravfg.maps.errors import GridFileError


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
