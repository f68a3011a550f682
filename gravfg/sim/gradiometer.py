"""Gradiometer shot simulator: the paper's two-interferometer signals with their noise.

Independent multiplicative atom-number noise on the two clouds, a uniform random common laser
phase per shot, phase noise on interferometer 1, failures from a 2-D random walk of the clouds
against the Raman beam during 2T plus an explicit failure probability. Failed shots are
flagged (NaN signals), never dropped. The measurement model itself is :mod:`gravfg.instrument`.

Common laser phase
    ``"uniform"`` (default): independent and uniform on [0, 2 pi) for every shot (a free-running
    laser phase relative to the fringes; this spreads the shots around the ellipse and is what
    makes a fit possible). ``"random_walk"``: uniform start, then a Gaussian random walk with
    ``laser_walk_rad`` per shot. Or an explicit ``(n,)`` array of phases.
Failed measurements
    (a) The paper's model: during the 2T interferometer the atom clouds perform a horizontal
    random walk relative to the Raman beam (platform jerks and vibrations; both clouds sit in the
    same vertical beam, so one common walk) with diffusion ``cfg.cloud_walk_m_rts`` m/sqrt(s) per
    axis, starting on the beam axis; the 2-D Brownian path is sampled at ``walk_steps`` equal
    steps over [0, 2T] (the pulses at T and 2T are among them when ``walk_steps`` is even) and
    the shot fails if the distance from the axis ever exceeds ``cfg.beam_radius_m`` (5 mm by
    default). (b) On top, every shot fails independently with ``cfg.failure_probability``.
    A failed shot keeps its place in :class:`Shots` with ``failed = True`` and NaN signals
    (there is no signal to use); ``dphi_true`` and ``laser_phase`` are kept for diagnostics.
Random numbers
    Drawn from the one ``rng`` in a fixed order (laser phase, laser walk, atom noise, phase noise,
    explicit failures, then the cloud walk only when it is on), so sweeping ``phase_noise_rad`` or
    ``failure_probability`` with one seed changes nothing else in the realisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gravfg.config import Gradiometer
from gravfg.instrument import TWO_PI, GradiometerInputError, _check_cfg, phase_scale
from gravfg.types import Shots, ShotTruth

LASER_PHASE_MODELS = ("uniform", "random_walk")


def _as_1d(name: str, value, n: int | None = None) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1:
        raise GradiometerInputError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise GradiometerInputError(f"{name}: expected shape ({n},), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise GradiometerInputError(f"{name}[{bad}] = {a[bad]!r}: expected finite values")
    return a


@dataclass(frozen=True)
class SimulatedShots(Shots):
    """Shots with the simulator's record of each: what the instrument reports, and the truth.

    :attr:`measured` is what an estimator may see; :attr:`truth` goes with the flight's
    :class:`~gravfg.types.Truth`, to the evaluation and the tests.

    Attributes
    ----------
    dphi_true : ndarray, (n,)
        True phase difference ``phase_scale * dgz_dz`` at each shot, rad.
    laser_phase : ndarray, (n,)
        ``u = phi0 + phi_n``, the true ellipse parameter of each shot, rad in [0, 2 pi).
    """

    dphi_true: np.ndarray
    laser_phase: np.ndarray

    @property
    def measured(self) -> SimulatedShots:
        """The shots as the instrument reports them (no truth)."""
        return Shots(t=self.t, s0=self.s0, s1=self.s1, failed=self.failed)

    @property
    def truth(self) -> ShotTruth:
        """The simulator's record of the shots."""
        return ShotTruth(t=self.t, dphi=self.dphi_true, laser_phase=self.laser_phase)


def cloud_walk_failures(
    n: int, cfg: Gradiometer, rng: np.random.Generator, *, walk_steps: int = 16
) -> np.ndarray:
    """Shots whose atom clouds leave the Raman beam during the interferometer (paper, 5.3).

    A 2-D Brownian path of the clouds relative to the beam axis, diffusion
    ``cfg.cloud_walk_m_rts`` m/sqrt(s) per axis, starting on the axis, sampled at ``walk_steps``
    equal steps over ``2 T``; a shot fails if any sample is farther than ``cfg.beam_radius_m``.

    Parameters
    ----------
    n : int
        Number of shots.
    cfg : Gradiometer
        Instrument configuration.
    rng : numpy.random.Generator
        Source of the ``(n, walk_steps, 2)`` normal draws (none when the walk is zero).
    walk_steps : int
        Samples of the path per shot, >= 1.

    Returns
    -------
    ndarray of bool, (n,)
        True where the shot fails.
    """
    _check_cfg(cfg)
    if (
        isinstance(walk_steps, bool)
        or not isinstance(walk_steps, int | np.integer)
        or walk_steps < 1
    ):
        raise GradiometerInputError(f"walk_steps = {walk_steps!r}: expected an integer >= 1")
    if cfg.cloud_walk_m_rts == 0.0 or n == 0:
        return np.zeros(n, dtype=bool)
    dt = 2.0 * cfg.pulse_separation_s / walk_steps
    steps = rng.standard_normal((n, walk_steps, 2)) * (cfg.cloud_walk_m_rts * math.sqrt(dt))
    path = np.cumsum(steps, axis=1)
    r2 = np.einsum("nki,nki->nk", path, path)
    return np.any(r2 > cfg.beam_radius_m**2, axis=1)


