"""The field the gradiometer measures, when it is not the navigation map (``[map_error]``).

A simulation that draws its measurements from the very map its filter uses flatters every
result. :func:`truth_field` wraps the navigation database into the *truth* field the simulator
samples:

- ``random_field``: navigation map + a stationary Gaussian random field of model error with
  RMS ``amplitude_E`` and Gaussian autocorrelation ``exp(-r^2 / (2 L^2))``, ``L =
  correlation_km`` (power spectrum ``∝ exp(-k^2 L^2 / 2)``), drawn once per scenario seed on a
  regular local grid over the route (spacing L/4) by FFT filtering of white noise, bicubic
  interpolation. EGM2008's commission error in the vertical gradient at a few kilometres'
  height is of the order of 1 E over 10-20 km wavelengths, which the defaults reproduce.
- ``truth_database``: another grid (e.g. full-degree EGM2008 while the estimators use a grid
  truncated at degree 1000: ``gravfg map build --degree 1000``).
- in every case a constant gradiometer bias and scale error:
  ``measured = (1 + scale) dgz_dz + bias``.

Only the simulator sees this field; the estimators keep the navigation map.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import RectBivariateSpline

from gravfg import earth
from gravfg.config import Scenario
from gravfg.units import EOTVOS


@dataclass
class TruthField:
    """Navigation map plus model error, bias and scale; ``evaluate`` like a database."""

    base: object
    error: RectBivariateSpline | None = None
    origin: tuple[float, float] = (0.0, 0.0)
    bias: float = 0.0
    scale: float = 0.0

    @property
    def layer_names(self) -> list[str]:
        """The base map's layer names (``evaluate``'s ``layer`` indexes them)."""
        return self.base.layer_names

    def _ne(self, lat, lon):
        """Sinusoidal-projection coordinates (north, east), m: locally metric everywhere."""
        lat0, lon0 = self.origin
        lat = np.asarray(lat, float)
        r_n, r_e = earth.radii(lat)
        return (lat - lat0) * r_n, (np.asarray(lon, float) - lon0) * r_e * np.cos(lat)

    def evaluate(self, lat, lon, h, gradient: bool = True, strict: bool = True):
        """As :meth:`GravityDatabase.evaluate`, of the truth field (gradients of the base map)."""
        v = self.base.evaluate(lat, lon, h, gradient=gradient, strict=strict)
        dgz = v.dgz_dz
        dist = v.disturbance
        if self.error is not None:
            n, e = self._ne(lat, lon)
            extra = self.error.ev(np.ravel(n), np.ravel(e)).reshape(np.shape(dgz))
            dgz = dgz + extra
            dist = dist + extra
        if self.bias or self.scale:
            dgz = (1.0 + self.scale) * dgz + self.bias
        return type(v)(dgz, dist, v.d_north, v.d_east, v.layer)


def random_field(
    n_km: float, e_km: float, amplitude: float, corr_km: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian random field with Gaussian autocorrelation on a local grid.

    Parameters
    ----------
    n_km, e_km : float
        Extent north and east (the grid covers [-pad, extent + pad]), km.
    amplitude : float
        RMS of the field (any unit).
    corr_km : float
        Correlation length L, km.
    rng : numpy.random.Generator

    Returns
    -------
    north_m, east_m : ndarray
        Grid axes, m.
    field : ndarray, shape (len(north_m), len(east_m))
    """
    step = corr_km / 4.0
    pad = 4 * corr_km
    ny = int(math.ceil((n_km + 2 * pad) / step)) + 1
    nx = int(math.ceil((e_km + 2 * pad) / step)) + 1
    white = rng.standard_normal((ny, nx))
    ky = 2 * math.pi * np.fft.fftfreq(ny, d=step)
    kx = 2 * math.pi * np.fft.fftfreq(nx, d=step)
    K2 = ky[:, None] ** 2 + kx[None, :] ** 2
    f = np.fft.ifft2(np.fft.fft2(white) * np.exp(-K2 * corr_km**2 / 4.0)).real
    f *= amplitude / f.std()
    north = (np.arange(ny) * step - pad) * 1e3
    east = (np.arange(nx) * step - pad) * 1e3
    return north, east, f


def world_map_config(scenario: Scenario):
    """The ``[map]`` of the world when ``[map_error] kind = "truth_database"``.

    The world's grid with the navigation map's layers and disturbance scale: the two differ
    only by what the grids hold.
    """
    return dataclasses.replace(scenario.map, database=scenario.map_error.truth_database)


def truth_field(scenario: Scenario, nav_db, truth=None, *, instrument: bool = True):
    """The field the gradiometer measures for ``scenario`` (``nav_db`` itself when exact).

    Parameters
    ----------
    scenario : Scenario
        Its ``[map_error]`` section says how the world differs from the map.
    nav_db : GravityDatabase
        The navigation map.
    truth : Truth, optional
        The route (the random field covers it); default: the scenario's.
    instrument : bool
        Include the gradiometer's own bias and scale factor (what the instrument measures).
        ``False`` gives the true gravity gradient of the world, the reference of every
        gradient error.
    """
    me = scenario.map_error
    biased = instrument and (me.gradiometer_bias_E != 0 or me.gradiometer_scale_ppm != 0)
    if me.kind == "none" and not biased:
        return nav_db
    base = nav_db
    if me.kind == "truth_database":
        from gravfg.maps import GravityDatabase

        cfg = world_map_config(scenario)
        base = GravityDatabase.from_config(cfg, base_dir=Path(scenario.source).parent)
    field = TruthField(
        base,
        bias=me.gradiometer_bias_E * EOTVOS if instrument else 0.0,
        scale=me.gradiometer_scale_ppm * 1e-6 if instrument else 0.0,
    )
    if me.kind == "random_field" and me.amplitude_E > 0:
        if truth is None:
            from gravfg.sim.trajectory import generate

            truth = generate(scenario.route, scenario.ins)
        lat, lon = truth.lla[:, 0], truth.lla[:, 1]
        lo_lat, lo_lon = float(lat.min()), float(lon.min())
        field.origin = (lo_lat, lo_lon)
        n, e = field._ne(lat, lon)
        # the world's model error is one draw per scenario seed, shared by every flight
        ss = np.random.SeedSequence(entropy=scenario.seed, spawn_key=(2**31,))
        north, east, f = random_field(
            float(n.max()) / 1e3 + 50, float(e.max()) / 1e3 + 50,
            me.amplitude_E * EOTVOS, me.correlation_km, np.random.default_rng(ss),
        )  # fmt: skip
        field.error = RectBivariateSpline(north - 25e3, east - 25e3, f, kx=3, ky=3)
    return field
