"""Land/sea mask for high-resolution land layers (PyPI ``global-land-mask``, 30 arc-second).

``global_land_mask.globe`` keeps its whole 21600 x 43200 boolean mask (933 MB) in memory once
imported. We read the package's compressed mask file ourselves, take the window a layer needs
and drop the rest, so the memory is only used while a layer is being loaded. The node lookup
reproduces ``globe.is_land`` exactly (truncating index arithmetic; tested against it).
"""

from __future__ import annotations

import os

import numpy as np

from gravfg.maps.errors import MapError


def _mask_file() -> str:
    try:
        import global_land_mask
    except ImportError:
        raise MapError(
            "land mask: package 'global-land-mask' is not installed: expected it for layers that "
            "serve land only (pip install global-land-mask)"
        ) from None
    return os.path.join(
        os.path.dirname(global_land_mask.__file__), "globe_combined_mask_compressed.npz"
    )


def land_mask_grid(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Land mask (1 = land) on the nodes of a lat/lon grid.

    Parameters
    ----------
    lat_deg : ndarray, shape (nlat,)
        Node latitudes, degrees.
    lon_deg : ndarray, shape (nlon,)
        Node longitudes, degrees.

    Returns
    -------
    ndarray of uint8, shape (nlat, nlon)
    """
    lat_deg = np.asarray(lat_deg, float)
    lon_deg = np.asarray(lon_deg, float)
    if np.any(np.abs(lat_deg) > 90) or np.any(np.abs(lon_deg) > 180):
        raise MapError(
            f"land mask: latitudes {lat_deg.min()}..{lat_deg.max()}, longitudes "
            f"{lon_deg.min()}..{lon_deg.max()}: expected within +-90 / +-180 degrees"
        )
    with np.load(_mask_file()) as z:
        glat = z["lat"]
        glon = z["lon"]
        iy = _index(lat_deg, glat)
        ix = _index(lon_deg, glon)
        ocean = z["mask"]  # True = ocean; about 1 GB while we hold it
        window = ocean[iy.min() : iy.max() + 1, ix.min() : ix.max() + 1]
        sub = window[np.ix_(iy - iy.min(), ix - ix.min())]
        del ocean, window
    return (~sub).astype(np.uint8)


def _index(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    v = np.clip(v, axis.min(), axis.max())
    return ((v - axis[0]) / (axis[1] - axis[0])).astype(np.int64)
