"""The one driver of the particle filters ``pf`` and ``mpf``: the loop over shots and its output.

Split as nchopin/particles splits a sequential Monte Carlo run:

- the *model*, each filter's own (:class:`gravfg.estimators.pf.CorrectionModel`,
  :class:`gravfg.estimators.mpf.InsErrorMpfModel`): dynamics and likelihood;
- the *flight* (a :class:`ShotFilter`, one per filter: ``pf.PfFlight``, ``mpf.MpfFlight``):
  how that filter, with its model, carries the INS and the particles over one shot interval,
  weighs them by a shot, feeds its estimate back into the INS and reports its state; it holds
  the *algorithm* object (:class:`gravfg.estimators.pf.BootstrapPF`,
  :class:`gravfg.estimators.mpf.MarginalizedPF`, a :class:`Resampled`), which keeps the
  particles and takes resampled ancestors;
- the *driver*, here (:func:`run_shots`): the loop over the shots, resampling by name when
  ``N_eff`` falls below the threshold (:func:`resample_step`, which the algorithms' own
  ``step`` methods call too), and the collectors of the per-shot estimate, the diagnostics and
  the clouds handed to the smoother.

Every filter therefore shares one schedule check (:func:`shot_steps`), one order of the steps
(advance, weigh, resample, correct, record) and one set of outputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gravfg import strapdown
from gravfg.estimators import modes
from gravfg.estimators.resampling import resample
from gravfg.types import Estimate, SensorData

#: Shots between two calls of ``progress``.
PROGRESS_EVERY = 60


@dataclass(frozen=True)
class Cloud:
    """The particle cloud at one epoch, as handed to the smoother.

    Attributes
    ----------
    t : float
        Epoch time, s.
    lla : ndarray, shape (n, 3), or None
        Candidate positions (INS solution plus each particle's correction), rad, rad, m
        (None at the epochs where only the state was asked for: ``full_every_s``).
    weights : ndarray, shape (n,), or None
        Normalised weights (None with ``lla``).
    x_ins : ndarray, shape (15,)
        The corrected INS state at ``t`` (packed, see :mod:`gravfg.strapdown`).
    """

    t: float
    lla: np.ndarray | None
    weights: np.ndarray | None
    x_ins: np.ndarray


class Resampled(Protocol):
    """What :func:`resample_step` needs of a filter's particles."""

    n: int
    rng: np.random.Generator
    scheme: str
    threshold: float

    def resample_size(self, w: np.ndarray) -> int:
        """Particles of the next generation of the cloud weighted by ``w``."""

    def select(self, idx: np.ndarray) -> None:
        """Keep the particles ``idx`` (ancestor indices), with equal weights."""


class ShotFilter(Protocol):
    """What :func:`run_shots` needs of one filter over a flight."""

    filt: Resampled

    def advance(self, x: np.ndarray, k0: int, k1: int, j: int) -> None:
        """Carry the INS ``x`` (in place) and the particles from IMU sample ``k0`` to ``k1``."""

    def weigh(self, x: np.ndarray, shot: tuple[float, float, int] | None) -> tuple:
        """Reweight by ``shot`` ``(s0, s1, j)`` (None: failed); the weights and ``N_eff``."""

    def correct(self, x: np.ndarray) -> None:
        """Feed the estimate back into ``x`` (in place) and re-centre the particles."""

    def position_covariance(self) -> np.ndarray:
        """The cloud's north/east covariance about the corrected INS, m^2, shape (2, 2)."""

    def candidates(self, x: np.ndarray) -> np.ndarray:
        """Each particle's candidate position (lat, lon, h; rad, rad, m), shape (n, 3)."""

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (n,)."""

    def epoch_extras(self) -> dict[str, float]:
        """The filter's own per-epoch diagnostics (``Estimate.extra`` entries)."""


def resample_step(filt: Resampled, w: np.ndarray, n_eff: float) -> bool:
    """Resample ``filt`` by its named scheme when ``N_eff < threshold * n``; True if it did."""
    if n_eff < filt.threshold * filt.n:
        filt.select(resample(w, filt.rng, filt.scheme, filt.resample_size(w)))
        return True
    return False


def shot_steps(data: SensorData, who: str) -> np.ndarray:
    """IMU sample index of every shot, refusing a schedule the driver cannot follow.

    Shots must be at increasing, non-negative multiples of the altimeter interval: the INS
    is carried forward from ``t = 0`` one altimeter interval at a time.

    Raises
    ------
    ValueError
        Naming ``who``, the first offending shot and its time.
    """
    if data.shots is None:
        raise ValueError(f"{who}: the sensor data hold no gradiometer shots")
    spa = data.steps_per_alt
    t_shot = np.asarray(data.shots.t, float)
    k_shot = np.rint(t_shot / data.dt).astype(np.int64)
    bad = (k_shot % spa != 0) | (k_shot < 0)
    bad[1:] |= np.diff(k_shot) <= 0
    if bad.any():
        j = int(np.argmax(bad))
        raise ValueError(
            f"{who}: shot {j} at t = {float(t_shot[j])!r} s: shot times must be increasing "
            f"non-negative multiples of the altimeter interval ({spa * data.dt} s)"
        )
    return k_shot


class _Record:
    """The per-epoch collectors: epoch 0 the start, epoch ``j + 1`` the state with shot ``j``."""

    def __init__(self, m: int) -> None:
        self.out = np.empty((m + 1, strapdown.STATE_SIZE))
        self.cov = np.empty((m + 1, 2, 2))
        self.n_eff = np.empty(m + 1)
        self.resampled = np.zeros(m + 1)
        self.extra: dict[str, np.ndarray] = {}

    def epoch(self, i: int, x: np.ndarray, flight: ShotFilter, n_eff: float) -> None:
        self.out[i] = x
        self.cov[i] = flight.position_covariance()
        self.n_eff[i] = n_eff
        for k, v in flight.epoch_extras().items():
            self.extra.setdefault(k, np.empty(self.n_eff.size))[i] = v


class _Clouds:
    """The collector of clouds (every ``every_s``) and mode diagnostics (every ``modes_s``)."""

    def __init__(self, m, dt, every_s, full_every_s, modes_s, modes_rng, k_mix) -> None:
        self.dt = dt
        self.every_k = None if not every_s else int(round(every_s / dt))
        self.full_k = self.every_k if not full_every_s else int(round(full_every_s / dt))
        self.diag = modes.ModeLog(m + 1) if modes_rng is not None else None
        self.diag_k = None if self.diag is None else int(round(modes_s / dt))
        self.modes_rng, self.k_mix = modes_rng, k_mix
        self.clouds: list[Cloud] = []

    def reads_particles(self, k_shot: np.ndarray) -> np.ndarray:
        """Whether :meth:`take` after each shot (IMU sample ``k_shot``) reads the particles.

        True where it takes a full cloud or fits the modes; elsewhere it reads only the INS
        state it is given, so a compiled loop may hand it a recorded epoch afterwards.
        """
        _, full, diag = self.wants(np.asarray(k_shot))
        return full | diag

    def wants(self, k):
        """After the shot at IMU sample(s) ``k``: (a cloud, a full cloud, a mode fit)."""
        none = np.zeros(np.shape(k), dtype=bool)
        cloud = (k % self.every_k == 0) if self.every_k else none
        full = cloud & (k % self.full_k == 0) if self.every_k else none
        diag = (k % self.diag_k == 0) if self.diag is not None else none
        return cloud, full, diag

    def take(self, i: int, k1: int, x: np.ndarray, flight: ShotFilter) -> None:
        want_cloud, full, want_diag = self.wants(k1)
        if full or want_diag:
            lla = flight.candidates(x)
        if want_cloud:
            t = k1 * self.dt
            if full:
                self.clouds.append(Cloud(t=t, lla=lla, weights=flight.weights, x_ins=x.copy()))
            else:
                self.clouds.append(Cloud(t=t, lla=None, weights=None, x_ins=x.copy()))
        if want_diag:
            summary = modes.cloud_modes(lla, flight.weights, x[:3], self.modes_rng, self.k_mix)
            self.diag.record(i, summary)


def run_shots(
    flight: ShotFilter,
    data: SensorData,
    database,
    k_shot: np.ndarray,
    *,
    every_s: float | None = None,
    full_every_s: float | None = None,
    progress: Callable[[float], None] | None = None,
    modes_s: float = 0.0,
    modes_rng: np.random.Generator | None = None,
    k_mix: int = 3,
) -> tuple[Estimate, list[Cloud]]:
    """Run ``flight`` over every shot of ``data``: the estimate and the clouds.

    Each shot ``j``: ``advance`` from the last shot's IMU sample to this one's, ``weigh`` by
    the shot unless it failed, :func:`resample_step`, ``correct``, then record.

    Parameters
    ----------
    flight : ShotFilter
        The filter, built on ``data``'s initial state.
    data : SensorData
        Shots, ``x0`` and the sample interval.
    database : GravityDatabase
        Gives ``dg_z/dz`` at the estimate.
    k_shot : ndarray of int
        IMU sample of every shot (:func:`shot_steps`).
    every_s, full_every_s : float, optional
        Cloud spacing, s, and the spacing of the clouds that keep their particles (the others
        keep the INS state alone); default no clouds, the particles at every cloud.
    progress : callable, optional
        ``progress(t_s)`` with the simulated time reached, every :data:`PROGRESS_EVERY` shots.
    modes_s, modes_rng, k_mix
        Fit the cloud's modes every ``modes_s`` s with ``modes_rng`` and at most ``k_mix``
        components (:func:`gravfg.estimators.modes.cloud_modes`); None: no fits.

    Returns
    -------
    estimate : Estimate
        Per shot plus ``t = 0``: the corrected INS position, the cloud's covariance, the map's
        ``dg_z/dz`` at the estimate; ``extra`` ``n_eff``, ``resampled``, the filter's own
        diagnostics and the mode fits.
    clouds : list of Cloud
        At the shots whose time is a multiple of ``every_s``.
    """
    shots = data.shots
    t_shot = np.asarray(shots.t, float)
    m = t_shot.size
    x = data.x0.copy()
    rec = _Record(m)
    rec.epoch(0, x, flight, flight.filt.n)
    clouds = _Clouds(m, data.dt, every_s, full_every_s, modes_s, modes_rng, k_mix)
    k0 = 0
    for j in range(m):
        if progress is not None and j % PROGRESS_EVERY == 0:
            progress(float(t_shot[j]))
        k1 = int(k_shot[j])
        flight.advance(x, k0, k1, j)
        shot = None if shots.failed[j] else (float(shots.s0[j]), float(shots.s1[j]), j)
        w, n_eff = flight.weigh(x, shot)
        rec.resampled[j + 1] = resample_step(flight.filt, w, n_eff)
        flight.correct(x)
        rec.epoch(j + 1, x, flight, n_eff)
        clouds.take(j + 1, k1, x, flight)
        k0 = k1
    return finish(rec, clouds, data, database, t_shot)


def finish(
    rec: _Record, clouds: _Clouds, data: SensorData, database, t_shot: np.ndarray
) -> tuple[Estimate, list[Cloud]]:
    """The estimate and the clouds of a finished loop (run_shots's and the compiled loop's)."""
    lla = rec.out[:, 0:3]
    t = np.concatenate([[0.0], t_shot])
    dgz = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], gradient=False, strict=False).dgz_dz
    extra = {"n_eff": rec.n_eff, "resampled": rec.resampled, **rec.extra}
    if clouds.diag is not None:
        extra.update(clouds.diag.extras())
    est = Estimate(t=t, lla=lla.copy(), cov_ne=rec.cov, dgz_dz=dgz, extra=extra)
    return est, clouds.clouds
