"""SRTM tiles for a route: which 1 deg tiles its corridor needs, found on disk or fetched.

The corridor
------------
A point of the route needs the residual terrain (:mod:`gravfg.maps.terrain`) around it out to
the distance beyond which the terrain left out changes ``dg_z/dz`` by less than a tolerance.
The residual terrain has no mean at the 9 km scale, so what is left out beyond a distance R is
a sum of many small contributions of both signs, each decaying as 1/r^3 (the far field of the
``g_zz`` kernel, ``G rho dV (2 z^2 - r^2) / (r^2 + z^2)^(5/2)`` at height z). Modelled as a
random field of rms ``sigma_r`` whose cells of ``L x L`` are independent, the left-out part has

    rms(R) = G rho sigma_r L sqrt(2 pi I(R, z)),   I(R, z) = int_R^inf K(r, z)^2 r dr
           -> G rho sigma_r L sqrt(pi / 2) / R^2   for R >> z.

Calibrated on the Provence tiles (N43E006, N43E007; residual rms 143 m over land, 104 m over
everything; 300 points at 3000 m, the terrain beyond R summed cell by cell): the measured rms
is 0.25, 0.070 and 0.030 E at R = 10, 20 and 30 km, i.e. 27 E km^2 / R^2, which the model
matches with ``L`` = 0.9 km (the residual's autocorrelation falls to 0.5 at 1.3 km). With
``sigma_r`` = 150 m (:data:`RESIDUAL_RMS_M`, a little above Provence's, for Alpine relief),
``L`` = 900 m and ``G rho`` = 178 E, the left-out terrain stays below :data:`REACH_TOLERANCE_E`
= 0.01 E rms beyond R = 55 km at 3000 m (the worst of the 300 points is about 3.5 times the
rms). The height enters through ``z`` only (R shrinks by 5 % at 10 km: the far kernel is
nearly independent of height); :func:`reach_m` solves the model for R.

The corridor's half-width adds the layer's margin (``margin_deg``, 0.05 deg, ~5.6 km): the
layer drops that strip inside the tiles' edges, so tiles reaching ``reach + margin`` from every
point of the route give a layer that serves the route and a band of ``reach`` around it, each
point with its terrain out to the reach. The layer is one rectangular grid, so the tiles built
over are those of the rectangle spanning the corridor's tiles (:func:`rectangle`).

Tile sources
------------
:func:`local_tiles` takes them from a directory (``N43E006.hgt`` or ``.hgt.gz``, SRTM3 or
SRTM1); :func:`fetch_tiles` downloads them over HTTP(S) into a cache (by default the public AWS
Terrain Tiles "skadi" layout, :data:`DEFAULT_TILE_URL`, gzipped SRTM1/SRTM3 ``.hgt``). Each
tile is written to a temporary name while it arrives, checked (gzip complete, size SRTM3 or
SRTM1) and stored in the cache as an SRTM3 ``.hgt`` (SRTM1 decimated to every third sample,
:func:`gravfg.maps.terrain.decode_hgt`) only when complete; a tile that fails the check is an
error naming it and its URL and leaves nothing in the cache. Tiles already in the cache are not
fetched again, so an interrupted run resumes where it stopped; a connection lost mid-tile is
retried :data:`RETRIES` times with exponential backoff (:data:`BACKOFF_S`, doubling), asking
the server for the rest of the file (HTTP Range) when it can give it. HTTP 404 means that the
service has no tile there: SRTM has none over the open sea, and the skadi service answers 404
for an all-ocean tile, so a 404 tile is taken as sea (every height 0) with a notice, and
remembered in the cache (``N43E008.sea``) so it is not asked again. A service that cannot be
reached is an error, never sea.
"""

from __future__ import annotations

import dataclasses
import gzip
import http.client
import math
import os
import sys
import time
import urllib.error
import urllib.request
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gravfg import earth
from gravfg.maps.errors import GridFileError, MapError
from gravfg.maps.terrain import DENSITY, SRTM3_N, G, decode_hgt, tile_name
from gravfg.units import EOTVOS

