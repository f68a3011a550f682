"""Cold-atom gravity gradiometer measurement model: shot constants, point-to-ellipse distance.

Measurement model (paper section 2, equations (1)-(2), normalised by eta*N)
--------------------------------------------------------------------------
For shot ``n`` the two normalised signals are::

    S0 = (1 + eps0) * sin(u)                    + s0
    S1 = (1 + eps1) * sin(u - dphi + dphi_n)    + s1

``u = phi0 + phi_n`` is the phase of interferometer 0 including the unknown common Raman-laser
phase (the simulator records it as :attr:`gravfg.types.ShotTruth.laser_phase`), ``dphi = phi0 - phi1
= phase_scale * dgz_dz`` (:func:`phase_scale`, 0.1875 mrad per Eötvös), ``dphi_n ~ N(0,
sigma_phi^2)`` the phase noise of interferometer 1 (that of interferometer 0 is absorbed in
``phi_n``, as in the paper) and
``eps = dN / N`` the relative atom-number shot noise, ``dN ~ N(0, N)``, so ``eps ~ N(0, 1/N)``
(1e-3 for N = 1e6). The two clouds are different atoms, so ``eps0`` and ``eps1`` are drawn
independently by default (``common_atom_noise=True`` gives the paper's literal equations, one
``dN_n`` in both). The contrast ``eta`` multiplies the whole signal in the paper's equations and
drops out of the normalised signals; the biases ``s0, s1`` (``cfg.bias_s0``, ``cfg.bias_s1``)
are given directly in normalised units (signal bias divided by ``eta * N``).

Because ``u`` is unknown, one shot only says that ``(S0, S1)`` lies near the curve
``E(dphi) = {(sin u + s0, sin(u - dphi) + s1) : u in [0, 2 pi)}``. Rotating by 45 degrees,
``p = (x + y)/sqrt2 = sqrt2 cos(dphi/2) sin v`` and ``q = (x - y)/sqrt2 = sqrt2 sin(dphi/2) cos v``
with ``v = u - dphi/2``: a centred ellipse with axes along (1, 1)/sqrt2 and (1, -1)/sqrt2 and
semi-axes ``sqrt2 |cos(dphi/2)|`` and ``sqrt2 |sin(dphi/2)|`` (a circle of radius 1 at
``dphi = pi/2``, the segment ``x = y`` at ``dphi = 0``). Implicitly,
``x^2 - 2 cos(dphi) x y + y^2 = sin^2(dphi)``, which is why the conic fit gives
``cos(dphi) = -B / (2 sqrt(A C))``.

This module is the one shot model of the package: the simulator, the PF, the smoother's
factors, the bound and the flight logs all take ``k_eff``, the phase scale and the shot sigma
from here. The shots themselves are simulated in :mod:`gravfg.sim.gradiometer`; the standard
ellipse fit is :mod:`gravfg.estimators.ellipse_fit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg.config import Gradiometer

HBAR = 1.054571817e-34  #: reduced Planck constant, J s (CODATA 2018, exact in SI 2019)
SQRT2 = math.sqrt(2.0)
SQRT_HALF = math.sqrt(0.5)
TWO_PI = 2.0 * math.pi

# Below this ratio of minor to major semi-axis the ellipse is treated as its major-axis segment:
# the distance then differs from the true one by less than the minor semi-axis (< 1e-100).
_THIN = 1e-100
_MAX_NEWTON = 200
_STEP_TOL = 1e-6
_FAST_STEPS = 2  # Halley steps of the branch-free fast path


class GradiometerInputError(ValueError):
    """Invalid argument to a gradiometer function; the message names it, its value and the rule."""


# --------------------------------------------------------------------------------------------
# Constants of the instrument
# --------------------------------------------------------------------------------------------


def _check_cfg(cfg: Gradiometer) -> None:
    if not isinstance(cfg, Gradiometer):
        raise GradiometerInputError(
            f"cfg = {cfg!r}: expected a gravfg.config.Gradiometer, got {type(cfg).__name__}"
        )


def k_eff(cfg: Gradiometer) -> float:
    """Effective wave number ``k_eff = m v_rec / hbar`` of the Raman pulses, rad/m.

    Parameters
    ----------
    cfg : Gradiometer
        Instrument configuration (``atom_mass_kg``, ``recoil_velocity_mps``).

    Returns
    -------
    float
        About 1.4649e7 rad/m with the paper's Cs-133 values.
    """
    _check_cfg(cfg)
    return cfg.atom_mass_kg * cfg.recoil_velocity_mps / HBAR


def phase_scale(cfg: Gradiometer) -> float:
    """Phase difference per unit vertical gradient, ``k_eff dz T^2``, rad per s^-2.

    ``dphi = phase_scale(cfg) * dgz_dz``: 1.875e5 rad s^2 with the paper's values, i.e.
    0.1875 mrad per Eötvös and 0.576 rad for the 3.07e-6 s^-2 background.

    Parameters
    ----------
    cfg : Gradiometer
        Instrument configuration (``baseline_m``, ``pulse_separation_s`` and those of
        :func:`k_eff`).

    Returns
    -------
    float
        rad / s^-2.
    """
    return k_eff(cfg) * cfg.baseline_m * cfg.pulse_separation_s**2


def sigma_s(cfg: Gradiometer) -> float:
    """Expected normalised signal error ``sqrt(1/N + sigma_phi^2)`` (paper, section 4).

    Parameters
    ----------
    cfg : Gradiometer
        Instrument configuration (``atom_number``, ``phase_noise_rad``).

    Returns
    -------
    float
        Standard deviation in normalised signal units (1e-3 for N = 1e6 without phase noise).
    """
    _check_cfg(cfg)
    return math.sqrt(1.0 / cfg.atom_number + cfg.phase_noise_rad**2)


def signal_normal_variance(u, dphi, atom_number: float, phase_noise: float) -> np.ndarray:
    """Variance of a shot's distance to its ellipse under the signal model's own noise.

    Atom-number noise multiplies each normalised signal (variance ``sin^2 / N``), phase noise
    enters interferometer 1 (``sigma_phi^2 cos^2``); projected on the ellipse's normal at the
    nearest point ``u``::

        var = (c1^2 s0^2 / N + c0^2 (s1^2 / N + sigma_phi^2 c1^2)) / (c0^2 + c1^2)

    with ``c0 = cos u``, ``c1 = cos(u - dphi)``, ``s0 = sin u``, ``s1 = sin(u - dphi)``:
    0.28 to 1 times ``1/N`` at dphi = 0.576 rad, of which the isotropic ``sigma_S^2`` is the
    upper envelope. The smoother's ``shot_noise = "signal"`` and the MPF's use it.

    Parameters
    ----------
    u : array_like
        Nearest-point parameter (:attr:`EllipseDistance.phi`), rad.
    dphi : array_like
        Phase difference(s) of the ellipse(s), rad (broadcast with ``u``).
    atom_number : float
        Mean atom number N.
    phase_noise : float
        sigma_phi, rad.

    Returns
    -------
    ndarray
        Normalised signal units squared.
    """
    c0, c1 = np.cos(u), np.cos(u - dphi)
    a0, a1 = np.sin(u), np.sin(u - dphi)
    n = atom_number
    return (c1**2 * a0**2 / n + c0**2 * (a1**2 / n + phase_noise**2 * c1**2)) / (c0**2 + c1**2)


# --------------------------------------------------------------------------------------------
# Point-to-ellipse distance
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EllipseDistance:
    """Distance from signal pairs to the ellipses ``E(dphi)``; arrays of the broadcast shape.

    Attributes
    ----------
    distance : ndarray
        Minimum Euclidean distance, normalised signal units, >= 0.
    signed : ndarray
        ``distance`` with a minus sign for points inside the ellipse (smooth through the curve).
    phi : ndarray
        A minimising ellipse parameter ``u*`` in [0, 2 pi), rad: the nearest point is
        ``(sin u* + bias0, sin(u* - dphi) + bias1)``.
    d_signed_d_dphi : ndarray
        Derivative of ``signed`` with respect to ``dphi`` (envelope theorem, at fixed ``u*``),
        normalised units per rad.
    """

    distance: np.ndarray
    signed: np.ndarray
    phi: np.ndarray
    d_signed_d_dphi: np.ndarray


@njit(cache=True, error_model="numpy", inline="always")
def _quadrant_closest(e0, e1, y0, y1):
    """Closest point of the ellipse (x0/e0)^2 + (x1/e1)^2 = 1 to (y0, y1), first quadrant.

    Requires e0 >= e1 >= 0 and y0, y1 >= 0. Returns (c0, c1, inside) with the closest point at
    (e0 c0, e1 c1), c0^2 + c1^2 = 1 to rounding. Eberly's formulation ("Distance from a point to
    an ellipse, an ellipsoid, or a hyperellipsoid", 2013): with z = y / e and r0 = (e0/e1)^2 the
    nearest point is (e0 n0 / (w + r0 - 1), e1 z1 / w), n0 = r0 z0, where w > 0 is the unique
    root of the convex, decreasing G(w) = (n0 / (w + r0 - 1))^2 + (z1 / w)^2 - 1. (Eberly's
    variable is s = w - 1; w keeps full relative precision when the root is tiny, i.e. for points
    extremely close to the major axis or the centre.) Safeguarded Halley iteration on the
    bracket [max(z1, n0 - r0 + 1), 1 or |(n0, z1)|], to machine precision.
    """
    if e1 <= _THIN * e0:  # the segment [-e0, e0] on axis 0
        c0 = min(y0 / e0, 1.0)
        return c0, math.sqrt(1.0 - c0 * c0), False
    if y1 > 0.0:
        if y0 > 0.0:
            z0 = y0 / e0
            z1 = y1 / e1
            g = z0 * z0 + z1 * z1 - 1.0
            if g == 0.0:
                return z0, z1, False
            r0 = (e0 / e1) * (e0 / e1)
            rm1 = (e0 - e1) * (e0 + e1) / (e1 * e1)  # r0 - 1 without cancellation
            n0 = r0 * z0
            # Bracket: G >= 0 at the larger lower bound (one ratio is 1 there), G <= 0 at
            # w = 1 for inside points and at |(n0, z1)| outside.
            lo = max(z1, n0 - rm1)
            hi = 1.0 if g < 0.0 else math.hypot(n0, z1)
            # A point near the curve has its root near w = 1: start there; deep inside, the
            # left bound is closer (near the centre the root is ~z1, which may be 1e-300).
            w = lo if g < -0.5 else min(max(1.0, lo), hi)
            for _ in range(_MAX_NEWTON):
                t0 = w / (w + rm1)  # all in relative form: no overflow for tiny w
                a0 = n0 / (w + rm1)
                a1 = z1 / w
                b0 = a0 * a0
                b1 = a1 * a1
                gg = b0 + b1 - 1.0
                if gg > 0.0:
                    lo = w
                elif gg < 0.0:
                    hi = w
                else:
                    break
                h1 = 2.0 * (b0 * t0 + b1)  # -w G'(w) > 0
                h2 = 6.0 * (b0 * t0 * t0 + b1)  # w^2 G''(w) > 0
                den = 2.0 * h1 * h1 - gg * h2
                rel = 2.0 * gg * h1 / den if den > 0.0 else gg / h1  # Halley, step / w
                # Cubic convergence: a step below 1e-6 w leaves ~1e-18 relative error in the
                # nearest point, whose coordinates scale as 1/w and 1/(w + r0 - 1).
                if abs(rel) <= _STEP_TOL:
                    w = w * (1.0 + rel)
                    break
                w_new = w * (1.0 + rel)
                if not lo < w_new < hi:  # safeguards: Newton, then bisection
                    w_new = w * (1.0 + gg / h1)
                    if not lo < w_new < hi:
                        w_new = -1.0
                # Far right of a tiny root G is flat and Halley only divides w by 3 per step;
                # bisect geometrically then, and whenever the bracket spans decades.
                if w_new < 0.0 or (rel < -0.5 and hi > 4.0 * lo):
                    w_new = math.sqrt(lo) * math.sqrt(hi) if hi > 4.0 * lo else 0.5 * (lo + hi)
                w = w_new
            return n0 / (w + rm1), z1 / w, g < 0.0
        return 0.0, 1.0, y1 < e1  # on the minor axis: its vertex is nearest
    numer0 = e0 * y0
    denom0 = (e0 - e1) * (e0 + e1)
    if numer0 < denom0:  # on the major axis, inside the evolute: two symmetric nearest points
        c0 = numer0 / denom0
        return c0, math.sqrt(1.0 - c0 * c0), True
    return 1.0, 0.0, y0 < e0


@njit(cache=True, error_model="numpy")
def _ellipse_distance_kernel(s0, s1, dphi, b0, b1, n):
    """Distance, signed distance, u* and d(signed)/d(dphi) for n broadcast elements, (4, n).

    Each input is 1-D of length n or 1 (broadcast). Pass 1 does the trigonometry; pass 2 runs
    two branch-free Halley steps of the root function for every element (SIMD-vectorised by
    LLVM), which converge to machine precision for points near their ellipse (the particle
    filter's case); pass 3 hands every element that is degenerate, on an axis or not yet
    converged to the safeguarded scalar solver :func:`_quadrant_closest`; pass 4 assembles the
    outputs.
    """
    m0 = s0.shape[0] > 1
    m1 = s1.shape[0] > 1
    m2 = dphi.shape[0] > 1
    m3 = b0.shape[0] > 1
    m4 = b1.shape[0] > 1
    pp = np.empty(n)
    qq = np.empty(n)
    ch = np.empty(n)
    sh = np.empty(n)
    # --- pass 1: principal frame ---
    for i in range(n):
        x = s0[i if m0 else 0] - b0[i if m3 else 0]
        y = s1[i if m1 else 0] - b1[i if m4 else 0]
        pp[i] = (x + y) * SQRT_HALF
        qq[i] = (x - y) * SQRT_HALF
    if dphi.shape[0] > 1:
        for i in range(n):
            ch[i] = math.cos(0.5 * dphi[i])
            sh[i] = math.sin(0.5 * dphi[i])
    else:
        ch[:] = math.cos(0.5 * dphi[0])
        sh[:] = math.sin(0.5 * dphi[0])
    # --- pass 2: fast path, fixed two Halley steps, branch-free ---
    cp = np.empty(n)
    cq = np.empty(n)
    inside = np.empty(n, dtype=np.bool_)
    ok = np.empty(n, dtype=np.bool_)
    for i in range(n):
        aa = abs(SQRT2 * ch[i])
        bb = abs(SQRT2 * sh[i])
        ap = abs(pp[i])
        aq = abs(qq[i])
        swap = aa < bb
        e0 = max(aa, bb)
        e1 = min(aa, bb)
        y0 = aq if swap else ap
        y1 = ap if swap else aq
        z0 = y0 / e0
        z1 = y1 / e1
        g = z0 * z0 + z1 * z1 - 1.0
        r = e0 / e1
        r0 = r * r
        rm1 = (e0 - e1) * (e0 + e1) / (e1 * e1)
        n0 = r0 * z0
        lo = max(z1, n0 - rm1)
        hi = 1.0 if g < 0.0 else math.sqrt(n0 * n0 + z1 * z1)
        w = lo if g < -0.5 else min(max(1.0, lo), hi)
        rel = 0.0
        for _ in range(_FAST_STEPS):
            t0 = w / (w + rm1)
            a0 = n0 / (w + rm1)
            a1 = z1 / w
            b0 = a0 * a0
            b1 = a1 * a1
            gg = b0 + b1 - 1.0
            h1 = 2.0 * (b0 * t0 + b1)
            h2 = 6.0 * (b0 * t0 * t0 + b1)
            den = 2.0 * h1 * h1 - gg * h2
            den = den if den > 0.0 else 2.0 * h1 * h1  # Newton where Halley's is not defined
            rel = 2.0 * gg * h1 / den
            w = w * (1.0 + rel)
        good = (
            (e1 > _THIN * e0)
            & (y0 > 0.0)
            & (y1 > 0.0)
            & (abs(rel) <= _STEP_TOL)
            & (w >= lo)
            & (w <= hi)
        )
        c0 = n0 / (w + rm1)
        c1 = z1 / w
        cp[i] = c1 if swap else c0
        cq[i] = c0 if swap else c1
        inside[i] = g < 0.0
        ok[i] = good
    # --- pass 3: robust scalar solver where the fast path does not apply ---
    for i in range(n):
        if ok[i]:
            continue
        aa = abs(SQRT2 * ch[i])
        bb = abs(SQRT2 * sh[i])
        ap = abs(pp[i])
        aq = abs(qq[i])
        if aa >= bb:
            c0, c1, ins = _quadrant_closest(aa, bb, ap, aq)
            cp[i] = c0
            cq[i] = c1
        else:
            c0, c1, ins = _quadrant_closest(bb, aa, aq, ap)
            cp[i] = c1
            cq[i] = c0
        inside[i] = ins
    # --- pass 4: outputs, the rows of one array (one to hand back to Python, not four) ---
    res = np.empty((4, n))
    dist = res[0]
    sgn = res[1]
    phi = res[2]
    der = res[3]
    for i in range(n):
        ca = SQRT2 * ch[i]
        cb = SQRT2 * sh[i]
        aa = abs(ca)
        bb = abs(cb)
        sp = 1.0 if pp[i] >= 0.0 else -1.0
        sq = 1.0 if qq[i] >= 0.0 else -1.0
        dp = pp[i] - sp * aa * cp[i]
        dq = qq[i] - sq * bb * cq[i]
        d = math.sqrt(dp * dp + dq * dq)
        sin_v = sp * cp[i] * (1.0 if ca >= 0.0 else -1.0)
        cos_v = sq * cq[i] * (1.0 if cb >= 0.0 else -1.0)
        # Outward normal at the nearest point, from the ellipse's implicit gradient
        # (p/a^2, q/b^2) ~ (p b, q a) / (a b): defined on the curve itself.
        n_p = sp * cp[i] * bb
        n_q = sq * cq[i] * aa
        nn = math.sqrt(n_p * n_p + n_q * n_q)
        if nn > 1e-150:
            n_p /= nn
            n_q /= nn
        elif d > 0.0:  # end of a degenerate (segment) ellipse
            n_p = dp / d
            n_q = dq / d
        else:
            n_p = sp
            n_q = 0.0
        # d(curve)/d(dphi) at fixed u is (0, -cos(u - dphi)), and u - dphi = v - h.
        der[i] = (n_p - n_q) * SQRT_HALF * (cos_v * ch[i] + sin_v * sh[i])
        dist[i] = d
        sgn[i] = -d if inside[i] else d
        phi[i] = sin_v
        cp[i] = cos_v
    for i in range(n):
        u = math.atan2(phi[i], cp[i]) + 0.5 * dphi[i if m2 else 0]
        u = u - TWO_PI * math.floor(u / TWO_PI)
        phi[i] = u if u < TWO_PI else 0.0
        if not (np.isfinite(pp[i]) and np.isfinite(qq[i]) and np.isfinite(ch[i])):
            dist[i] = np.nan
            sgn[i] = np.nan
            phi[i] = np.nan
            der[i] = np.nan
    return res


_SCALARS = (float, int, np.float64)


@njit(cache=True, error_model="numpy")
def _ellipse_distance_cloud(s0, s1, dphi, bias0, bias1):  # pragma: no cover - compiled
    """:func:`_ellipse_distance_kernel` for one shot (scalars) against a 1-D ``dphi``."""
    a0, a1, b0, b1 = np.empty(1), np.empty(1), np.empty(1), np.empty(1)
    a0[0], a1[0], b0[0], b1[0] = s0, s1, bias0, bias1
    return _ellipse_distance_kernel(a0, a1, dphi, b0, b1, dphi.shape[0])


_ARG_NAMES = ("s0", "s1", "dphi", "bias0", "bias1")


def _flat_float(name: str, value) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GradiometerInputError(
            f"{name} = {value!r}: expected a real number or array"
        ) from None
    return a


def ellipse_distance(s0, s1, dphi, bias0=0.0, bias1=0.0) -> EllipseDistance:
    """Exact minimum distance from signal pairs to the ellipses ``E(dphi)``.

    ``E(dphi) = {(sin u + bias0, sin(u - dphi) + bias1) : u in [0, 2 pi)}``. The problem is
    solved in the ellipse's principal frame (axes along (1, 1) and (1, -1), semi-axes
    ``sqrt2 |cos(dphi/2)|`` and ``sqrt2 |sin(dphi/2)|``) with Eberly's one-dimensional root
    function (in a variable that keeps full relative precision near the axes), by Halley's
    iteration to machine precision: two branch-free, SIMD-vectorised steps for every element,
    then a bracketed scalar solver for the elements those do not settle (degenerate, on an axis
    or far from the curve). Segments (``dphi = 0, pi``), circles (``dphi = pi/2``), points on or a
    hair (1e-300) off the axes, inside, outside and at the centre are all handled; measured
    agreement with dense brute-force sampling about 1e-15 for signals of order 1 (relative
    1e-16 for distant points). About 20 us for one pair against 500 particles.

    ``signed`` is negative inside the ellipse; ``d_signed_d_dphi`` is its derivative by the
    envelope theorem, ``n_out . (0, cos(u* - dphi))`` with the outward unit normal ``n_out`` at
    the nearest point, so it is smooth through the curve. Where the nearest point is not unique
    (inside, on the ellipse's evolute, e.g. the centre) the distance has a kink in ``dphi`` and
    the derivative belongs to the returned ``u*``. A segment (``dphi`` exactly 0 or pi) has no
    inside.

    Parameters
    ----------
    s0, s1 : array_like
        Normalised signals (broadcast together with the other arguments).
    dphi : array_like
        Phase difference(s) ``phi0 - phi1`` defining the ellipse(s), rad.
    bias0, bias1 : array_like
        Signal biases (centre of the ellipse), normalised units.

    Returns
    -------
    EllipseDistance
        Arrays of the broadcast shape (0-d arrays for scalar inputs). Non-finite inputs (e.g.
        the NaN signals of failed shots) give NaN in every output.
    """
    if (
        type(dphi) is np.ndarray
        and dphi.dtype == np.float64
        and dphi.ndim == 1
        and dphi.flags.c_contiguous
        and dphi.shape[0] > 0
        and type(s0) in _SCALARS
        and type(s1) in _SCALARS
        and type(bias0) in _SCALARS
        and type(bias1) in _SCALARS
    ):  # the particle filter's call: one shot against many particles, ~1 us of overhead
        r = _ellipse_distance_cloud(float(s0), float(s1), dphi, float(bias0), float(bias1))
        return EllipseDistance(r[0], r[1], r[2], r[3])
    arrs = [
        _flat_float(name, v)
        for name, v in (("s0", s0), ("s1", s1), ("dphi", dphi), ("bias0", bias0), ("bias1", bias1))
    ]
    try:
        shape = np.broadcast_shapes(*(a.shape for a in arrs))
    except ValueError:
        shapes = ", ".join(f"{nm}{a.shape}" for nm, a in zip(_ARG_NAMES, arrs, strict=True))
        raise GradiometerInputError(
            f"ellipse_distance: shapes {shapes} do not broadcast together"
        ) from None
    n = math.prod(shape)
    flat = []
    for a in arrs:
        if a.size == 1:
            flat.append(a.reshape(1))
        elif a.shape == shape:
            flat.append(np.ascontiguousarray(a).reshape(n))
        else:
            flat.append(np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(n))
    if n == 0:
        e = np.empty(shape)
        return EllipseDistance(e, e.copy(), e.copy(), e.copy())
    r = _ellipse_distance_kernel(flat[0], flat[1], flat[2], flat[3], flat[4], n)
    return EllipseDistance(*(r[k].reshape(shape) for k in range(4)))
