"""The ``gravfg map`` command group (argument parsing only; the work is in the maps modules).

Wire it with ``register(subparsers)`` from the top-level parser. Negative numbers work as plain
arguments in every float form (``gravfg map sample 53.1 -2.8 3000``, ``-1e-3``, ``-.5``, ``-0``,
``-inf``): argparse itself takes only ``-2.8``-like forms for values, so each parser here takes
any argument that starts with ``-`` and parses as a float for a value (no option of these
parsers looks like a number; tested).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gravfg.maps.errors import MapError


class _NegativeNumber:
    """argparse's test of "a negative number, not an option", widened to every float form."""

    @staticmethod
    def match(text: str) -> bool:
        if not text.startswith("-") or text.startswith("--"):
            return False
        try:
            float(text)
        except ValueError:
            return False
        return True


def _numbers_as_values(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    # argparse's own pattern (-\d+ or -\d*.\d+) leaves -1e-3 to be taken as an option
    parser._negative_number_matcher = _NegativeNumber()
    return parser


def _refuse_existing(out: Path, overwrite: bool, what: str = "--out") -> None:
    """A layer file is never replaced unless asked: an existing ``--out`` needs ``--overwrite``."""
    if out.is_dir():
        raise MapError(f"argument '{what}' = {str(out)!r}: is a directory; give a file name in it")
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise MapError(
            f"argument '{what}' = {str(out)!r}: the file already exists; choose another "
            "--out, or give --overwrite to replace it"
        )


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``map`` command group to an argparse ``subparsers`` object.

    Returns the ``map`` parser. Each leaf command sets ``func(args) -> int`` (exit code).
    """
    p = subparsers.add_parser("map", help="gravity database: sample, build grids, figures")
    sub = p.add_subparsers(dest="map_command", metavar="COMMAND")
    sub.required = True

    s = _numbers_as_values(
        sub.add_parser(
            "sample",
            help="print dg_z/dz, the gravity disturbance vector and its gradient tensor (E, NED) "
            "at one point as JSON (a longitude beyond 180 is wrapped into (-180, 180])",
        )
    )
    s.add_argument("lat_deg", type=float, metavar="LAT_DEG")
    s.add_argument("lon_deg", type=float, metavar="LON_DEG")
    s.add_argument("height_m", type=float, metavar="HEIGHT_M")
    s.add_argument("--scenario", help="use this scenario's [map] instead of the default grid")
    s.set_defaults(func=_sample)

    b = _numbers_as_values(
        sub.add_parser("build", help="synthesise an EGM2008 grid layer from the coefficients")
    )
    b.add_argument("--region", nargs=4, type=float, required=True, metavar=("S", "N", "W", "E"),
                   help="degrees")  # fmt: skip
    b.add_argument("--height", type=float, required=True, help="ellipsoidal height, m")
    b.add_argument("--step-arcmin", type=float, default=1.0, help="grid step (default 1)")
    b.add_argument("--out", required=True, help="output netCDF file")
    b.add_argument("--degree", type=int, default=None, help="truncation degree (default 2190)")
    b.add_argument("--coefficients", default=None, help="egm2008.egm.cof (default: PyPI pkg)")
    b.add_argument("--height-range", type=float, default=300.0,
                   help="half-width of the served height band, m (default 300)")  # fmt: skip
    b.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out file (without it, it is refused, exit 2)",
    )
    b.set_defaults(func=_build)

    t = _numbers_as_values(
        sub.add_parser("terrain", help="build the SRTM land layer (topographic forward model)")
    )
    t.add_argument("--srtm-dir", required=True, help="directory with SRTM3 .hgt tiles")
    t.add_argument("--out", default=None, help="output file (default: <map dir>/srtm_provence.nc)")
    t.add_argument("--height", type=float, default=3000.0, help="flight height, m")
    t.add_argument("--step-arcsec", type=float, default=15.0, help="layer grid step (default 15)")
    t.add_argument("--density", type=float, default=2670.0, help="kg/m^3 (default 2670)")
    t.add_argument("--name", default="srtm_provence", help="layer name")
    t.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing output file (without it, it is refused, exit 2)",
    )
    t.set_defaults(func=_terrain)

    f = sub.add_parser("figure", help="the paper's Figure 2 for a scenario")
    f.add_argument("scenario", metavar="SCENARIO")
    f.add_argument("--out", required=True, help="output directory")
    f.set_defaults(func=_figure)
    return p


def _run(fn, args) -> int:
    try:
        return fn(args)
    except MapError as exc:
        print(f"gravfg map {args.map_command}: error: {exc}", file=sys.stderr)
        return 2


def _sample(args) -> int:
    def go(a):
        from gravfg.maps.build import sample

        db = None
        if a.scenario:
            from gravfg import config
            from gravfg.maps.database import GravityDatabase

            sc = config.load(a.scenario)
            db = GravityDatabase.from_config(sc.map, base_dir=Path(sc.source).parent)
        print(json.dumps(sample(a.lat_deg, a.lon_deg, a.height_m, db)))
        return 0

    return _run(go, args)


def _build(args) -> int:
    def go(a):
        from gravfg.maps.build import build_grid

        _refuse_existing(Path(a.out), a.overwrite)
        out = build_grid(tuple(a.region), a.height, a.step_arcmin, a.out, a.degree,
                         a.coefficients, a.height_range)  # fmt: skip
        print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
        return 0

    return _run(go, args)


def _terrain(args) -> int:
    def go(a):
        try:  # before any tile is read: the forward model needs it
            import harmonica  # noqa: F401
        except ImportError:
            raise MapError(
                "the terrain layer's forward model needs harmonica, which is not installed: "
                'pip install "gravfg[terrain]" (or, in a source checkout, '
                'pip install -e ".[terrain]")'
            ) from None
        from gravfg.maps.database import map_dir
        from gravfg.maps.terrain import build_terrain_layer

        out = Path(a.out) if a.out else map_dir() / f"{a.name}.nc"
        _refuse_existing(out, a.overwrite)
        build_terrain_layer(a.srtm_dir, out, height=a.height, step_arcsec=a.step_arcsec,
                            density=a.density, name=a.name, log=print)  # fmt: skip
        print(f"wrote {out}")
        return 0

    return _run(go, args)


def _figure(args) -> int:
    def go(a):
        from gravfg import config
        from gravfg.maps.database import GravityDatabase
        from gravfg.report.maps import figure2

        sc = config.load(a.scenario)
        db = GravityDatabase.from_config(sc.map, base_dir=Path(sc.source).parent)
        for p in figure2(sc, db, Path(a.out)):
            print(f"wrote {p}")
        return 0

    return _run(go, args)
