"""The field the gradiometer measures, when it is not the navigation map (``[map_error]``).

A simulation that draws its measurements from the very map its filter uses flatters every
result. :func:`truth_field` wraps the navigation database into the *truth* field the simulator
samples:

- ``random_field``: navigation map + a stationary Gaussian random field of model error with
  RMS ``amplitude_E`` and Gaussian autocorrelation ``exp(-r^2 / (2 L^2))``, ``L =
  correlation_km`` (power spectrum ``∝ exp(-k^2 L^2 / 2)``), drawn once per scenario seed on a
  regular local grid over the route (spacing L/4) by FFT filtering of white noise, bicubic
  interpolation. EGM2008's commission error in the vertical gradient at a few kilometres'
  height is of the order of 1 E over 10-20 km wavelengths, which the defaults reproduce
  (``egm2008_error`` derives the error from published models instead).
- ``truth_database``: another grid (e.g. full-degree EGM2008 while the estimators use a grid
  truncated at degree 1000: ``gravfg map build --degree 1000``).
- ``egm2008_error``: navigation map + EGM2008's own published error, its statistics fixed by
  the model below rather than by ``amplitude_E`` / ``correlation_km``; drawn per flight, from
  ``(scenario.seed, flight_index)``.
- in every case a constant gradiometer bias and scale error:
  ``measured = (1 + scale) dgz_dz + bias``.

Only the simulator sees this field; the estimators keep the navigation map.

The ``egm2008_error`` model (full derivation and numbers: ``docs/map_error_model.md``)
------------------------------------------------------------------------------------
The world differs from the degree-2190 EGM2008 map by two errors, both given as gravity-anomaly
degree variances ``c_n`` on the mean sphere ``R = 6371 km`` (spherical approximation):

- *omission*, degrees ``n > 2190``: the Tscherning & Rapp (1974) model 4,
  ``c_n = A (n - 1) / ((n - 2)(n + B)) s^(n + 2)``, ``A = 425.28 mGal^2``, ``B = 24``,
  ``s = R_B^2 / R^2 = 0.999617`` (Bjerhammar sphere 1.22 km below ``R``), with ``c_2 =
  7.5 mGal^2``; its point-anomaly variance ``sum c_n = 1795 mGal^2`` is the published value
  the model was fitted to (Tscherning & Rapp 1974, OSU Report 208), and the test suite checks
  it. Summed to ``n = 50,000``; at 3000 m the degrees above 30,000 hold 1e-15 of the variance.
- *commission*, degrees ``181 <= n <= 2190`` (the band the 5' terrestrial, altimetric and
  airborne anomalies determine; ITG-GRACE03S below): the error of the coefficients, modelled as
  the propagated error of uncorrelated 5' anomaly data, i.e. white on the sphere in that band
  (``c_n ∝ 2n + 1``), scaled to a point-anomaly commission RMS ``sigma_c``. Pavlis et al.
  (2012, JGR 117 B04406) propagated EGM2008's error into 5' grids of point-anomaly standard
  deviations (NGA, ``Dg_sig.s2-2159``); over Europe, with dense terrestrial data, they are a few
  mGal. The default ``sigma_c = 3 mGal`` stands for that level (an assumed round value, not
  read off the grid: read ``Dg_sig`` along a route to refine it, ``commission_rms_mGal``).

Each degree is turned into the vertical gradient at ``r = R + h``: ``Delta g_n = (n - 1) / R
T_n`` (the spherical fundamental equation of geodesy) and ``T_zz,n = (n + 1)(n + 2) / r^2
(R / r)^(n + 1) T_n`` (``T_n`` harmonic outside ``R``), so the gradient degree variance is
``[(n + 1)(n + 2) R / ((n - 1) r^2)]^2 (R / r)^(2n + 2) c_n``. At 3000 m the global model
gives an RMS of 11.74 E (omission 11.26 E, commission 3.32 E) and a half-value distance
(Moritz's correlation length, ``C(d) = C(0) / 2``) of 3.19 km (1/e at 3.73 km);
:func:`gradient_error_statistics`.

*Regional scaling of the omission* (``truth_field``'s default). Tscherning-Rapp is a global
average (mountains and trenches in its 1795 mGal^2); over lowland England and France it
predicts 21.4 E RMS of ``T_zz`` signal in degrees <= 2190 at 3000 m, where the embedded map
holds 6.4 E. The omission degree variances are therefore multiplied by
:func:`regional_omission_scale`: the ratio of the map's regional ``T_zz`` power to the model's
in degrees ``REGIONAL_BAND = (1000, 2150)`` at the route's height, the map's from a 2-D FFT of
its ``disturbance`` on a 1 km local grid over the route's bounding box plus 20 km (mean and
plane removed, separable Hann window, periodogram divided by the window's mean square, binned
at ``k = (n + 1/2) / R``). The band stops at 2150 because the window smears the map's sharp
cut at 2190 over its top few tens of degrees (the ratio in 2175-2199 is 0.6 of that below);
the 1' grid's Catmull-Rom interpolation does not bias it (0.5 and 1 km sampling agree to 1 %,
and the map/model ratio is flat from 1900 to 2150). Over Liverpool-Toulouse the scale is
0.0501, and at 3000 m the error has an RMS of 4.17 E (omission 2.52 E, commission 3.32 E
unchanged: its 3 mGal is a separate assumption) and a half-value distance of 4.44 km. This
keeps TR's *shape* above 2190 and assumes the region's spectrum follows it there; the map's
own ratio falls from 0.1 at degrees 500-900 to 0.04 at 1900-2150 (the region's spectrum is
steeper than TR's), so the scaled omission may still be on the high side.
``omission_scale=1.0`` on every spectral function keeps the global model.

The field is realised on the local plane of the route (sinusoidal projection, as
``random_field``) by FFT filtering of white noise with the isotropic power spectrum ``P(k) =
2 pi R^2 C_n / (n + 1/2)``, ``k = (n + 1/2) / R`` (the flat-earth limit of the Legendre series,
``P_n(cos psi) ~ J_0((n + 1/2) psi)``; the two covariances differ by less than 1e-7 of
``C(0)`` out to 50 km), on a grid fine enough that less than 1e-4 of the variance lies at
wavelengths shorter than 6 cells (650 m at 3000 m height, 700 m scaled to the route), and
interpolated bicubically. The
field is drawn at the route's mean height and added at every height (a level flight).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import RectBivariateSpline

from gravfg import earth
from gravfg.config import MapError as MapErrorConfig
from gravfg.config import Scenario
from gravfg.maps.egm2008 import EGM2008_MAX_DEGREE  # the omission error starts above it
from gravfg.units import EOTVOS, MGAL


@dataclass
class TruthField:
    """Navigation map plus model error, bias and scale; ``evaluate`` like a database."""

    base: object
    error: RectBivariateSpline | CatmullRomGrid | None = None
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


# --- kind = "egm2008_error": EGM2008's published error, continued to flight height ----------

#: Radius of the mean sphere of the spherical approximation, m (Tscherning & Rapp 1974).
R_SPHERE = 6_371_000.0
#: Tscherning & Rapp (1974) model 4: ``A`` in mGal^2, ``B``, ``s = (R_B / R)^2``, and the
#: degree-2 anomaly variance they adopt, mGal^2.
TR_A_MGAL2 = 425.28
TR_B = 24.0
TR_S = 0.999617
TR_C2_MGAL2 = 7.5
#: Point-anomaly variance the model implies (and was fitted to), mGal^2 (ibid.).
TR_POINT_VARIANCE_MGAL2 = 1795.0
#: Lowest degree of the commission band: EGM2008 takes degrees <= 180 mostly from
#: ITG-GRACE03S, whose error there is negligible at the scale of this model.
COMMISSION_MIN_DEGREE = 181
#: Default point-anomaly commission RMS over Europe, mGal (see the module docstring): the
#: scenario schema's default of ``[map_error] commission_rms_mGal``, defined there once.
COMMISSION_RMS_MGAL = MapErrorConfig().commission_rms_mGal
#: Degree to which the omission is summed (at 3000 m the degrees above 30,000 hold 1e-15 of
#: the gradient variance).
OMISSION_MAX_DEGREE = 50_000
#: SeedSequence spawn key of the ``random_field`` kind's one draw per scenario seed.
RANDOM_FIELD_SPAWN_KEY = 2**31
#: SeedSequence spawn key of the per-flight egm2008_error field: ``(key, flight_index)``,
#: distinct from ``random_field``'s ``(2**31,)`` and from the flights' ``(flight_index, i)``.
EGM2008_ERROR_SPAWN_KEY = 2**31 + 1


@dataclass(frozen=True)
class ErrorDegreeVariances:
    """EGM2008's error as gravity-anomaly degree variances on the sphere ``R_SPHERE``.

    Attributes
    ----------
    n : ndarray of int, (m,)
        Degrees 2 .. n_max.
    commission, omission : ndarray, (m,)
        Anomaly degree variances, (m s^-2)^2 (zero outside their bands).
    """

    n: np.ndarray
    commission: np.ndarray
    omission: np.ndarray

    @property
    def total(self) -> np.ndarray:
        """Commission plus omission, (m s^-2)^2."""
        return self.commission + self.omission


def tscherning_rapp_anomaly_variances(n: np.ndarray) -> np.ndarray:
    """Tscherning & Rapp (1974) model-4 gravity-anomaly degree variances, (m s^-2)^2.

    ``c_n = A (n - 1) / ((n - 2)(n + B)) s^(n + 2)`` for ``n >= 3`` (``A = 425.28 mGal^2``,
    ``B = 24``, ``s = 0.999617``), ``c_2 = 7.5 mGal^2``; ``n`` may be fractional (the flat-earth
    spectrum evaluates it between degrees).

    Parameters
    ----------
    n : array_like
        Degrees (>= 2).
    """
    n = np.asarray(n, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = TR_A_MGAL2 * (n - 1.0) / ((n - 2.0) * (n + TR_B)) * TR_S ** (n + 2.0)
    return np.where(n < 2.5, TR_C2_MGAL2, c) * MGAL**2


def _commission_shape(n: np.ndarray) -> np.ndarray:
    """White on the sphere (``2n + 1``) in the commission band, per unit degree."""
    n = np.asarray(n, float)
    band = (n >= COMMISSION_MIN_DEGREE - 0.5) & (n < EGM2008_MAX_DEGREE + 0.5)
    return np.where(band, 2.0 * n + 1.0, 0.0)


def _commission_norm() -> float:
    """Sum of the commission shape over its integer degrees."""
    n = np.arange(COMMISSION_MIN_DEGREE, EGM2008_MAX_DEGREE + 1, dtype=float)
    return float(np.sum(2.0 * n + 1.0))


def _anomaly_error(
    n: np.ndarray, commission_rms_mGal: float, omission_scale: float = 1.0
) -> np.ndarray:
    """Commission + omission anomaly variance per degree, (m s^-2)^2 (fractional ``n``)."""
    n = np.asarray(n, float)
    comm = (commission_rms_mGal * MGAL) ** 2 * _commission_shape(n) / _commission_norm()
    om = np.where(n >= EGM2008_MAX_DEGREE + 0.5, tscherning_rapp_anomaly_variances(n), 0.0)
    return comm + omission_scale * om


def egm2008_error_degree_variances(
    n_max: int = OMISSION_MAX_DEGREE,
    *,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    omission_scale: float = 1.0,
) -> ErrorDegreeVariances:
    """EGM2008's commission and omission errors as anomaly degree variances.

    Parameters
    ----------
    n_max : int
        Last degree of the omission sum.
    commission_rms_mGal : float
        Point-anomaly RMS of the commission error (degrees 181-2190), mGal.
    omission_scale : float
        Factor on the Tscherning-Rapp omission variances: 1 is the global model,
        :func:`regional_omission_scale` the route's (what ``truth_field`` uses).

    Returns
    -------
    ErrorDegreeVariances
        Degrees 2 .. n_max; ``commission.sum()`` is ``commission_rms_mGal^2`` (in SI).
    """
    n = np.arange(2, n_max + 1)
    nf = n.astype(float)
    comm = (commission_rms_mGal * MGAL) ** 2 * _commission_shape(nf) / _commission_norm()
    om = np.where(n > EGM2008_MAX_DEGREE, tscherning_rapp_anomaly_variances(nf), 0.0)
    return ErrorDegreeVariances(n, comm, omission_scale * om)


def gradient_degree_factor(n: np.ndarray, height_m: float) -> np.ndarray:
    """``T_zz,n(R + h) / Delta g_n(R)``: anomaly of degree ``n`` to vertical gradient, m^-1.

    ``Delta g_n = (n - 1) / R T_n`` and ``T_zz,n(r) = (n + 1)(n + 2) / r^2 (R / r)^(n + 1)
    T_n`` (``T_n`` the degree-n disturbing potential on the sphere ``R``), so the factor is
    ``(n + 1)(n + 2) R / ((n - 1) r^2) (R / r)^(n + 1)``.

    Parameters
    ----------
    n : array_like
        Degrees (> 1; may be fractional).
    height_m : float
        Height above the sphere ``R_SPHERE``, m.
    """
    n = np.asarray(n, float)
    r = R_SPHERE + height_m
    return (n + 1.0) * (n + 2.0) * R_SPHERE / ((n - 1.0) * r * r) * (R_SPHERE / r) ** (n + 1.0)


def gradient_error_degree_variances(
    height_m: float,
    n_max: int = OMISSION_MAX_DEGREE,
    *,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    omission_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Degree variances of EGM2008's error in the vertical gradient ``T_zz`` at ``height_m``.

    Parameters
    ----------
    height_m : float
        Height above the sphere ``R_SPHERE``, m.
    n_max : int
        Last degree of the omission sum.
    commission_rms_mGal : float
        Point-anomaly commission RMS, mGal.
    omission_scale : float
        Factor on the omission variances (1: the global model).

    Returns
    -------
    n : ndarray of int
        Degrees 2 .. n_max.
    variance : ndarray
        ``gradient_degree_factor(n, h)^2 c_n``, s^-4.
    """
    dv = egm2008_error_degree_variances(
        n_max, commission_rms_mGal=commission_rms_mGal, omission_scale=omission_scale
    )
    return dv.n, gradient_degree_factor(dv.n, height_m) ** 2 * dv.total


