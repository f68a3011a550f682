"""Plain values passed between the stages of the pipeline.

- :class:`Truth`: the true flight (produced by :mod:`gravfg.sim`, read only by the evaluation);
- :class:`Shots`: the gradiometer's shots as the instrument reports them;
  :class:`ShotTruth`: the simulator's record of them (part of the truth);
  :class:`SensorData`: everything an estimator may read about a flight (never the truth);
- :class:`Estimate`: what an estimator returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Truth:
    """True flight: 1 Hz epochs for metrics and sensors, IMU-rate ideal inertial data.

    Attributes
    ----------
    t : ndarray, shape (m,)
        Epoch times, s (every second, starting at 0).
    lla : ndarray, shape (m, 3)
        True position at the epochs (lat rad, lon rad, h m).
    v_n : ndarray, shape (m, 3)
        True velocity relative to the Earth, NED, m/s.
    C_nb : ndarray, shape (m, 3, 3)
        True attitude (body to NED).
    f_ib_b : ndarray, shape (n, 3)
        Ideal specific force over each IMU interval, body frame, m/s^2 (n = m-1 epochs x steps).
    omega_ib_b : ndarray, shape (n, 3)
        Ideal angular rate over each IMU interval, body frame, rad/s.
    dt : float
        IMU interval, s.
    length_m : float
        Length of the flown part of the geodesic, m.
    route_length_m : float
        Length of the whole geodesic between the end points, m.
    shots : ShotTruth or None
        The simulator's record of one flight's shots (true phase difference and laser phase),
        when a gradiometer was simulated (:func:`gravfg.runs.runner.simulate_flight`).
    """

    t: np.ndarray
    lla: np.ndarray
    v_n: np.ndarray
    C_nb: np.ndarray
    f_ib_b: np.ndarray
    omega_ib_b: np.ndarray
    dt: float
    length_m: float
    route_length_m: float
    shots: ShotTruth | None = None

    @property
    def duration_s(self) -> float:
        """Flight duration, s."""
        return float(self.t[-1])

    @property
    def steps_per_epoch(self) -> int:
        """IMU samples per 1 s epoch."""
        return int(round(1.0 / self.dt))

    @property
    def initial_state(self) -> np.ndarray:
        """Packed INS state (lat, lon, h, vN, vE, vD, C_nb row-major), shape (15,)."""
        return np.concatenate([self.lla[0], self.v_n[0], self.C_nb[0].ravel()])

    @property
    def packed_states(self) -> np.ndarray:
        """Packed INS states of every epoch (as :attr:`initial_state`), shape (m, 15)."""
        return np.concatenate([self.lla, self.v_n, self.C_nb.reshape(-1, 9)], axis=1)


@dataclass(frozen=True)
class SensorData:
    """Everything an estimator may read about one flight (and nothing of the truth).

    Attributes
    ----------
    dt : float
        IMU interval, s.
    f_ib_b, omega_ib_b : ndarray, shape (n, 3)
        Measured specific force (m/s^2) and angular rate (rad/s), body frame; sample k is the
        mean over [k dt, (k+1) dt).
    t_alt : ndarray, shape (m_a,)
        Altimeter reading times, s.
    alt_h : ndarray, shape (m_a,)
        Altimeter readings of ellipsoidal height, m.
    x0 : ndarray, shape (15,)
        Initial INS state (packed, see :mod:`gravfg.strapdown`): the alignment's result, the
        truth itself in the paper's world, truth + a drawn error with ``[alignment]
        draw_error``. Every estimator starts from it.
    shots : object or None
        :class:`gravfg.types.Shots` when a gradiometer was simulated.
    x0_sigma : dict or None
        The 1-sigma uncertainty of ``x0`` the estimators are told: ``position`` (m, N E D),
        ``velocity`` (m/s, N E D), ``attitude`` (rad, small rotations about N, E, D), each
        shape (3,). None: the scenario's ``[alignment]`` sigmas.
    """

    dt: float
    f_ib_b: np.ndarray
    omega_ib_b: np.ndarray
    t_alt: np.ndarray
    alt_h: np.ndarray
    x0: np.ndarray
    shots: object | None = None
    x0_sigma: dict | None = None

    @property
    def steps_per_alt(self) -> int:
        """IMU samples between altimeter readings."""
        return int(round((self.t_alt[1] - self.t_alt[0]) / self.dt)) if self.t_alt.size > 1 else 1


# --------------------------------------------------------------------------------------------
# Simulator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shots:
    """Gradiometer shots as the instrument reports them, all arrays of shape ``(n,)``.

    Attributes
    ----------
    t : ndarray, (n,)
        Shot times, s.
    s0, s1 : ndarray, (n,)
        Normalised signals ``S / (eta N)`` of interferometers 0 (upper) and 1; NaN where failed.
    failed : ndarray of bool, (n,)
        True where the measurement failed (no signal); such shots are never dropped.
    """

    t: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    failed: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask ``(n,)`` of shots with a signal."""
        return ~self.failed

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class ShotTruth:
    """The simulator's record of each shot: part of the truth, never given to an estimator.

    Attributes
    ----------
    t : ndarray, (n,)
        Shot times, s.
    dphi : ndarray, (n,)
        True phase difference ``phase_scale * dgz_dz`` of the field each shot measured, rad.
    laser_phase : ndarray, (n,)
        ``u = phi0 + phi_n``, the true ellipse parameter of each shot, rad in [0, 2 pi).
    """

    t: np.ndarray
    dphi: np.ndarray
    laser_phase: np.ndarray


@dataclass
class Estimate:
    """What an estimator returns, on its own epoch axis.

    Attributes
    ----------
    t : ndarray, shape (m,)
        Epoch times, s (a subset of the truth's 1 Hz epochs).
    lla : ndarray, shape (m, 3) or None
        Estimated position.
    cov_ne : ndarray, shape (m, 2, 2) or None
        Reported north/east covariance, m^2.
    dgz_dz : ndarray, shape (m,) or None
        Estimated vertical gravity gradient, s^-2 (fitted, or the database at the estimate).
    extra : dict
        Estimator-specific 1 Hz series (name -> array of shape (m,)).
    """

    t: np.ndarray
    lla: np.ndarray | None = None
    cov_ne: np.ndarray | None = None
    dgz_dz: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