def simulate_shots(
    t,
    dgz_dz_true,
    cfg: Gradiometer,
    rng: np.random.Generator,
    *,
    laser_phase: str | np.ndarray = "uniform",
    laser_walk_rad: float = 1.0,
    common_atom_noise: bool = False,
    walk_steps: int = 16,
) -> Shots:
    """Simulate normalised gradiometer signal pairs at the true gradient (see the module notes).

    Parameters
    ----------
    t : array_like, (n,)
        Shot times, s (1 Hz along the flight in the paper).
    dgz_dz_true : array_like, (n,)
        True total vertical gradient ``dg_z/dz`` (z down, about +3.08e-6) at the true position
        at each shot time, s^-2.
    cfg : Gradiometer
        Instrument configuration (noise, biases, failures).
    rng : numpy.random.Generator
        Source of every random draw; the same seed gives identical shots.
    laser_phase : {"uniform", "random_walk"} or array_like (n,)
        Model of the unknown common phase ``u`` (rad): iid uniform on [0, 2 pi) per shot, a
        Gaussian random walk of ``laser_walk_rad`` per shot from a uniform start, or given.
    laser_walk_rad : float
        Standard deviation of the per-shot step of the ``"random_walk"`` model, rad, >= 0.
    common_atom_noise : bool
        False (default): independent atom-number noise in the two clouds. True: one ``dN`` in
        both signals, as written in the paper's equations (1)-(2).
    walk_steps : int
        Samples of the cloud random walk per shot, see :func:`cloud_walk_failures`.

    Returns
    -------
    SimulatedShots
        Signals, failure flags and the true phases, all ``(n,)``.
    """
    _check_cfg(cfg)
    if not isinstance(rng, np.random.Generator):
        raise GradiometerInputError(
            f"rng = {rng!r}: expected a numpy.random.Generator, got {type(rng).__name__}"
        )
    t = _as_1d("t", t)
    n = t.shape[0]
    g = _as_1d("dgz_dz_true", dgz_dz_true, n)
    if not (isinstance(laser_walk_rad, int | float) and math.isfinite(laser_walk_rad)) or (
        laser_walk_rad < 0
    ):
        raise GradiometerInputError(
            f"laser_walk_rad = {laser_walk_rad!r}: expected a finite number >= 0"
        )

    dphi = phase_scale(cfg) * g
    # Fixed draw order, always the same number of draws: common random numbers across sweeps.
    uni = rng.random(n)
    walk = rng.standard_normal(n)
    atom = rng.standard_normal((2, n))
    phase = rng.standard_normal(n)
    fail_u = rng.random(n)

    if isinstance(laser_phase, str):
        if laser_phase == "uniform":
            u = TWO_PI * uni
        elif laser_phase == "random_walk":
            steps = laser_walk_rad * walk
            steps[:1] = TWO_PI * uni[:1]  # uniform start
            u = np.mod(np.cumsum(steps), TWO_PI)
        else:
            raise GradiometerInputError(
                f"laser_phase = {laser_phase!r}: expected one of {list(LASER_PHASE_MODELS)} "
                f"or an array of shape ({n},)"
            )
    else:
        u = np.mod(_as_1d("laser_phase", laser_phase, n), TWO_PI)

    rel = 1.0 / math.sqrt(cfg.atom_number)
    eps0 = rel * atom[0]
    eps1 = eps0 if common_atom_noise else rel * atom[1]
    s0 = (1.0 + eps0) * np.sin(u) + cfg.bias_s0
    s1 = (1.0 + eps1) * np.sin(u - dphi + cfg.phase_noise_rad * phase) + cfg.bias_s1

    failed = fail_u < cfg.failure_probability
    failed |= cloud_walk_failures(n, cfg, rng, walk_steps=walk_steps)
    s0[failed] = np.nan
    s1[failed] = np.nan
    return SimulatedShots(t=t, s0=s0, s1=s1, failed=failed, dphi_true=dphi, laser_phase=u)