def gradient_error_covariance(
    distance_m: np.ndarray,
    height_m: float,
    *,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    spherical: bool = False,
    omission_scale: float = 1.0,
) -> np.ndarray:
    """Covariance of the ``T_zz`` error between two points at ``height_m``, s^-4.

    ``C(d) = sum_n C_n P_n(cos(d / R))``; by default its flat-earth form ``sum_n C_n
    J_0((n + 1/2) d / R)`` (Hilb's asymptotic formula; what the realised field follows).

    Parameters
    ----------
    distance_m : array_like
        Horizontal distances on the sphere ``R_SPHERE``, m.
    height_m : float
    commission_rms_mGal : float
    spherical : bool
        Use the Legendre series itself (slower; the reference of the flat-earth form).
    omission_scale : float
        Factor on the omission variances (1: the global model).
    """
    from scipy.special import j0

    n, var = gradient_error_degree_variances(
        height_m, commission_rms_mGal=commission_rms_mGal, omission_scale=omission_scale
    )
    keep = var > var.max() * 1e-16
    n, var = n[keep], var[keep]
    d = np.atleast_1d(np.asarray(distance_m, float))
    if spherical:  # Legendre recurrence, all distances at once
        t = np.cos(d / R_SPHERE)
        p_prev, p = np.ones_like(t), t.copy()
        out = np.zeros_like(t)
        first = int(n[0])
        weights = dict(zip(n.tolist(), var.tolist(), strict=True))
        for m in range(1, int(n[-1]) + 1):
            if m >= first and m in weights:
                out += weights[m] * p
            p_prev, p = p, ((2 * m + 1) * t * p - m * p_prev) / (m + 1)
    else:
        out = np.array([np.sum(var * j0((n + 0.5) * x / R_SPHERE)) for x in d])
    return out.reshape(np.shape(distance_m))


