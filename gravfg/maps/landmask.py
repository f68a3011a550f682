"""Land/sea mask for high-resolution land layers (PyPI ``global-land-mask``, 30 arc-second).

``global_land_mask.globe`` keeps its whole 21600 x 43200 boolean mask (933 MB) in memory once
imported, and inflating it from the package's compressed file costs several seconds each time.
The first call therefore writes the mask once, packed eight nodes a byte (117 MB), into the map
directory (``$GRAVFG_MAP_DIR`` or ``~/.cache/gravfg/maps``); every later call memory-maps it and
unpacks only the window it needs, in milliseconds. Where the map directory cannot be written the
compressed file is read as a whole, as the package does. The node lookup reproduces
``globe.is_land`` exactly (truncating index arithmetic; tested against it).
"""

from __future__ import annotations

import os

import numpy as np

from gravfg.maps.cache import map_dir
from gravfg.maps.errors import MapError


def _mask_file() -> str:
    # Located, not imported: importing the package inflates its whole 933 MB mask.
    import importlib.util

    spec = importlib.util.find_spec("global_land_mask")
    if spec is None or not spec.submodule_search_locations:
        raise MapError(
            "land mask: package 'global-land-mask' is not installed: expected it for layers that "
            "serve land only (pip install global-land-mask)"
        )
    path = os.path.join(spec.submodule_search_locations[0], "globe_combined_mask_compressed.npz")
    if not os.path.isfile(path):
        raise MapError(
            f"land mask: {path} is missing from the installed 'global-land-mask' package: "
            "expected its mask file (pip install --force-reinstall global-land-mask)"
        )
    return path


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
    glat, glon, ocean_rows = _ocean_mask()
    iy = _index(lat_deg, glat)
    ix = _index(lon_deg, glon)
    window = ocean_rows(iy.min(), iy.max() + 1, ix.min(), ix.max() + 1)
    sub = window[np.ix_(iy - iy.min(), ix - ix.min())]
    return (~sub).astype(np.uint8)


def _ocean_mask():
    """The mask's axes and a reader of its ocean flags over a block of rows and columns."""
    src = _mask_file()
    packed_file = _packed_file(src)
    if packed_file is not None:
        try:
            with np.load(packed_file.with_suffix(".axes.npz")) as z:
                glat, glon = z["lat"], z["lon"]
            packed = np.load(packed_file, mmap_mode="r")
            if packed.shape == (glat.size, -(-glon.size // 8)):
                return glat, glon, _packed_reader(packed)
        except (OSError, ValueError, KeyError):
            pass  # a damaged or partial cache: rebuilt below
    with np.load(src) as z:
        glat, glon = z["lat"], z["lon"]
        ocean = z["mask"]  # True = ocean; about 1 GB while we hold it
    if packed_file is not None:
        _write_packed(packed_file, glat, glon, ocean)

    def rows(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        return np.array(ocean[r0:r1, c0:c1])

    return glat, glon, rows


def _packed_reader(packed: np.ndarray):
    def rows(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        b0, b1 = c0 // 8, -(-c1 // 8)
        bits = np.unpackbits(np.asarray(packed[r0:r1, b0:b1]), axis=1)
        return bits[:, c0 - 8 * b0 : c1 - 8 * b0].astype(bool)

    return rows


def _packed_file(src: str):
    """The packed mask's cache file for this mask file, or None where no cache can be kept."""
    try:
        size = os.path.getsize(src)
    except OSError:
        return None
    return map_dir() / f"land_mask_packed_{size}.npy"


def _write_packed(path, glat: np.ndarray, glon: np.ndarray, ocean: np.ndarray) -> None:
    """Write the packed mask and its axes atomically; a cache that cannot be written is skipped."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp_axes = path.with_name(f"{path.name}.{os.getpid()}.axes.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp_axes, "wb") as f:
            np.savez(f, lat=glat, lon=glon)
        with open(tmp, "wb") as f:
            np.save(f, np.packbits(ocean, axis=1))
        os.replace(tmp_axes, path.with_suffix(".axes.npz"))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only or full map directory: every call reads the compressed file
    finally:
        for t in (tmp, tmp_axes):
            try:
                os.unlink(t)
            except OSError:
                pass


def _index(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    v = np.clip(v, axis.min(), axis.max())
    return ((v - axis[0]) / (axis[1] - axis[0])).astype(np.int64)
