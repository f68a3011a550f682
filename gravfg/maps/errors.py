"""Exceptions of the gravity database; every message names the file or argument and the problem."""

from __future__ import annotations


class MapError(ValueError):
    """A gravity-database problem: bad file, bad argument or a point no layer serves."""


class CoefficientFileError(MapError):
    """A spherical-harmonic coefficient file is missing, truncated or malformed."""


class GridFileError(MapError):
    """A grid (layer) file is malformed: coordinates, units, voids, dimensions."""


class OutsideCoverageError(MapError):
    """A point lies outside every layer (or outside the height range the layers serve)."""