def gradient_error_statistics(
    height_m: float,
    *,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    omission_scale: float = 1.0,
) -> tuple[float, float]:
    """RMS and correlation length of EGM2008's ``T_zz`` error at ``height_m``.

    Parameters
    ----------
    height_m : float
        Flight height above the sphere ``R_SPHERE``, m.
    commission_rms_mGal : float
        Point-anomaly commission RMS, mGal.
    omission_scale : float
        Factor on the omission variances (1: the global model; :func:`regional_omission_scale`
        for a route's).

    Returns
    -------
    rms_E : float
        ``sqrt(sum_n C_n)``, E.
    correlation_km : float
        Half-value distance (Moritz's correlation length): ``C(d) = C(0) / 2``, km.
    """
    from scipy.optimize import brentq

    kw = {"commission_rms_mGal": commission_rms_mGal, "omission_scale": omission_scale}
    c0 = float(gradient_error_covariance(0.0, height_m, **kw))

    def half(d: float) -> float:
        return float(gradient_error_covariance(d, height_m, **kw)) - 0.5 * c0

    d = 100.0
    while half(d) > 0:
        d *= 2.0
    return math.sqrt(c0) / EOTVOS, brentq(half, d / 2 if d > 100 else 0.0, d, xtol=1.0) / 1e3