#: The public AWS Terrain Tiles (Mapzen "skadi") layout: gzipped SRTM ``.hgt`` per 1 deg tile.
DEFAULT_TILE_URL = "https://s3.amazonaws.com/elevation-tiles-prod/skadi/{band}/{tile}.hgt.gz"
#: rms of the terrain left out beyond the corridor, E (the module's docstring).
REACH_TOLERANCE_E = 0.01
#: rms of the residual terrain assumed for the reach, m (Provence: 143 m over land).
RESIDUAL_RMS_M = 150.0
#: Side of the residual terrain's independent cells, m (fitted on Provence).
RESIDUAL_CELL_M = 900.0
#: Retries of a tile after a transient failure (connection refused or lost, timeout, HTTP 5xx).
RETRIES = 3
#: First wait before a retry, s; doubled at each retry (1, 2, 4 s).
BACKOFF_S = 1.0
_TRANSIENT_HTTP = (408, 425, 429, 500, 502, 503, 504)
_CHUNK = 1 << 16


class TileError(MapError):
    """A tile is missing, cannot be fetched or fails its checks; the message names it."""


def reach_m(
    height_m: float,
    tolerance_E: float = REACH_TOLERANCE_E,
    density: float = DENSITY,
    residual_rms_m: float = RESIDUAL_RMS_M,
    cell_m: float = RESIDUAL_CELL_M,
) -> float:
    """Distance beyond which the residual terrain adds less than ``tolerance_E`` rms, m.

    The random-field model of the module's docstring at height ``height_m`` above the masses,
    solved for R by bisection (the rms decreases monotonically with R).
    """
    if tolerance_E <= 0:
        raise MapError(f"argument 'tolerance_E' = {tolerance_E}: expected a positive value")
    z = max(float(height_m), 0.0)
    amp = G * density * residual_rms_m * cell_m / EOTVOS  # E m^2

    def rms(r: float) -> float:
        w = r * r + z * z
        integral = 0.5 * (9 * z**4 / (4 * w**4) - 2 * z * z / w**3 + 1 / (2 * w * w))
        return amp * math.sqrt(2 * math.pi * max(integral, 0.0))

    lo, hi = 1.0, 1.0e7
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if rms(mid) > tolerance_E else (lo, mid)
        if hi / lo < 1 + 1e-9:
            break
    return hi


def corridor_half_width_m(
    height_m: float, margin_deg: float = 0.05, tolerance_E: float = REACH_TOLERANCE_E
) -> tuple[float, float, float]:
    """The corridor's half-width for a route at ``height_m``: reach plus the layer's margin.

    Returns
    -------
    half_width, reach, margin : float
        Metres; ``margin`` is ``margin_deg`` of latitude (the larger of its two extents).
    """
    reach = reach_m(height_m, tolerance_E)
    margin = math.radians(margin_deg) * float(earth.radii(math.radians(45.0))[0])
    return reach + margin, reach, margin


