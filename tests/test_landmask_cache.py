"""The packed land-mask cache gives the mask file's own answer, and survives damage and read-only
directories (a synthetic mask file, so that each case costs milliseconds)."""

import os

import numpy as np
import pytest

from gravfg.maps import landmask


@pytest.fixture
def small_mask(tmp_path, monkeypatch):
    rng = np.random.default_rng(7)
    lat = np.linspace(89.9, -89.9, 37)  # descending, as the package's
    lon = np.linspace(-179.9, 179.9, 75)  # not a multiple of 8 columns
    ocean = rng.random((lat.size, lon.size)) < 0.6
    src = tmp_path / "mask.npz"
    np.savez_compressed(src, lat=lat, lon=lon, mask=ocean)
    monkeypatch.setattr(landmask, "_mask_file", lambda: str(src))
    monkeypatch.setenv("GRAVFG_MAP_DIR", str(tmp_path / "maps"))
    return lat, lon, ocean


def _expected(lat, lon, ocean, la, lo):
    iy = landmask._index(la, lat)
    ix = landmask._index(lo, lon)
    return (~ocean[np.ix_(iy, ix)]).astype(np.uint8)


QUERY = (np.linspace(-60.0, 70.0, 23), np.linspace(-170.0, 175.0, 41))


def test_cached_mask_equals_the_mask_file(small_mask, tmp_path):
    first = landmask.land_mask_grid(*QUERY)  # reads the file, writes the cache
    cache = list((tmp_path / "maps").glob("land_mask_packed_*.npy"))
    assert len(cache) == 1
    second = landmask.land_mask_grid(*QUERY)  # from the packed cache
    np.testing.assert_array_equal(first, _expected(*small_mask, *QUERY))
    np.testing.assert_array_equal(second, first)
    # every column offset within a byte: single-node windows across one row
    lat, lon, ocean = small_mask
    for j in range(lon.size):
        got = landmask.land_mask_grid(lat[[5]], lon[[j]])
        assert got[0, 0] == (0 if ocean[5, j] else 1)


def test_a_damaged_cache_is_rebuilt(small_mask, tmp_path):
    landmask.land_mask_grid(*QUERY)
    (cache,) = (tmp_path / "maps").glob("land_mask_packed_*.npy")
    cache.write_bytes(b"not a numpy file")
    np.testing.assert_array_equal(landmask.land_mask_grid(*QUERY), _expected(*small_mask, *QUERY))
    assert np.load(cache).dtype == np.uint8  # rewritten whole


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_map_directory_reads_the_file(small_mask, tmp_path):
    (tmp_path / "maps").mkdir()
    os.chmod(tmp_path / "maps", 0o500)
    try:
        got = landmask.land_mask_grid(*QUERY)
    finally:
        os.chmod(tmp_path / "maps", 0o700)
    np.testing.assert_array_equal(got, _expected(*small_mask, *QUERY))
    assert not list((tmp_path / "maps").iterdir())


def test_an_unwritable_cache_falls_back_without_leaving_files(small_mask, tmp_path):
    (tmp_path / "maps").write_text("a file where the map directory should be")
    got = landmask.land_mask_grid(*QUERY)
    np.testing.assert_array_equal(got, _expected(*small_mask, *QUERY))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["maps", "mask.npz"]