def _power_spectrum(
    k: np.ndarray, height_m: float, commission_rms_mGal: float, omission_scale: float = 1.0
) -> np.ndarray:
    """Isotropic 2-D power spectrum of the ``T_zz`` error, s^-4 m^2 (flat-earth limit).

    ``P(k) = 2 pi R^2 C_n / (n + 1/2)`` at ``n = k R - 1/2``: its integral ``int P k dk / 2 pi``
    over the band of degree n is ``C_n``.
    """
    n = k * R_SPHERE - 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        c = gradient_degree_factor(n, height_m) ** 2 * _anomaly_error(
            n, commission_rms_mGal, omission_scale
        )
        p = 2.0 * math.pi * R_SPHERE**2 * c / (n + 0.5)
    return np.where(n > 2.0, np.nan_to_num(p, nan=0.0, posinf=0.0), 0.0)


def egm2008_error_spacing(
    height_m: float,
    *,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    omission_scale: float = 1.0,
) -> float:
    """Grid spacing resolving EGM2008's ``T_zz`` error at ``height_m``, m.

    The largest multiple of 50 m (100 m to 5 km) for which less than 1e-4 of the variance lies
    at wavelengths shorter than 6 cells (bicubic interpolation of a wave of 6 cells errs by
    about 1 % in amplitude): 650 m at 3000 m for the global model.

    Parameters
    ----------
    height_m : float
    commission_rms_mGal : float
    omission_scale : float
        Factor on the omission variances (1: the global model).
    """
    n, var = gradient_error_degree_variances(
        height_m, commission_rms_mGal=commission_rms_mGal, omission_scale=omission_scale
    )
    tail = np.cumsum(var[::-1])[::-1] / var.sum()  # variance at degrees >= n
    n_cut = int(n[np.argmax(tail < 1e-4)])  # wavelength 2 pi R / n_cut = 6 cells
    dx = 2.0 * math.pi * R_SPHERE / n_cut / 6.0
    return float(min(5000.0, max(100.0, 50.0 * math.floor(dx / 50.0))))