def corridor_tiles(
    lat_deg: np.ndarray, lon_deg: np.ndarray, half_width_m: float, spacing_m: float = 1000.0
) -> list[tuple[int, int]]:
    """The 1 deg tiles within ``half_width_m`` of a polyline, as south-west corners (lat0, lon0).

    The polyline's vertices are joined by straight lines in latitude and longitude, sampled
    every ``spacing_m`` at most; a tile is needed when its nearest point lies within the
    half-width of a sample (local east/north metres at the sample: exact to < 1 % over 100 km).
    Longitudes are wrapped into [-180, 180).
    """
    lat = np.atleast_1d(np.asarray(lat_deg, float))
    lon = np.atleast_1d(np.asarray(lon_deg, float))
    if lat.shape != lon.shape or lat.size == 0 or not np.all(np.isfinite(lat + lon)):
        raise MapError("corridor: expected finite latitudes and longitudes of the same length")
    if half_width_m < 0:
        raise MapError(f"argument 'half_width_m' = {half_width_m}: expected >= 0")
    pts_lat, pts_lon = [lat[:1]], [lon[:1]]
    for k in range(1, lat.size):
        r_n, r_e = (float(v) for v in earth.radii(math.radians(lat[k])))
        d = math.hypot(
            math.radians(lat[k] - lat[k - 1]) * r_n,
            math.radians(lon[k] - lon[k - 1]) * r_e * math.cos(math.radians(lat[k])),
        )
        n = max(int(math.ceil(d / spacing_m)), 1)
        u = np.arange(1, n + 1) / n
        pts_lat.append(lat[k - 1] + u * (lat[k] - lat[k - 1]))
        pts_lon.append(lon[k - 1] + u * (lon[k] - lon[k - 1]))
    la = np.concatenate(pts_lat)
    lo = np.concatenate(pts_lon)
    r_n, r_e = earth.radii(np.radians(la))
    m_lat = np.radians(1.0) * r_n  # metres per degree
    m_lon = np.radians(1.0) * r_e * np.maximum(np.cos(np.radians(la)), 1e-6)
    dlat = half_width_m / m_lat
    dlon = np.minimum(half_width_m / m_lon, 180.0)
    found: set[tuple[int, int]] = set()
    for i0 in range(int(np.floor(np.min(la - dlat))), int(np.floor(np.max(la + dlat))) + 1):
        if i0 < -90 or i0 > 89:
            continue
        for j0 in range(int(np.floor(np.min(lo - dlon))), int(np.floor(np.max(lo + dlon))) + 1):
            near_n = (np.clip(la, i0, i0 + 1) - la) * m_lat
            near_e = (np.clip(lo, j0, j0 + 1) - lo) * m_lon
            if np.any(near_n**2 + near_e**2 <= half_width_m**2):
                found.add((i0, (j0 + 180) % 360 - 180))
    return sorted(found)


