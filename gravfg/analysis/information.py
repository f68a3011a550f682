"""Fisher information of a gradiometer shot about position, and the map's information profile."""

from __future__ import annotations

import math

import numpy as np

from gravfg.instrument import ellipse_distance, phase_scale


def shot_information(dphi: float, atom_number: float, phase_noise: float, n_phase=4096) -> float:
    """Expected Fisher information of one shot about dphi, rad^-2 (see the module docstring).

    Parameters
    ----------
    dphi : float
        Phase difference, rad.
    atom_number : float
        Mean atom number N (shot-noise variance 1/N on the normalised signals).
    phase_noise : float
        sigma_phi, rad.
    n_phase : int
        Quadrature points over the laser phase.
    """
    u = (np.arange(n_phase) + 0.5) * (2 * math.pi / n_phase)
    c0, c1 = np.cos(u), np.cos(u - dphi)
    s0, s1 = np.sin(u), np.sin(u - dphi)
    num = c0**2 * c1**2
    den = (c1**2 * s0**2 + c0**2 * s1**2) / atom_number + phase_noise**2 * c0**2 * c1**2
    return float(np.mean(np.where(num > 0, num / np.maximum(den, 1e-300), 0.0)))


def isotropic_shot_information(dphi: float, sigma: float, n_phase: int = 720) -> float:
    """E_u[(dd/d dphi)^2] / sigma^2: the information the paper's isotropic likelihood assumes."""
    u = (np.arange(n_phase) + 0.5) * (2 * math.pi / n_phase)
    der = ellipse_distance(np.sin(u), np.sin(u - dphi), dphi).d_signed_d_dphi
    return float(np.mean(der**2)) / sigma**2


def position_information(
    grad_ne: np.ndarray,
    dphi: np.ndarray,
    cfg,
    valid: np.ndarray | None = None,
    extra_var: np.ndarray | None = None,
) -> np.ndarray:
    """Per-shot Fisher information about the horizontal position (and further states).

    Parameters
    ----------
    grad_ne : ndarray, shape (m, 2) or (m, d)
        Map gradient of dg_z/dz at the true positions, s^-2 per metre (north, east); further
        columns are the derivatives of the measured dg_z/dz with respect to further states
        (the bound's map error: 1 E = 1e-9 s^-2 per E).
    dphi : ndarray, shape (m,)
        True phase differences, rad.
    cfg : gravfg.config.Gradiometer
    valid : ndarray of bool, shape (m,), optional
        Shots that were taken (failed shots carry no information).
    extra_var : ndarray, shape (m,), optional
        Variance of further Gaussian noise on the measured gradient, s^-4 (a moving axis's own
        errors, :mod:`gravfg.platform`): the shot's information about dphi, ``i``, becomes
        ``1 / (1/i + k^2 var)``. Its dphi may then span many radians (the rotation terms of a
        strapdown axis); ``i`` is periodic in dphi (2 pi) and is tabulated over one period.

    Returns
    -------
    ndarray, shape (m, d, d)
        m^-2 for the position block.
    """
    k = phase_scale(cfg)
    if extra_var is None:
        # E_u depends on dphi only through the ellipse's shape; dphi varies by < 1e-4 rad along
        # a route, so evaluate it on a grid and interpolate.
        grid = np.linspace(float(np.min(dphi)) - 1e-6, float(np.max(dphi)) + 1e-6, 5)
        info = [shot_information(d, cfg.atom_number, cfg.phase_noise_rad) for d in grid]
        scale = np.interp(dphi, grid, info) * k**2
    else:
        # over one period (i diverges where the ellipse closes, dphi = 0 or pi mod 2 pi; the
        # grid's cells keep it finite, and the extra variance bounds the result)
        grid = np.linspace(0.0, 2.0 * math.pi, 257)[:-1] + math.pi / 256
        info = np.array([shot_information(d, cfg.atom_number, cfg.phase_noise_rad) for d in grid])
        i_d = np.interp(np.mod(dphi, 2.0 * math.pi), grid, info, period=2.0 * math.pi)
        scale = k**2 / (1.0 / i_d + k**2 * np.asarray(extra_var, float))
    if valid is not None:
        scale = np.where(valid, scale, 0.0)
    return scale[:, None, None] * np.einsum("mi,mj->mij", grad_ne, grad_ne)


def map_information_profile(truth, database) -> dict:
    """Along-route information the map offers: its horizontal gradient split along/cross track.

    Parameters
    ----------
    truth : Truth or LogTruth
        True 1 Hz positions; the track direction is the heading of the attitude ``C_nb``, or
        without one (a CSV log's truth holds positions only) the direction of the velocity
        ``v_n``, else of the positions' time derivative: the split needs the track, not the
        attitude.
    database : GravityDatabase

    Returns
    -------
    dict
        ``t`` (m,) s; ``grad_E_per_km``, ``along_E_per_km``, ``cross_E_per_km`` (m,): the norm of
        the horizontal gradient of dg_z/dz and its components along and across the track, in
        E/km (1 E/km = 1e-12 s^-2/m).
    """
    lla = truth.lla
    v = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], gradient=True, strict=False)
    yaw = _track_direction(truth)
    along = v.d_north * np.cos(yaw) + v.d_east * np.sin(yaw)
    cross = -v.d_north * np.sin(yaw) + v.d_east * np.cos(yaw)
    k = 1e-12
    return {
        "t": truth.t,
        "grad_E_per_km": np.hypot(along, cross) / k,
        "along_E_per_km": along / k,
        "cross_E_per_km": cross / k,
    }


def _track_direction(truth) -> np.ndarray:
    """Direction of travel at each epoch, rad from north (see :func:`map_information_profile`)."""
    if getattr(truth, "C_nb", None) is not None:
        return np.arctan2(truth.C_nb[:, 1, 0], truth.C_nb[:, 0, 0])
    v = getattr(truth, "v_n", None)
    if v is None:
        lla = np.asarray(truth.lla, float)
        if lla.shape[0] < 2:
            return np.zeros(lla.shape[0])
        from gravfg.earth.geodesy import radii

        r_n, r_e = radii(lla[:, 0])
        t = np.asarray(truth.t, float)
        north = np.gradient(np.unwrap(lla[:, 0]), t) * (r_n + lla[:, 2])
        east = np.gradient(np.unwrap(lla[:, 1]), t) * (r_e + lla[:, 2]) * np.cos(lla[:, 0])
        return np.arctan2(east, north)
    return np.arctan2(v[:, 1], v[:, 0])