def egm2008_error_field(
    n_km: float,
    e_km: float,
    height_m: float,
    rng: np.random.Generator,
    *,
    spacing_m: float | None = None,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
    omission_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A realisation of EGM2008's ``T_zz`` error at ``height_m`` on a local grid.

    White noise filtered in the Fourier domain by ``sqrt(P(k) / (dx dy))`` (unit-variance cells
    of area ``dx dy``), so the field's variance is the spectrum's, not renormalised.

    Parameters
    ----------
    n_km, e_km : float
        Extent north and east, km (the grid covers ``[0, extent]``).
    height_m : float
        Flight height, m.
    rng : numpy.random.Generator
    spacing_m : float, optional
        Grid spacing, m; default :func:`egm2008_error_spacing`.
    commission_rms_mGal : float
    omission_scale : float
        Factor on the omission variances (1: the global model).

    Returns
    -------
    north_m, east_m : ndarray
        Grid axes, m.
    field : ndarray, shape (len(north_m), len(east_m))
        ``T_zz`` error, s^-2.
    """
    kw = {"commission_rms_mGal": commission_rms_mGal, "omission_scale": omission_scale}
    dx = spacing_m or egm2008_error_spacing(height_m, **kw)

    def spectrum(k: np.ndarray) -> np.ndarray:
        return _power_spectrum(k, height_m, commission_rms_mGal, omission_scale)

    return realise_isotropic(n_km, e_km, dx, spectrum, rng)


def realise_isotropic(
    n_km: float, e_km: float, spacing_m: float, spectrum, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian field with isotropic power spectrum ``spectrum(k)`` on a periodic grid.

    White noise filtered in the Fourier domain by ``sqrt(P(k) / (dx dy))``; the grid has at
    least ``extent / spacing + 1`` nodes each way (an FFT-friendly size).

    Parameters
    ----------
    n_km, e_km : float
        Extent north and east, km.
    spacing_m : float
        Grid spacing, m.
    spectrum : callable
        ``P(k)``, k in rad/m, (field unit)^2 m^2 (``int P k dk / 2 pi`` = variance).
    rng : numpy.random.Generator

    Returns
    -------
    north_m, east_m : ndarray
        Grid axes, m.
    field : ndarray, shape (len(north_m), len(east_m))
    """
    from scipy import fft

    dx = float(spacing_m)
    ny = fft.next_fast_len(int(math.ceil(n_km * 1e3 / dx)) + 1, real=True)
    nx = fft.next_fast_len(int(math.ceil(e_km * 1e3 / dx)) + 1, real=True)
    if ny * nx > 40_000_000:
        raise ValueError(
            f"egm2008_error_field: a {ny} x {nx} grid at {dx:g} m spacing (extent {n_km:g} x"
            f" {e_km:g} km) is too large; expected under 4e7 cells"
        )
    white = rng.standard_normal((ny, nx))
    ky = 2.0 * math.pi * np.fft.fftfreq(ny, d=dx)
    kx = 2.0 * math.pi * np.fft.rfftfreq(nx, d=dx)
    k = np.hypot(ky[:, None], kx[None, :])
    gain = np.sqrt(spectrum(k) / (dx * dx))
    f = fft.irfft2(fft.rfft2(white) * gain, s=(ny, nx))
    north = np.arange(ny) * dx
    east = np.arange(nx) * dx
    return north, east, f


#: Degree band in which :func:`regional_omission_scale` compares the navigation map's regional
#: ``T_zz`` power with the Tscherning-Rapp model's (docs/map_error_model.md: below ~2150 the
#: embedded grid's spectrum is unbiased by its sharp degree-2190 cut smeared by the window).
REGIONAL_BAND = (1000, 2150)
#: Grid spacing, m, and margin around the route, km, of the regional spectrum's sample grid.
_REGIONAL_SPACING_M = 1000.0
_REGIONAL_MARGIN_KM = 20.0
#: Least extent of that grid each way, km: a box of L km resolves degrees in steps of 2 pi R /
#: L (200 km: 200 degrees), so a short route is analysed over a larger box around it.
_REGIONAL_MIN_EXTENT_KM = 200.0


def _regional_grid(lat_rad, lon_rad, margin_km: float, spacing_m: float):
    """A local metric grid over the bounding box of the points, plus margin.

    Sinusoidal projection about the box's south-west corner (as :class:`TruthField`), north
    scaled by the meridian radius at the box's mean latitude; each side at least
    ``_REGIONAL_MIN_EXTENT_KM`` (the margin grows for short routes).

    Returns
    -------
    lat, lon : ndarray, (ny, nx)
        Geodetic coordinates of the grid's nodes, rad.
    """
    lat = np.asarray(lat_rad, float).ravel()
    lon = np.asarray(lon_rad, float).ravel()
    lat0, lon0 = float(lat.min()), float(lon.min())
    r_n, r_e = earth.radii(lat)
    north = (lat - lat0) * r_n
    east = (lon - lon0) * r_e * np.cos(lat)
    least = _REGIONAL_MIN_EXTENT_KM * 1e3
    ext_n, ext_e = float(np.ptp(north)), float(np.ptp(east))
    m_n = max(margin_km * 1e3, 0.5 * (least - ext_n))
    m_e = max(margin_km * 1e3, 0.5 * (least - ext_e))
    ny = int(math.ceil((ext_n + 2 * m_n) / spacing_m)) + 1
    nx = int(math.ceil((ext_e + 2 * m_e) / spacing_m)) + 1
    gn = north.min() - m_n + spacing_m * np.arange(ny)
    ge = east.min() - m_e + spacing_m * np.arange(nx)
    rn_mid = float(earth.radii(0.5 * (lat.min() + lat.max()))[0])
    glat = lat0 + gn / rn_mid
    _, re_row = earth.radii(glat)
    glon = lon0 + ge[None, :] / (re_row * np.cos(glat))[:, None]
    return np.broadcast_to(glat[:, None], glon.shape), glon


def regional_spectrum(
    database,
    lat_rad,
    lon_rad,
    height_m: float,
    *,
    spacing_m: float = _REGIONAL_SPACING_M,
    margin_km: float = _REGIONAL_MARGIN_KM,
) -> tuple[np.ndarray, np.ndarray]:
    """The regional ``T_zz`` degree variances of a map, from a windowed 2-D FFT.

    The map's ``disturbance`` is sampled on a local metric grid (spacing ``spacing_m``) over
    the bounding box of the points plus ``margin_km``; its mean and best-fitting plane are
    removed, a separable Hann window applied, and the periodogram divided by the window's
    mean square (so that it sums to the variance) is binned by degree, ``n = round(k R -
    1/2)``, the flat-earth ring of degree ``n`` being ``k = (n + 1/2) / R``. Nodes the map does
    not serve (a box reaching past its coverage) are left out: zero weight in the window and
    in its mean square.

    Parameters
    ----------
    database : object
        Anything with ``evaluate(lat, lon, h, gradient=False, strict=False).disturbance``
        (s^-2), e.g. :class:`gravfg.maps.GravityDatabase`.
    lat_rad, lon_rad : array_like
        Points of the route, rad (their bounding box is analysed).
    height_m : float
        Height of the samples, m.
    spacing_m, margin_km : float
        Grid spacing, m, and margin around the box, km.

    Returns
    -------
    n : ndarray of int
        Degrees 0 .. n_max (the grid's Nyquist degree).
    variance : ndarray
        The field's variance in each degree's ring, s^-4 (``sum`` = the detrended, window-
        corrected variance).
    """
    glat, glon = _regional_grid(lat_rad, lon_rad, margin_km, spacing_m)
    ny, nx = glat.shape
    hh = np.full(glat.shape, float(height_m))
    v = database.evaluate(glat, glon, hh, gradient=False, strict=False)
    f = np.asarray(v.disturbance, float).reshape(ny, nx)
    ok = np.isfinite(f)
    if ok.sum() < 0.5 * f.size:
        raise ValueError("regional_spectrum: the map serves under half of the route's box")
    y, x = np.mgrid[0:ny, 0:nx].astype(float)
    a = np.column_stack([np.ones(f.size), y.ravel(), x.ravel()])
    coef, *_ = np.linalg.lstsq(a[ok.ravel()], f[ok], rcond=None)
    f = np.where(ok, f - (a @ coef).reshape(ny, nx), 0.0)
    w = np.outer(np.hanning(ny), np.hanning(nx)) * ok
    spec = np.abs(np.fft.fft2(f * w)) ** 2 / (f.size**2 * float(np.mean(w**2)))
    ky = 2.0 * math.pi * np.fft.fftfreq(ny, d=spacing_m)
    kx = 2.0 * math.pi * np.fft.fftfreq(nx, d=spacing_m)
    deg = np.rint(np.hypot(ky[:, None], kx[None, :]) * R_SPHERE - 0.5).astype(int)
    deg = np.maximum(deg, 0).ravel()
    var = np.bincount(deg, weights=spec.ravel())
    return np.arange(var.size), var


def tscherning_rapp_gradient_variances(n: np.ndarray, height_m: float) -> np.ndarray:
    """The Tscherning & Rapp (1974) model-4 *signal* in ``T_zz`` at ``height_m``, s^-4.

    ``gradient_degree_factor(n, h)^2 c_n`` (global average, unscaled).

    Parameters
    ----------
    n : array_like
        Degrees (>= 2).
    height_m : float
    """
    return gradient_degree_factor(n, height_m) ** 2 * tscherning_rapp_anomaly_variances(n)


def regional_omission_scale(
    database,
    lat_rad,
    lon_rad,
    height_m: float,
    n_band: tuple[int, int] = REGIONAL_BAND,
    *,
    spacing_m: float = _REGIONAL_SPACING_M,
    margin_km: float = _REGIONAL_MARGIN_KM,
) -> float:
    """Ratio of a map's regional ``T_zz`` power to Tscherning-Rapp's, in a degree band.

    ``sum_{n in band} C_n(map) / sum_{n in band} F_n(h)^2 c_n(TR)``, the map's degree
    variances from :func:`regional_spectrum` over the route's bounding box: the factor that
    scales the global model to the region's power just below the map's top degree, keeping the
    model's shape above it.

    Parameters
    ----------
    database : object
        The navigation map (``evaluate(lat, lon, h, gradient=False).disturbance``, s^-2).
    lat_rad, lon_rad : array_like
        The route's points, rad.
    height_m : float
        Height at which both are compared, m (the route's mean height).
    n_band : (int, int)
        First and last degree of the band (inclusive): ``REGIONAL_BAND``, (1000, 2150).
    spacing_m, margin_km : float
        As :func:`regional_spectrum`.

    Returns
    -------
    float
        The scale of the omission degree variances (1: the global model).
    """
    n, var = regional_spectrum(
        database, lat_rad, lon_rad, height_m, spacing_m=spacing_m, margin_km=margin_km
    )
    lo, hi = int(n_band[0]), int(n_band[1])
    if hi >= n.size:
        raise ValueError(f"regional_omission_scale: band top {hi} above the grid's degree {n[-1]}")
    model = tscherning_rapp_gradient_variances(np.arange(lo, hi + 1), height_m).sum()
    return float(var[lo : hi + 1].sum() / model)


#: Margin of the egm2008_error grid around the route, km (the field's correlation length at
#: 3000 m is 3 km; the FFT's periodic wrap joins points 2 margins apart).
_EGM2008_MARGIN_KM = 50.0


class CatmullRomGrid:
    """Bicubic (Catmull-Rom) interpolation of a regular grid, with a spline's ``ev``.

    Local and interpolating: no fit over the whole grid, so a per-flight field of 1.4 M nodes
    costs nothing to set up (a ``RectBivariateSpline`` fit took 0.09 s a flight, 60 % of the
    map error's cost). Against the spline it differs by 0.0025 E RMS and 0.01 E at most on a
    4.2 E field at 700 m spacing, and it returns the nodes exactly
    (tests/test_realistic_world.py); points outside the grid are NaN.
    """

    def __init__(self, north_m: np.ndarray, east_m: np.ndarray, values: np.ndarray):
        self.n0, self.dn = float(north_m[0]), float(north_m[1] - north_m[0])
        self.e0, self.de = float(east_m[0]), float(east_m[1] - east_m[0])
        self.values = np.ascontiguousarray(values, float)

    def ev(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """Values at ``(north, east)`` (m), shape of the inputs."""
        fy = (np.asarray(north, float) - self.n0) / self.dn
        fx = (np.asarray(east, float) - self.e0) / self.de
        ny, nx = self.values.shape
        ok = (fy >= 1.0) & (fy <= ny - 2) & (fx >= 1.0) & (fx <= nx - 2)
        iy = np.clip(np.floor(fy).astype(np.int64), 1, ny - 3)
        ix = np.clip(np.floor(fx).astype(np.int64), 1, nx - 3)
        wy = _catmull_rom_weights(fy - iy)
        wx = _catmull_rom_weights(fx - ix)
        out = np.zeros(np.shape(fy))
        for a in range(4):
            for b in range(4):
                out += wy[a] * wx[b] * self.values[iy - 1 + a, ix - 1 + b]
        return np.where(ok, out, np.nan)


def _catmull_rom_weights(t: np.ndarray) -> tuple[np.ndarray, ...]:
    t2 = t * t
    t3 = t2 * t
    return (
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    )


#: The last few flights' fields, by (seed, flight, extent, height): a flight asks twice
#: (its shots, then the reference of its gradient errors).
_EGM2008_CACHE: dict[tuple, CatmullRomGrid] = {}
_EGM2008_CACHE_SIZE = 4


def _egm2008_error_spline(
    seed: int,
    flight_index: int,
    n_km: float,
    e_km: float,
    height_m: float,
    omission_scale: float = 1.0,
    commission_rms_mGal: float = COMMISSION_RMS_MGAL,
) -> CatmullRomGrid:
    """The bicubic ``egm2008_error`` field of flight ``(seed, flight_index)``, cached.

    The grid starts ``_EGM2008_MARGIN_KM`` south and west of the route's origin.
    """
    key = (
        int(seed), int(flight_index), round(n_km, 3), round(e_km, 3), round(height_m, 3),
        float(omission_scale), float(commission_rms_mGal),
    )  # fmt: skip
    hit = _EGM2008_CACHE.get(key)
    if hit is not None:
        return hit
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(EGM2008_ERROR_SPAWN_KEY, flight_index))
    m = _EGM2008_MARGIN_KM
    north, east, f = egm2008_error_field(
        n_km + 2 * m, e_km + 2 * m, height_m, np.random.default_rng(ss),
        omission_scale=omission_scale, commission_rms_mGal=commission_rms_mGal,
    )  # fmt: skip
    spline = CatmullRomGrid(north - m * 1e3, east - m * 1e3, f)
    if len(_EGM2008_CACHE) >= _EGM2008_CACHE_SIZE:
        _EGM2008_CACHE.pop(next(iter(_EGM2008_CACHE)))
    _EGM2008_CACHE[key] = spline
    return spline


#: The routes' regional omission scales: ``(id(database), route box, height) -> (database,
#: scale)`` (the database is held so that its id cannot be reused while cached).
_SCALE_CACHE: dict[tuple, tuple[object, float]] = {}
_SCALE_CACHE_SIZE = 4


def route_omission_scale(database, lla: np.ndarray) -> float:
    """:func:`regional_omission_scale` of ``database`` over a route, cached per (map, route).

    Parameters
    ----------
    database : object
        The navigation map.
    lla : ndarray, (m, 3)
        The route's latitude, longitude (rad) and height (m); the scale is taken at the mean
        height over the bounding box of the points.
    """
    lat, lon = lla[:, 0], lla[:, 1]
    h = float(np.mean(lla[:, 2]))
    box = tuple(round(float(x), 7) for x in (lat.min(), lat.max(), lon.min(), lon.max()))
    key = (id(database), box, round(h, 3))
    hit = _SCALE_CACHE.get(key)
    if hit is not None and hit[0] is database:
        return hit[1]
    scale = regional_omission_scale(database, lat, lon, h)
    if len(_SCALE_CACHE) >= _SCALE_CACHE_SIZE:
        _SCALE_CACHE.pop(next(iter(_SCALE_CACHE)))
    _SCALE_CACHE[key] = (database, scale)
    return scale


def world_map_config(scenario: Scenario):
    """The ``[map]`` of the world when ``[map_error] kind = "truth_database"``.

    The world's grid with the navigation map's layers and disturbance scale: the two differ
    only by what the grids hold.
    """
    return dataclasses.replace(scenario.map, database=scenario.map_error.truth_database)


_WORLD_DATABASES: dict[str, object] = {}


def world_database(scenario: Scenario, nav_db=None):
    """The grid the world's gravity comes from (cached per configuration).

    ``[map_error] kind = "truth_database"``: that grid, with the navigation map's layers and
    scale; otherwise the navigation map (``nav_db``, or the scenario's ``[map]`` when None).
    """
    from gravfg.maps import GravityDatabase

    if scenario.map_error.kind != "truth_database" and nav_db is not None:
        return nav_db
    other = scenario.map_error.kind == "truth_database"
    cfg = world_map_config(scenario) if other else scenario.map
    base = Path(scenario.source).parent
    key = repr((cfg, str(base)))
    if key not in _WORLD_DATABASES:
        if len(_WORLD_DATABASES) >= 4:
            _WORLD_DATABASES.clear()
        _WORLD_DATABASES[key] = GravityDatabase.from_config(cfg, base_dir=base)
    return _WORLD_DATABASES[key]


def truth_field(
    scenario: Scenario,
    nav_db,
    truth=None,
    *,
    instrument: bool = True,
    flight_index: int = 0,
    regional: bool = True,
):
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
    flight_index : int
        Monte Carlo index: selects the ``egm2008_error`` realisation (one per ``(seed,
        flight_index)``); the other kinds ignore it (``random_field`` is one draw per seed).
    regional : bool
        ``egm2008_error`` only: scale the omission to the navigation map's regional power over
        the route (:func:`route_omission_scale`, default); ``False`` keeps the global
        Tscherning-Rapp model.
    """
    me = scenario.map_error
    biased = instrument and (me.gradiometer_bias_E != 0 or me.gradiometer_scale_ppm != 0)
    if me.kind == "none" and not biased:
        return nav_db
    base = nav_db
    if me.kind == "truth_database":
        base = world_database(scenario, nav_db)  # loaded once per configuration, not per flight
    field = TruthField(
        base,
        bias=me.gradiometer_bias_E * EOTVOS if instrument else 0.0,
        scale=me.gradiometer_scale_ppm * 1e-6 if instrument else 0.0,
    )
    if not ((me.kind == "random_field" and me.amplitude_E > 0) or me.kind == "egm2008_error"):
        return field
    # a model-error field over the route, on its sinusoidal-projection plane
    if truth is None:
        from gravfg.sim.trajectory import generate

        truth = generate(scenario.route, scenario.ins)
    lat, lon = truth.lla[:, 0], truth.lla[:, 1]
    field.origin = (float(lat.min()), float(lon.min()))
    n, e = field._ne(lat, lon)
    if me.kind == "random_field":
        # the world's model error is one draw per scenario seed, shared by every flight
        ss = np.random.SeedSequence(entropy=scenario.seed, spawn_key=(RANDOM_FIELD_SPAWN_KEY,))
        north, east, f = random_field(
            float(n.max()) / 1e3 + 50, float(e.max()) / 1e3 + 50,
            me.amplitude_E * EOTVOS, me.correlation_km, np.random.default_rng(ss),
        )  # fmt: skip
        field.error = RectBivariateSpline(north - 25e3, east - 25e3, f, kx=3, ky=3)
    else:
        field.error = _egm2008_error_spline(
            scenario.seed,
            flight_index,
            float(n.max()) / 1e3,
            float(e.max()) / 1e3,
            float(np.mean(truth.lla[:, 2])),
            route_omission_scale(nav_db, truth.lla) if regional else 1.0,
            me.commission_rms_mGal,
        )
    return field