def rectangle(tiles: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Every tile of the smallest rectangle of 1 deg tiles holding ``tiles``.

    Longitudes across the antimeridian are refused (the layer is one grid in longitude).
    """
    if not tiles:
        raise MapError("corridor: no tiles")
    lats = [t[0] for t in tiles]
    lons = [t[1] for t in tiles]
    if max(lons) - min(lons) > 180:
        raise MapError(
            "corridor: the tiles span the antimeridian; a terrain layer is one grid in longitude"
        )
    return [
        (i, j) for i in range(min(lats), max(lats) + 1) for j in range(min(lons), max(lons) + 1)
    ]


def tile_url(template: str, lat0: int, lon0: int) -> str:
    """The URL of one tile: ``{band}`` is its latitude band (``N43``), ``{tile}`` its name."""
    name = tile_name(lat0, lon0)
    try:
        return template.format(band=name[:3], tile=name)
    except (KeyError, IndexError, ValueError) as exc:
        raise MapError(
            f"argument '--tile-url' = {template!r}: {exc!r}: expected a URL with the fields "
            "{band} (e.g. N43) and {tile} (e.g. N43E006) only"
        ) from None


def local_tiles(
    keys: list[tuple[int, int]], srtm_dir: str | Path, hint: str = ""
) -> dict[tuple[int, int], Path]:
    """The files of ``keys`` in ``srtm_dir`` (``NAME.hgt``, else ``NAME.hgt.gz``).

    Raises
    ------
    TileError
        Naming every missing tile, the directory and ``hint`` (the command that fetches them).
    """
    d = Path(srtm_dir)
    if not d.is_dir():
        raise TileError(f"argument '--srtm-dir' = {str(d)!r}: not a directory")
    out, missing = {}, []
    for key in keys:
        name = tile_name(*key)
        for cand in (d / f"{name}.hgt", d / f"{name}.hgt.gz"):
            if cand.is_file():
                out[key] = cand
                break
        else:
            missing.append(name)
    if missing:
        raise TileError(
            f"{d}: tile{'s' if len(missing) > 1 else ''} {', '.join(missing)} not found "
            f"(looked for NAME.hgt and NAME.hgt.gz); {hint or 'put the SRTM3 tiles there'}"
        )
    return out


def cached_tile(cache_dir: Path, key: tuple[int, int]) -> tuple[bool, Path | None]:
    """Whether the cache holds tile ``key`` complete, and its file (None: sea)."""
    name = tile_name(*key)
    hgt = cache_dir / f"{name}.hgt"
    if hgt.is_file() and hgt.stat().st_size == 2 * SRTM3_N * SRTM3_N:
        return True, hgt
    if (cache_dir / f"{name}.sea").is_file():
        return True, None
    return False, None


def fetch_tiles(
    keys: list[tuple[int, int]],
    cache_dir: str | Path,
    url_template: str = DEFAULT_TILE_URL,
    retries: int = RETRIES,
    timeout_s: float = 30.0,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[tuple[int, int], Path | None]:
    """Tiles ``keys`` from the cache, fetching those it lacks from ``url_template``.

    Parameters
    ----------
    keys : list of (int, int)
        South-west corners of the tiles.
    cache_dir : path
        Where complete tiles are kept (SRTM3 ``NAME.hgt``; ``NAME.sea`` for a 404 tile).
    url_template : str
        ``{band}`` and ``{tile}`` are replaced (:func:`tile_url`).
    retries : int
        Retries of a tile after a transient failure (then an error).
    progress : bool
        Show a progress bar (bytes, on stderr) while fetching.

    Returns
    -------
    dict
        ``{(lat0, lon0): path of the SRTM3 .hgt, or None for sea}``.

    Raises
    ------
    TileError
        The service cannot be reached, answers an error other than 404, or a tile fails its
        checks (the message names the tile and its URL).
    """
    say = log or (lambda s: None)
    if retries < 0:
        raise MapError(f"argument '--retries' = {retries}: expected a count >= 0")
    cache = Path(cache_dir)
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TileError(f"tile cache {str(cache)!r}: cannot create it ({exc})") from None
    out: dict[tuple[int, int], Path | None] = {}
    todo = []
    for key in keys:
        done, path = cached_tile(cache, key)
        if done:
            out[key] = path
        else:
            todo.append(key)
    n_sea = sum(1 for k in out if out[k] is None)
    say(
        f"tiles: {len(keys) - len(todo)} of {len(keys)} in the cache {cache}"
        + (f" ({n_sea} sea)" if n_sea else "")
        + (f"; fetching {len(todo)} from {url_template}" if todo else "")
    )
    if not todo:
        return out
    from tqdm import tqdm

    sizes: list[int] = []
    with tqdm(
        total=None, unit="B", unit_scale=True, unit_divisor=1024, file=sys.stderr,
        disable=not progress, desc=f"SRTM tiles 0/{len(todo)}", dynamic_ncols=True,
    ) as bar:  # fmt: skip

        def expect(size: int | None, left: int) -> None:
            # honest ETA: bytes seen and announced, the unknown tiles at the mean size so far
            if size is not None:
                sizes.append(size)
            if sizes:
                bar.total = int(sum(sizes) + left * float(np.mean(sizes)))
                bar.refresh()

        for k, key in enumerate(todo):
            name = tile_name(*key)
            url = tile_url(url_template, *key)
            bar.set_description(f"SRTM tiles {k}/{len(todo)} {name}")
            left = len(todo) - k - 1
            got = _fetch(url, name, cache, retries, timeout_s, bar, lambda n, m=left: expect(n, m))
            if got is None:
                _write_atomic(
                    cache / f"{name}.sea", f"HTTP 404 from {url}: no SRTM tile (sea)\n".encode()
                )
                with bar.external_write_mode():
                    say(f"{name}: no tile at {url} (HTTP 404): taken as sea (heights 0)")
                expect(None, len(todo) - k - 1)
                out[key] = None
            else:
                out[key] = got
        bar.set_description(f"SRTM tiles {len(todo)}/{len(todo)}")
    return {key: out[key] for key in keys}


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _fetch(url: str, name: str, cache: Path, retries: int, timeout_s: float, bar, expect):
    """One tile into ``cache/NAME.hgt`` (checked), or None for HTTP 404 (sea)."""
    for stale in cache.glob(f".{name}.*.download"):  # left by a process that was killed
        if not _alive(stale.name.split(".")[2]):
            stale.unlink(missing_ok=True)
    part = cache / f".{name}.{os.getpid()}.download"  # this process's own, removed at the end
    try:
        if not _download(url, name, part, retries, timeout_s, bar, expect):
            return None
        raw = _check(part.read_bytes(), url, name)
        hgt = cache / f"{name}.hgt"
        _write_atomic(hgt, raw.astype(">i2").tobytes())
        return hgt
    finally:
        part.unlink(missing_ok=True)


def _alive(pid: str) -> bool:
    """Whether the process ``pid`` (a download's owner) still runs."""
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError, OverflowError):
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _download(url: str, name: str, part: Path, retries: int, timeout_s: float, bar, expect):
    """The tile's bytes into ``part``, retried with backoff; False for HTTP 404."""
    state = {"announced": False}
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(BACKOFF_S * 2 ** (attempt - 1))
        have = part.stat().st_size if part.exists() else 0
        try:
            _attempt(url, part, have, timeout_s, bar, expect, state)
            return True
        except urllib.error.HTTPError as exc:
            if exc.code == 404:
                return False
            if exc.code == 416 and have:  # the server cannot resume: start again
                part.unlink(missing_ok=True)
                bar.update(-have)
            elif exc.code not in _TRANSIENT_HTTP:
                raise TileError(
                    f"tile {name}: {url}: HTTP {exc.code} {exc.reason}: expected the tile "
                    "(check --tile-url)"
                ) from None
            why = f"HTTP {exc.code} {exc.reason}"
        except http.client.IncompleteRead:
            why = f"connection lost after {part.stat().st_size if part.exists() else 0} bytes"
        except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
            reason = getattr(exc, "reason", None) or exc
            why = reason if isinstance(reason, str) else f"{type(reason).__name__}: {reason}"
    what = "download failed" if part.exists() else "cannot reach the tile service"
    raise TileError(
        f"tile {name}: {url}: {what} ({why}) after {retries + 1} attempt"
        f"{'s' if retries else ''}; check the connection and --tile-url, or build from tiles on "
        "disk with --srtm-dir DIR"
    )


def _attempt(url: str, part: Path, have: int, timeout_s: float, bar, expect, state) -> None:
    """One request: the whole file, or its rest from byte ``have`` when the server can."""
    req = urllib.request.Request(url, headers={"User-Agent": "gravfg"})
    if have:
        req.add_header("Range", f"bytes={have}-")
    with urllib.request.urlopen(req, timeout=timeout_s) as resp:
        start = _range_start(resp) if have and resp.status == 206 else 0
        if start != have:  # the server sends the whole file again
            bar.update(-have)
            have = 0
        length = resp.headers.get("Content-Length")
        length = int(length) if length and length.isdigit() else None
        if not state["announced"]:
            state["announced"] = True
            expect(None if length is None else length + have)
        counted = 0
        with open(part, "ab" if have else "wb") as f:
            while chunk := resp.read(_CHUNK):
                f.write(chunk)
                counted += len(chunk)
                bar.update(len(chunk))
        if length is not None and counted != length:
            raise http.client.IncompleteRead(b"", length - counted)


def _check(data: bytes, url: str, name: str) -> np.ndarray:
    """SRTM3 samples of a downloaded tile: gzip complete (when gzipped), SRTM3 or SRTM1 size."""
    try:
        if data[:2] == b"\x1f\x8b":
            data = gzip.decompress(data)
        elif url.lower().endswith(".gz"):
            raise TileError(
                f"tile {name}: {url}: not a gzip file (it starts {data[:16]!r}); nothing was cached"
            )
        return decode_hgt(data, f"tile {name}: {url}")
    except (OSError, EOFError, zlib.error) as exc:
        raise TileError(
            f"tile {name}: {url}: not a complete gzip file ({exc}); nothing was cached"
        ) from None
    except GridFileError as exc:
        raise TileError(f"{exc}; nothing was cached") from None


def _range_start(resp) -> int:
    """The first byte of a 206 answer (``Content-Range: bytes START-END/TOTAL``), else 0."""
    cr = resp.headers.get("Content-Range", "")
    try:
        return int(cr.split()[1].split("-")[0])
    except (IndexError, ValueError):
        return 0


@dataclasses.dataclass(frozen=True)
class Piece:
    """One piece of a long corridor's land layer.

    Attributes
    ----------
    serve : (S, N, W, E)
        Degrees: the box the piece's layer serves (its part of the route, widened by the
        served half-width).
    region : (S, N, W, E)
        Degrees: the terrain modelled, ``serve`` widened by the terrain's reach on every side,
        so that every served point has its terrain out to the reach.
    tiles : list of (int, int)
        The rectangle of 1 deg tiles holding ``region``.
    """

    serve: tuple[float, float, float, float]
    region: tuple[float, float, float, float]
    tiles: list


def corridor_pieces(
    lat_deg: np.ndarray,
    lon_deg: np.ndarray,
    serve_m: float,
    reach: float,
    piece_m: float = 150e3,
) -> list[Piece]:
    """A route's corridor cut into pieces of at most ``piece_m`` of route each.

    Each piece serves its stretch of the route widened by ``serve_m`` and models the terrain
    ``reach`` further on every side, so its size, and the memory of its build, are bounded by
    ``piece_m + 2 (serve_m + reach)`` in each direction whatever the route's length.
    Consecutive pieces share the point where the route is cut, so their served boxes overlap by
    at least ``serve_m`` around it; in the overlap both model the same terrain out to the
    reach, and agree to the terrain left out beyond it (:data:`REACH_TOLERANCE_E` rms).
    """
    if piece_m <= 0 or serve_m < 0 or reach < 0:
        raise MapError(
            f"corridor pieces: piece {piece_m} m, served half-width {serve_m} m, reach {reach} m: "
            "expected a positive piece length and non-negative widths"
        )
    lat = np.atleast_1d(np.asarray(lat_deg, float))
    lon = np.atleast_1d(np.asarray(lon_deg, float))
    r_n, r_e = earth.radii(np.radians(lat))
    step = np.hypot(np.diff(np.radians(lat)) * r_n[1:],
                    np.diff(np.radians(lon)) * r_e[1:] * np.cos(np.radians(lat[1:])))  # fmt: skip
    s = np.concatenate([[0.0], np.cumsum(step)])
    n_pieces = max(int(math.ceil(s[-1] / piece_m)), 1)
    cuts = np.linspace(0.0, s[-1], n_pieces + 1)
    pieces = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        sel = (s >= a) & (s <= b)
        la = np.concatenate([np.interp([a, b], s, lat), lat[sel]])
        lo = np.concatenate([np.interp([a, b], s, lon), lon[sel]])
        serve = _widen((la.min(), la.max(), lo.min(), lo.max()), serve_m)
        region = _widen(serve, reach)
        tiles = rectangle(
            [(i, j) for i in range(int(math.floor(region[0])), int(math.ceil(region[1])))
             for j in range(int(math.floor(region[2])), int(math.ceil(region[3])))]
        )  # fmt: skip
        pieces.append(Piece(serve, region, tiles))
    return pieces


def _widen(box: tuple, d_m: float) -> tuple[float, float, float, float]:
    """A (S, N, W, E) box widened by ``d_m`` metres on every side (east at its poleward edge)."""
    s, n, w, e = box
    far = math.radians(min(max(abs(s), abs(n)) + math.degrees(d_m / 6.3e6), 89.0))
    r_n, r_e = (float(v) for v in earth.radii(far))
    dlat = math.degrees(d_m / min(r_n, r_e))
    dlon = math.degrees(d_m / (r_e * math.cos(far)))
    return (max(s - dlat, -90.0), min(n + dlat, 90.0), w - dlon, e + dlon)
