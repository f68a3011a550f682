"""A marginalised (Rao-Blackwellised) particle filter on the INS error state.

After Nordlund and Gustafsson (2009, "Marginalized particle filter for accurate and reliable
terrain-aided navigation", IEEE TAES) and Schön, Gustafsson and Nordlund (2005): the map
measures only the horizontal position, and the INS error dynamics are linear, so the state
splits into a *nonlinear* part sampled by particles and a *linear* part that, given a
particle's history, is Gaussian and is carried by a Kalman filter.

The model
---------
The state is the 15-state psi-angle error of the running INS (:func:`gravfg.ins_errors.
ins_error_model`: NED position, NED velocity, psi angles, accelerometer and gyro biases in the
body frame, its ``C_nb`` option: the IMU's own, whose prior sigmas are per body axis), written
as a *correction* ``c`` (truth = INS + ``c``, as the PF's particles; the model is
linear and homogeneous, so ``c = -error`` has the same ``F`` and ``Q``). Discretised over each
altimeter interval along the INS solution (latitude and velocity of the interval's start)::

    c(k+1) = F c(k) + w,   w ~ N(0, Q + diag(j^2, j^2, 0, ...))

``F, Q`` the Van Loan discretisation with the scenario's ``[ins]`` white noise (Table 1);
biases random constants with prior sigmas from :meth:`gravfg.config.Ins.level_flight_bias_
sigmas` (bias, misalignment and scale factor folded as the bound folds them); ``j`` the
particles' position jitter (``mpf.sigma_pos_m`` per shot, scaled to the interval), a random
walk of the north/east error that is *part of the model* (below). The initial covariance is
the sigmas every estimator is told (:func:`gravfg.estimators.ins.initial_sigmas`) plus the bias
sigmas, the horizontal position at least ``pf.initial_sigma_pos_m``, with the psi angles
coupled to the position error (below, "The psi angles follow the position").

- nonlinear part ``c_n = (dN, dE)``: particles. Each shot weighs them by exactly the PF's
  likelihood (:class:`gravfg.estimators.likelihood.ShotLikelihood`, ``mpf.map_error`` ignore
  or white);
- linear part ``c_l`` (13: down position, velocity, psi, biases): one mean per particle and one
  covariance ``P`` shared by all (the same Riccati recursion for every particle: the dynamics
  and the linear measurements do not depend on the particle).

Each step, for particle ``i`` with ``c_l ~ N(m_i, P)``, the joint prediction of ``(c_n(k+1),
c_l(k+1))`` is Gaussian with means ``F [c_n,i; m_i]`` and the shared covariance ``S = F
blockdiag(0, P) F^T + Q``. The particle's new position is drawn from its marginal ``N(mu_n,i,
S_nn)`` (the bootstrap proposal of the marginalised model: ``S_nn = F_nl P F_nl^T + Q_nn``
spreads each particle by the velocity and attitude uncertainty) and the linear part is then
*conditioned on the drawn motion*::

    m_i <- mu_l,i + S_ln S_nn^-1 (c_n,i(k+1) - mu_n,i),    P <- S_ll - S_ln S_nn^-1 S_nl

This is the Nordlund-Gustafsson "measurement" of the linear states by the particles' motion
(``c_n(k+1) - F_nn c_n(k) = F_nl c_l(k) + w_n``), written as one Gaussian conditioning so that
the cross-covariance ``Q_nl`` of the position and velocity noise is kept exactly (the
decorrelated form of Schön et al. gives the same). It is what makes the filter an MPF: a
particle whose positions moved as a 0.1 m/s velocity error would move them gets that velocity
error. Hence the jitter must be part of ``Q``: jitter added after the step would be read as
velocity and make the linear means overconfident.

The altimeter is a linear measurement of the down-position correction, ``h_alt - h_INS =
-c_D + n`` (``noise_m``): a Kalman update of every mean with the shared gain, and the weights
multiplied by each particle's innovation likelihood. The INS therefore runs *without* its own
altimeter damping loop (the filter's vertical feedback replaces it: using the readings twice,
in the loop and as a measurement, would count them twice).

The choices
-----------
- **Feedback, every shot, full gain.** The weighted mean correction (position from the
  particles; down position and velocity from the linear means; with ``mpf.feedback = "all"``
  the attitude too) is applied to the INS and subtracted from every particle and mean: a change
  of variables that leaves each candidate and ``P`` unchanged (with the psi means' ``J dn``,
  next item), so no information is lost, and
  it keeps the INS (the point the error model is linearised about and the vertical channel,
  unstable free-inertial) near the truth. The PF needs a small fixed gain (0.05) because its
  kinematic correction model has no restoring dynamics; here the mean *is* the filter's
  estimate. The biases are never fed back (that would need corrected IMU samples): they stay
  states and keep driving the error through ``F``. Attitude feedback is off by default as in
  the PF, although here the attitude is a Kalman state and not a random walk (docs/results.md).
- **The psi angles follow the position.** The psi angle is the attitude error
  relative to the *computed* frame, which a position error ``dp`` rotates by ``theta = J dp``
  (:func:`gravfg.ins_errors.level_rotation`): ``psi = phi - J dp``, ``phi`` the local-level
  error the INS is told. An INS levelled 10 km off (the simulator's cold start) has ``psi``
  = 1.6 mrad, which cancels the position error's Schuler term: no acceleration error. Two
  places hold it: the prior couples ``psi`` to the position (as the bound's and the
  smoothers' priors do), and the feedback's re-centring adds ``J dn`` to every psi mean (the
  INS moved by ``dn`` with its ``C_nb`` kept: :func:`feed_back`). Without them every
  particle kilometres off carried a 16 mm/s^2 acceleration per 10 km that it does not have,
  the feedback put tens of m/s into the INS, and the cloud settled confidently on wrong
  modes: the realistic cold start fails so (docs/results.md). At the paper's 1 m start both are
  negligible.
- **Vertical channel**: the psi model's free vertical channel, the altimeter as its
  measurement, as the bound has it. Under ``mpf.altimeter_error = "states"`` (default) the
  altimeter's declared bias (random constant) and Gauss-Markov error (``[altimeter] bias_m,
  markov_sigma_m, markov_tau_s``, exact discretisation) are two more linear states the
  altimeter reads (``h_alt - h_INS = -c_D + b + m + n``); the paper's altimeter declares none,
  so there the filter is unchanged. Taken as white noise they are ruinous: a height error
  ``B`` is a gravity error ``2 g B / R`` in the free vertical channel (4.6e-5 m/s^2 for 15 m),
  which the Kalman part explains partly as an east-velocity error through the Eötvös term
  (``1.2e-4 s^-1``: 0.4 m/s), and the cloud, diversified only by that confident velocity,
  follows it (docs/results.md).
- **Gravity disturbance** ``mpf.gravity_disturbance = "process_noise"`` (off by default, the
  paper's world has none): the smoother's accelerometer-bias random walk of PSD ``2 sigma^2 /
  tau`` from the map's own vector statistics along the dead-reckoned route
  (:func:`disturbance_bias_walk`).
- **Jitter** ``mpf.sigma_pos_m`` (default 5 m per shot; the PF's 25 m is its whole process
  noise): keeps the cloud from collapsing onto copies after resampling; the filter's own
  position uncertainty grows by it, so it trades consistency against diversity. 500 particles
  under-represent the posterior over hours: with 2 m the cloud is confidently wrong in the
  second half of the full route (docs/results.md); more particles or more jitter cure it.
- **Likelihood** ``mpf.shot_noise``: ``"signal"`` (default) is the signal model's own noise
  normal to the ellipse (the smoother's ``shot_noise = "signal"``); ``"isotropic"`` exactly the
  PF's ``sigma_S``. The isotropic ``sigma_S`` is the upper envelope of that noise:
  at the paper's ``dphi = 0.576`` rad the simulator's shot carries 5.5 times the Fisher
  information the isotropic likelihood assumes (``analysis.information.shot_information`` /
  ``isotropic_shot_information`` = 1.11e6 / 2.02e5 rad^-2), which is why the isotropic filter
  is conservative and above the bound (docs/results.md).

The core algorithm (:class:`MarginalizedPF`: weights, the shared Riccati recursion, the
conditioning, resampling, re-centring) takes a model object (:class:`InsErrorMpfModel`, or any
object with ``transition(ctx) -> (F, Q)``, ``loglik(c_n, ctx, y)`` and optionally
``linear_measurement(ctx, y)``), kept apart as in nchopin/particles; tests/test_mpf.py checks
it against a Kalman filter on a linear-Gaussian model. Over a flight, :class:`MpfFlight`
carries the INS and the filter between shots and :func:`gravfg.estimators.driver.run_shots`,
the driver the PF shares, runs the loop over shots, resamples and collects the outputs. The
filter reads only the sensor data and the database, never the truth.

Measured
--------
The figures (the paper's scenario against the PF and the bound, jitter and likelihood, the
realistic world, the cold start, update time) are in docs/results.md, "The marginalised
particle filter" and "Cold start", each with the command that regenerates it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg import earth, platform, strapdown
from gravfg.config import Scenario
from gravfg.earth import rotations
from gravfg.estimators.driver import Cloud, resample_step, run_shots, shot_steps
from gravfg.estimators.ins import initial_sigmas
from gravfg.estimators.likelihood import ShotLikelihood
from gravfg.estimators.pf import dead_reckoned_route, route_map_error
from gravfg.estimators.pf_kernels import _subtract_row
from gravfg.ins_errors import STATES, ins_error_model, level_rotation
from gravfg.maps.accuracy import GradientErrorModel, disturbance_walk
from gravfg.types import Estimate, SensorData

#: Size of the nonlinear part (north and east position correction, m).
N_NONLINEAR = 2
#: Indices, within the linear part (``STATES[2:]``), of the down position, velocity and psi.
LIN_D, LIN_VEL, LIN_ATT = 0, slice(1, 4), slice(4, 7)
#: Interval between re-discretisations of the error model along the INS, s: the coefficients
#: (latitude, velocity) change by ~1e-3 relative in 60 s at 100 m/s, and one 30 x 30 matrix
#: exponential costs about as much as 10 filter updates.
MODEL_REFRESH_S = 60.0
#: Linear-part components fed back into the INS, per ``mpf.feedback``.
FEEDBACK_LINEAR = {"position_velocity": slice(0, 4), "all": slice(0, 7)}


class MarginalizedPF:
    """The MPF algorithm for ``x = (x_n, x_l)`` with linear-Gaussian dynamics.

    Model-agnostic: ``x_n`` (the first ``n_nonlinear`` components) is sampled, ``x_l`` is
    Gaussian given each particle's history, with one covariance ``P`` shared by every
    particle (linear dynamics and linear measurements that do not depend on ``x_n``).

    Parameters
    ----------
    n : int
        Number of particles (>= 2).
    rng : numpy.random.Generator
        Draws the initial particles, the process noise (unless given) and the resampling.
    mean0 : ndarray, shape (d,)
        Prior mean of the full state.
    P0 : ndarray, shape (d, d)
        Prior covariance of the full state (its nonlinear block positive definite).
    n_nonlinear : int
        Number of leading components sampled by particles.
    scheme : str
        Resampling scheme (:mod:`gravfg.estimators.resampling`).
    threshold : float
        Resample when ``N_eff < threshold * n``.

    Attributes
    ----------
    xn : ndarray, shape (n, n_nonlinear)
        Particles.
    ml : ndarray, shape (n, d - n_nonlinear)
        Each particle's linear mean.
    P : ndarray, shape (d - n_nonlinear, d - n_nonlinear)
        The shared linear covariance.
    logw : ndarray, shape (n,)
        Log-weights (unnormalised, max 0).
    """

    def __init__(
        self,
        n: int,
        rng: np.random.Generator,
        mean0: np.ndarray,
        P0: np.ndarray,
        n_nonlinear: int = N_NONLINEAR,
        scheme: str = "systematic",
        threshold: float = 0.5,
    ) -> None:
        mean0 = np.asarray(mean0, float)
        P0 = np.asarray(P0, float)
        d = mean0.size
        if int(n) < 2:
            raise ValueError(f"MarginalizedPF: n = {n!r}: expected at least 2 particles")
        if P0.shape != (d, d) or not np.all(np.isfinite(P0)):
            raise ValueError(f"MarginalizedPF: P0 has shape {P0.shape}: expected finite ({d}, {d})")
        if not 0 < n_nonlinear < d:
            raise ValueError(f"MarginalizedPF: n_nonlinear = {n_nonlinear}: expected 1..{d - 1}")
        self.n, self.rng, self.k = int(n), rng, int(n_nonlinear)
        self.scheme, self.threshold = scheme, float(threshold)
        k = self.k
        Pnn, Pln = P0[:k, :k], P0[k:, :k]
        L = _cholesky(Pnn, "the prior covariance of the nonlinear part")
        self.xn = mean0[:k] + rng.standard_normal((self.n, k)) @ L.T
        G = np.linalg.solve(Pnn, Pln.T).T  # P_ln P_nn^-1
        self.ml = mean0[k:] + (self.xn - mean0[:k]) @ G.T
        self.P = _sym(P0[k:, k:] - G @ Pln.T)
        self.logw = np.zeros(self.n)
        self._blocks = None  # (F, Q, its blocks): F is re-discretised once a minute, not a step
        self._buf = None  # the states and their predicted means, (2, d, n), reused
        self._c_rows = None  # (C, its non-zero entries) of the last linear measurement

    @property
    def logw(self) -> np.ndarray:
        """Log-weights (unnormalised, max 0), shape (n,)."""
        return self._logw

    @logw.setter
    def logw(self, value: np.ndarray) -> None:
        self._logw = value
        self._w = None

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (n,) (a copy: the caller may change it)."""
        return self._weights().copy()

    def _weights(self) -> np.ndarray:
        # asked for three to four times a shot (N_eff, the feedback's mean, the covariance):
        # computed once per change of the log-weights
        if self._w is None:
            w = np.exp(self._logw - self._logw.max())
            w /= w.sum()
            self._w = w
        return self._w

    def predict(self, F: np.ndarray, Q: np.ndarray, noise: np.ndarray | None = None) -> None:
        """Time update with the motion "measurement" of the linear part (in place).

        Draws each particle from ``N(F_nn x_n + F_nl m, S_nn)``, ``S_nn = F_nl P F_nl^T +
        Q_nn``, then conditions its linear mean on the drawn motion (module docstring).
        ``noise`` (n, n_nonlinear) standard normal draws; None draws them from ``rng``.
        """
        k = self.k
        b = self._blocks
        # by value, not identity: a caller may change its F in place between steps
        F, Q = np.asarray(F, float), np.asarray(Q, float)
        if b is None or not (_equal(b[0], F) and _equal(b[1], Q)):
            Fc, Qc = np.array(F), np.array(Q)
            Fb = tuple(np.ascontiguousarray(b) for b in (Fc[:k, :k], Fc[:k, k:], Fc[k:, :k],
                                                         Fc[k:, k:]))  # fmt: skip
            self._blocks = (Fc, Qc, Fb, (Qc[:k, :k], Qc[k:, :k], Qc[k:, k:]), _sparse_rows(Fc))
        Fnn, Fnl, Fln, Fll = self._blocks[2]
        Qnn, Qln, Qll = self._blocks[3]
        ok, Snn, L, K, P = _riccati_predict(self.P, Fnl, Fll, Qnn, Qln, Qll)
        if not ok:  # refused by LAPACK too, with the message; else its factor at the margin
            L = _cholesky(Snn, "the predicted covariance of the nonlinear part (S_nn)")
            PF = self.P @ Fnl.T
            K = np.linalg.solve(Snn, (Fll @ PF + Qln).T).T
            P = _sym(Fll @ self.P @ Fll.T + Qll - K @ Snn @ K.T)
        if noise is None:
            noise = self.rng.standard_normal((self.n, k))
        d = self._blocks[0].shape[0]
        if self._buf is None or self._buf.shape != (2, d, self.n):
            self._buf = np.empty((2, d, self.n))
        _predict_particles_sparse(self.xn, self.ml, *self._blocks[4], L, K, noise, self._buf)
        self.P = P

    def update_linear(self, C: np.ndarray, R: np.ndarray, z: np.ndarray) -> None:
        """Kalman update with ``z = C x_l + v``, ``v ~ N(0, R)``; reweights by the innovation.

        The gain and the covariance are shared (Joseph form); each particle's weight is
        multiplied by ``N(z; C m_i, C P C^T + R)`` (its innovation's likelihood).
        """
        C = np.ascontiguousarray(np.atleast_2d(np.asarray(C, float)))
        R = np.ascontiguousarray(np.atleast_2d(np.asarray(R, float)))
        z = np.atleast_1d(np.asarray(z, float))
        ok, K, Sinv, P = _riccati_update(self.P, C, R)
        if not ok:  # an innovation covariance that is not positive definite: LAPACK's solve
            S = _sym(C @ self.P @ C.T + R)
            K = np.ascontiguousarray(np.linalg.solve(S, C @ self.P).T)
            Sinv = np.linalg.inv(S)
            A = np.eye(self.P.shape[0]) - K @ C
            P = _sym(A @ self.P @ A.T + K @ R @ K.T)
        logw = self._logw
        if self._c_rows is None or not _equal(self._c_rows[0], C):  # the model's one C
            self._c_rows = (C.copy(), _sparse_rows(C))
        _update_particles_sparse(self.ml, logw, *self._c_rows[1], K, z, Sinv)
        self.P = P
        logw -= logw.max()
        self.logw = logw

    def reweight(self, ll: np.ndarray) -> bool:
        """Multiply the weights by ``exp(ll)``; False (weights kept) if every particle is -inf."""
        new = np.empty(self.n)
        if not _add_shifted(self._logw, np.asarray(ll, float), new):
            return False
        self.logw = new
        return True

    def effective_size(self) -> tuple[np.ndarray, float]:
        """The normalised weights and ``N_eff``."""
        w = self._weights()
        return w, 1.0 / float(np.sum(w * w))  # N_eff without BLAS (see the kernels)

    def resample_size(self, w: np.ndarray) -> int:
        """The next generation's count: the fixed ``n``."""
        return self.n

    def select(self, idx: np.ndarray) -> None:
        """Keep the particles ``idx`` and their linear means, with equal weights."""
        self.xn, self.ml = self.xn[idx], self.ml[idx]
        self.logw = np.zeros(self.n)

    def resample_if_needed(self) -> tuple[float, bool]:
        """Resample (particles and their linear means) when ``N_eff < threshold * n``."""
        w, n_eff = self.effective_size()
        return n_eff, resample_step(self, w, n_eff)

    def step(self, model, ctx, y=None, y_linear=None, noise=None) -> tuple[float, bool, bool]:
        """One model-driven step: predict, linear update, reweight by ``y``, resample.

        ``model.transition(ctx) -> (F, Q)``; ``model.linear_measurement(ctx, y_linear) -> (C,
        R, z)`` when ``y_linear`` is given; ``model.loglik(x_n, ctx, y)`` when ``y`` is given.

        Returns
        -------
        n_eff : float
        resampled, updated : bool
        """
        self.predict(*model.transition(ctx), noise)
        if y_linear is not None:
            self.update_linear(*model.linear_measurement(ctx, y_linear))
        updated = False
        if y is not None:
            updated = self.reweight(model.loglik(self.xn, ctx, y))
        n_eff, resampled = self.resample_if_needed()
        return n_eff, resampled, updated

    def shift(self, dn: np.ndarray, dl: np.ndarray) -> None:
        """Re-centre: subtract ``dn`` from every particle and ``dl`` from every linear mean."""
        _subtract_row(self.xn, np.asarray(dn, float))
        _subtract_row(self.ml, np.asarray(dl, float))

    def mean(self) -> np.ndarray:
        """Posterior mean of the full state, shape (d,)."""
        w = self._weights()
        return np.concatenate((_weighted_mean(w, self.xn), _weighted_mean(w, self.ml)))

    def covariance(self) -> np.ndarray:
        """Posterior covariance of the full state: the weighted spread plus ``P``."""
        w = self.weights
        x = np.hstack([self.xn, self.ml])
        dx = x - w @ x
        cov = (dx * w[:, None]).T @ dx
        cov[self.k :, self.k :] += self.P
        return _sym(cov)

    def position_covariance(self) -> np.ndarray:
        """Weighted covariance of the particles (the nonlinear part), shape (k, k)."""
        return _weighted_covariance(self._weights(), self.xn)


# Per-particle kernels (numba, one thread). The same algebra as numpy's matrix products over
# the particles, but without BLAS: on a shared 2-core machine OpenBLAS's threads contend with
# other processes and a (20,000 x 13) product or a dot of the weights took 10 ms, where these
# loops take a few hundred microseconds.


@njit(cache=True)
def _equal(a, b):
    """Whether the 2-D ``a`` and ``b`` have the same shape and elements (NaN unequal)."""
    if a.shape != b.shape:
        return False
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != b[i, j]:
                return False
    return True


def _sparse_rows(F: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``F``'s non-zero entries row by row (CSR: row pointers, columns, values).

    Half of the error model's entries are exact zeros (the biases' rows, the psi rows'
    position and velocity columns) and adding ``0 x`` leaves a sum unchanged.
    """
    rows, cols = np.nonzero(F)
    indptr = np.searchsorted(rows, np.arange(F.shape[0] + 1)).astype(np.int64)
    return indptr, cols.astype(np.int64), np.ascontiguousarray(F[rows, cols])


@njit(cache=True)
def _predict_particles_sparse(xn, ml, indptr, indices, values, L, K, noise, M):
    """:func:`_predict_particles` with ``F`` by its non-zero entries, particles innermost.

    Each particle's sums take the same terms in the same order (less the zero ones), so the
    result is the same to the bit (but the sign of a zero); running over the particles in
    the inner loop makes the sums independent chains instead of one latency-bound chain.
    ``M`` (2, d, n) scratch.
    """
    n, k = xn.shape
    d = M.shape[1]
    X = M[0]  # the states, transposed: each row contiguous over the particles
    for i in range(n):
        for b in range(k):
            X[b, i] = xn[i, b]
        for b in range(d - k):
            X[k + b, i] = ml[i, b]
    Y = M[1]
    for a in range(d):
        y = Y[a]
        for i in range(n):
            y[i] = 0.0
        for p in range(indptr[a], indptr[a + 1]):
            f = values[p]
            x = X[indices[p]]
            for i in range(n):
                y[i] += f * x[i]
    e = np.empty(k)
    for i in range(n):
        for a in range(k):
            acc = 0.0
            for b in range(a + 1):
                acc += L[a, b] * noise[i, b]
            e[a] = acc
        for a in range(k):
            xn[i, a] = Y[a, i] + e[a]
        for a in range(d - k):
            acc = Y[k + a, i]
            for b in range(k):
                acc += K[a, b] * e[b]
            ml[i, a] = acc


@njit(cache=True)
def _predict_particles(xn, ml, Fnn, Fnl, Fln, Fll, L, K, noise):
    """In place: ``x_n <- F_n [x_n; m] + L noise``, ``m <- F_l [x_n; m] + K L noise``.

    The dense reference of :func:`_predict_particles_sparse`.
    """
    n, k = xn.shape
    nl = ml.shape[1]
    mun = np.empty(k)
    mul = np.empty(nl)
    e = np.empty(k)
    for i in range(n):
        for a in range(k):
            acc = 0.0
            for b in range(k):
                acc += Fnn[a, b] * xn[i, b]
            for b in range(nl):
                acc += Fnl[a, b] * ml[i, b]
            mun[a] = acc
        for a in range(nl):
            acc = 0.0
            for b in range(k):
                acc += Fln[a, b] * xn[i, b]
            for b in range(nl):
                acc += Fll[a, b] * ml[i, b]
            mul[a] = acc
        for a in range(k):
            acc = 0.0
            for b in range(a + 1):
                acc += L[a, b] * noise[i, b]
            e[a] = acc
        for a in range(k):
            xn[i, a] = mun[a] + e[a]
        for a in range(nl):
            acc = mul[a]
            for b in range(k):
                acc += K[a, b] * e[b]
            ml[i, a] = acc


@njit(cache=True)
def _update_particles_sparse(ml, logw, indptr, indices, values, K, z, Sinv):
    """:func:`_update_particles` with ``C`` by its non-zero entries (:func:`_sparse_rows`).

    The altimeter reads two or three of the linear states: the innovation's sum takes their
    terms alone, in the same order (the same bits but the sign of a zero).
    """
    n, nl = ml.shape
    nz = z.shape[0]
    innov = np.empty(nz)
    for i in range(n):
        for a in range(nz):
            acc = z[a]
            for p in range(indptr[a], indptr[a + 1]):
                acc -= values[p] * ml[i, indices[p]]
            innov[a] = acc
        q = 0.0
        for a in range(nz):
            for b in range(nz):
                q += innov[a] * Sinv[a, b] * innov[b]
        logw[i] -= 0.5 * q
        for a in range(nl):
            acc = 0.0
            for b in range(nz):
                acc += K[a, b] * innov[b]
            ml[i, a] += acc


@njit(cache=True)
def _update_particles(ml, logw, C, K, z, Sinv):
    """In place: ``m <- m + K (z - C m)``, ``logw -= innov^T S^-1 innov / 2``.

    The dense reference of :func:`_update_particles_sparse`.
    """
    n, nl = ml.shape
    nz = z.shape[0]
    innov = np.empty(nz)
    for i in range(n):
        for a in range(nz):
            acc = z[a]
            for b in range(nl):
                acc -= C[a, b] * ml[i, b]
            innov[a] = acc
        q = 0.0
        for a in range(nz):
            for b in range(nz):
                q += innov[a] * Sinv[a, b] * innov[b]
        logw[i] -= 0.5 * q
        for a in range(nl):
            acc = 0.0
            for b in range(nz):
                acc += K[a, b] * innov[b]
            ml[i, a] += acc


@njit(cache=True)
def _cholesky_kernel(A):
    """Lower Cholesky factor of the small symmetric ``A``; ok False if not positive definite."""
    k = A.shape[0]
    L = np.zeros((k, k))
    for j in range(k):
        s = A[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        if not s > 0.0:  # NaN too
            return False, L
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, k):
            t = A[i, j]
            for m in range(j):
                t -= L[i, m] * L[j, m]
            L[i, j] = t / d
    return True, L


@njit(cache=True)
def _cholesky_solve_rows(L, B):
    """``B S^-1`` for ``S = L L^T`` symmetric: each row of ``B`` solved, shape of ``B``."""
    n, k = B.shape
    X = np.empty((n, k))
    y = np.empty(k)
    for r in range(n):
        for a in range(k):
            t = B[r, a]
            for m in range(a):
                t -= L[a, m] * y[m]
            y[a] = t / L[a, a]
        for a in range(k - 1, -1, -1):
            t = y[a]
            for m in range(a + 1, k):
                t -= L[m, a] * X[r, m]
            X[r, a] = t / L[a, a]
    return X


@njit(cache=True)
def _symmetrised(A):
    """``(A + A^T) / 2`` into a new array, as :func:`_sym`."""
    n = A.shape[0]
    out = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            out[a, b] = 0.5 * (A[a, b] + A[b, a])
    return out


@njit(cache=True)
def _mm(A, B):
    """``A @ B`` by loops (no BLAS: see the kernels' note)."""
    n, m = A.shape
    p = B.shape[1]
    out = np.empty((n, p))
    for a in range(n):
        for b in range(p):
            acc = 0.0
            for c in range(m):
                acc += A[a, c] * B[c, b]
            out[a, b] = acc
    return out


@njit(cache=True)
def _mm_t(A, B):
    """``A @ B^T`` by loops: :func:`_mm` on the transposed view (the same sums, in order)."""
    return _mm(A, B.T)


@njit(cache=True)
def _riccati_predict(P, Fnl, Fll, Qnn, Qln, Qll):
    """The shared covariance's time update and motion conditioning (module docstring).

    ``S_nn = F_nl P F_nl^T + Q_nn``, ``S_ln = F_ll P F_nl^T + Q_ln``, ``S_ll = F_ll P F_ll^T +
    Q_ll``, ``L = chol(S_nn)``, ``K = S_ln S_nn^-1``, ``P <- S_ll - K S_nn K^T``; symmetrised
    as :func:`_sym`. Returns ``(ok, S_nn, L, K, P)``, ok False when ``S_nn`` is not positive
    definite (``K`` and ``P`` then meaningless). Compiled: numpy's per-call overhead on the
    dozen small products and factorisations was ten times their arithmetic.
    """
    PF = _mm_t(P, Fnl)
    Snn = _symmetrised(_mm(Fnl, PF) + Qnn)
    ok, L = _cholesky_kernel(Snn)
    if not ok:
        return False, Snn, L, PF, P
    K = _cholesky_solve_rows(L, _mm(Fll, PF) + Qln)
    Sll = _mm_t(_mm(Fll, P), Fll) + Qll
    return True, Snn, L, K, _symmetrised(Sll - _mm_t(_mm(K, Snn), K))


@njit(cache=True)
def _riccati_update(P, C, R):
    """The shared covariance's measurement update (Joseph form) for ``z = C x_l + v``.

    ``S = C P C^T + R``, ``K = P C^T S^-1``, ``P <- A P A^T + K R K^T`` with ``A = I - K C``,
    symmetrised as :func:`_sym`. Returns ``(ok, K, S^-1, P)``, ok False when ``S`` is not
    positive definite (the caller then takes LAPACK's general solve).
    """
    CP = _mm(C, P)
    S = _symmetrised(_mm_t(CP, C) + R)
    ok, L = _cholesky_kernel(S)
    if not ok:
        return False, CP.T.copy(), S, P
    K = _cholesky_solve_rows(L, CP.T.copy())  # (P C^T) S^-1: P and S symmetric
    Sinv = _cholesky_solve_rows(L, np.eye(S.shape[0]))
    A = np.eye(P.shape[0]) - _mm(K, C)
    return True, K, Sinv, _symmetrised(_mm_t(_mm(A, P), A) + _mm_t(_mm(K, R), K))


@njit(cache=True)
def _add_shifted(logw, ll, out):
    """``out = (logw + ll) - max(logw + ll)``; False, ``out`` unset, if that max is not finite."""
    n = logw.shape[0]
    m = -np.inf
    for i in range(n):
        v = logw[i] + ll[i]
        out[i] = v
        if v > m or v != v:  # NaN wins, as numpy's max
            m = v
            if v != v:
                break
    if not np.isfinite(m):
        return False
    for i in range(n):
        out[i] -= m
    return True


@njit(cache=True)
def _weighted_mean(w, x):
    out = np.zeros(x.shape[1])
    for i in range(x.shape[0]):
        for a in range(x.shape[1]):
            out[a] += w[i] * x[i, a]
    return out


@njit(cache=True)
def _weighted_covariance(w, x):
    m = _weighted_mean(w, x)
    k = x.shape[1]
    out = np.zeros((k, k))
    for i in range(x.shape[0]):
        for a in range(k):
            da = x[i, a] - m[a]
            for b in range(a, k):
                out[a, b] += w[i] * da * (x[i, b] - m[b])
    for a in range(k):
        for b in range(a):
            out[a, b] = out[b, a]
    return out


def _sym(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + A.T)


def _cholesky(A: np.ndarray, what: str) -> np.ndarray:
    try:
        return np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"MarginalizedPF: {what} is not positive definite: {A.tolist()} (give the "
            "nonlinear part a prior and some process noise, e.g. mpf.sigma_pos_m > 0)"
        ) from None


@dataclass
class Interval:
    """What one model step needs of the running INS: its state at the step's start and ``dt``."""

    x: np.ndarray
    dt: float


#: Error states of the altimeter the model may append to the linear part, in this order, each
#: when ``mpf.altimeter_error = "states"`` and ``[altimeter]`` declares it (sigma > 0): the
#: per-flight bias (random constant) and the first-order Gauss-Markov error, m (height up).
ALTIMETER_STATES = ("alt_bias", "alt_markov")
#: Bias states in the body frame (the IMU's), the error model's bias columns rotated by the
#: INS attitude; False: NED biases (the bound's).
BODY_BIASES = True


class InsErrorMpfModel:
    """The INS error model for :class:`MarginalizedPF`: psi-angle dynamics, altimeter, shots.

    The state is :data:`gravfg.ins_errors.STATES` followed by :attr:`extra` (the altimeter's
    declared errors, :data:`ALTIMETER_STATES`), of which the first two components are the
    particles'.

    Parameters
    ----------
    scenario : Scenario
        ``[ins]`` noise densities, ``[altimeter]`` (``noise_m``; ``bias_m``,
        ``markov_sigma_m``, ``markov_tau_s`` under ``mpf.altimeter_error = "states"``),
        ``[gradiometer]``, ``[mpf]``.
    database : GravityDatabase
    map_model : GradientErrorModel, optional
        Required with ``mpf.map_error = "white"``.
    disturbance_walk : ndarray, shape (3,), optional
        Accelerometer-bias random walk (NED, m/s^2/sqrt(s)) standing for the unmodelled
        gravity disturbance (``mpf.gravity_disturbance = "process_noise"``,
        :func:`disturbance_bias_walk`); None: none.
    """

    def __init__(self, scenario: Scenario, database, map_model=None, disturbance_walk=None):
        self.scenario = scenario
        cfg = scenario.mpf
        g = scenario.gradiometer
        alt = scenario.altimeter
        self.shot = ShotLikelihood(g, database, cfg.map_error, map_model, cfg.shot_noise)
        self.jitter_var_per_s = cfg.sigma_pos_m**2 * g.rate_hz  # m^2 per second of flight
        self.alt_var = max(alt.noise_m, 1e-3) ** 2
        sig = {"alt_bias": alt.bias_m, "alt_markov": alt.markov_sigma_m}
        on = cfg.altimeter_error == "states"
        self.extra = tuple(n for n in ALTIMETER_STATES if on and sig[n] > 0)
        self.extra_sigma = np.array([sig[n] for n in self.extra], float)
        self.n_state = len(STATES) + len(self.extra)
        self.walk = None if disturbance_walk is None else np.asarray(disturbance_walk, float)
        self.body_biases = BODY_BIASES
        self.C_alt = np.zeros((1, self.n_state - N_NONLINEAR))
        self.C_alt[0, LIN_D] = -1.0  # h_alt - h_INS = -c_D + bias + markov + n
        self.C_alt[0, len(STATES) - N_NONLINEAR :] = 1.0

    def transition(self, ctx: Interval) -> tuple[np.ndarray, np.ndarray]:
        """``F, Q`` over ``ctx.dt`` along the INS state ``ctx.x``: jitter, walk, altimeter."""
        ins = self.scenario.ins
        x = ctx.x
        F15, Q15 = ins_error_model(
            ctx.dt,
            float(x[0]),
            ins.accel_noise_density,
            ins.gyro_noise_density,
            v_n=x[3:6],
            C_nb=x[6:15].reshape(3, 3) if self.body_biases else None,
        )
        n0, n = len(STATES), self.n_state
        F, Q = np.eye(n), np.zeros((n, n))
        F[:n0, :n0], Q[:n0, :n0] = F15, Q15
        Q[0, 0] += self.jitter_var_per_s * ctx.dt
        Q[1, 1] += self.jitter_var_per_s * ctx.dt
        if self.walk is not None:  # the bias walk's own variance (its drive of v over dt neglected)
            Q[9:12, 9:12] += np.diag(self.walk**2 * ctx.dt)
        for j, name in enumerate(self.extra):
            if name == "alt_markov":
                phi = math.exp(-ctx.dt / self.scenario.altimeter.markov_tau_s)
                F[n0 + j, n0 + j] = phi
                Q[n0 + j, n0 + j] = self.extra_sigma[j] ** 2 * (1.0 - phi * phi)
        return F, Q

    def initial_covariance(self, data: SensorData) -> np.ndarray:
        """Prior covariance of the whole state: :func:`initial_covariance` and the extras'."""
        P = np.zeros((self.n_state, self.n_state))
        P[: len(STATES), : len(STATES)] = initial_covariance(self.scenario, data)
        idx = np.arange(len(STATES), self.n_state)
        P[idx, idx] = self.extra_sigma**2
        return P

    def linear_measurement(self, ctx: Interval, h_alt: float):
        """The altimeter: ``(C, R, z)`` with ``z = h_alt - h_INS``."""
        return self.C_alt, np.array([[self.alt_var]]), np.array([h_alt - ctx.x[2]])

    def loglik(self, xn: np.ndarray, ctx: Interval, shot: tuple[float, float]) -> np.ndarray:
        """The PF's shot log-likelihood at the candidates ``INS + (dN, dE)``."""
        return self.shot.loglik(xn, ctx.x, shot[0], shot[1], j=shot[2] if len(shot) > 2 else None)


def disturbance_bias_walk(scenario: Scenario, data: SensorData, database) -> np.ndarray:
    """Accelerometer-bias random walk standing for the gravity disturbance the IMU feels.

    As the smoother's ``gravity_disturbance = "process_noise"``: ``sqrt(2 sigma^2 / tau)`` per
    axis, ``sigma`` the RMS of the map's own disturbance vector along the dead-reckoned route
    (:func:`gravfg.estimators.pf.dead_reckoned_route`; horizontal components pooled), ``tau =
    smoother.disturbance_distance_km / v`` at the initial ground speed
    (:func:`gravfg.maps.accuracy.disturbance_walk`). Returns NED, m/s^2/sqrt(s), shape (3,).
    """
    speed = max(math.hypot(data.x0[3], data.x0[4]), 1.0)
    return disturbance_walk(database, dead_reckoned_route(scenario, data), speed,
                            scenario.smoother.disturbance_distance_km * 1e3,
                            "mpf.gravity_disturbance")  # fmt: skip


def initial_covariance(scenario: Scenario, data: SensorData) -> np.ndarray:
    """Prior covariance of the 15-state correction (:data:`gravfg.ins_errors.STATES` order).

    The told sigmas (:func:`gravfg.estimators.ins.initial_sigmas`), the horizontal position at
    least ``pf.initial_sigma_pos_m``, and the level-flight bias sigmas of ``[ins]``.
    """
    told = initial_sigmas(scenario, data)
    pos = told["position"].copy()
    pos[:2] = np.maximum(pos[:2], scenario.pf.initial_sigma_pos_m)
    g0 = float(earth.normal_gravity(data.x0[0], data.x0[2]))
    sig_a, sig_g = scenario.ins.level_flight_bias_sigmas(g0)
    sig = np.r_[pos, told["velocity"], told["attitude"], sig_a, sig_g]
    # the told attitude error is a local-level one, psi is relative to the computed frame:
    # psi = phi - J dp (an INS levelled 10 km off has psi = 1.6 mrad and no acceleration error)
    M = np.eye(len(STATES))
    M[6:9, 0:3] = -level_rotation(float(data.x0[0]), float(data.x0[2]))
    return M @ np.diag(sig**2) @ M.T


def apply_feedback(x: np.ndarray, dn: np.ndarray, dl: np.ndarray) -> None:
    """Correct the packed INS state ``x`` in place by a correction (truth = INS + correction).

    ``dn`` (2,): north, east (m); ``dl`` the linear part (13,), of which the down position,
    the NED velocity and the psi angles are applied (zeros leave a part alone). The psi
    error ``psi`` has ``C_nb(INS) = exp(-[psi x]) C_nb(true)`` to first order, so a correction
    ``c = -psi`` is applied as ``C_nb <- exp(-[c x]) C_nb``.
    """
    lat, h = x[0], x[2]
    r_n, r_e = earth.radii_kernel(lat)
    x[0] += dn[0] / (r_n + h)
    x[1] += dn[1] / ((r_e + h) * math.cos(lat))
    x[2] -= dl[LIN_D]
    x[3:6] += dl[LIN_VEL]
    att = dl[LIN_ATT]
    if np.any(att):
        C = x[6:15].reshape(3, 3).copy()
        x[6:15] = (rotations._rodrigues(-att) @ C).ravel()


def feed_back(filt: MarginalizedPF, x: np.ndarray, fed: slice) -> None:
    """Feed the weighted mean correction back into the INS ``x`` and re-centre ``filt``.

    The mean position and the linear components ``fed`` (of the down position, velocity,
    psi; the altimeter's states never) are applied to the INS (:func:`apply_feedback`) and
    subtracted from every particle and linear mean, a change of variables that leaves each
    candidate unchanged. In the psi-angle model that change is not only the subtraction: the
    INS moved by ``dn`` with its ``C_nb`` kept has its computed frame rotated by ``J dn``
    (:func:`gravfg.ins_errors.level_rotation`), so each psi correction gains ``J dn``; without
    it a 10 km position correction leaves every candidate with a 1.6 mrad tilt it does not
    have, a 16 mm/s^2 acceleration (the cold start's fault, module docstring).
    """
    mean = filt.mean()
    k = filt.k
    dn = mean[:k]
    dl = np.zeros(mean.size - k)
    dl[fed] = mean[k:][fed]
    shift = dl.copy()
    shift[LIN_ATT] -= level_rotation(float(x[0]), float(x[2])) @ np.array([dn[0], dn[1], 0.0])
    apply_feedback(x, dn, dl)
    filt.shift(dn, shift)


def run_mpf(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    progress: Callable[[float], None] | None = None,
    *,
    map_model: GradientErrorModel | None = None,
) -> Estimate:
    """Run the MPF-aided INS over one flight.

    Parameters
    ----------
    scenario, data, database, rng, progress, map_model
        As for :func:`run_mpf_with_clouds`.

    Returns
    -------
    Estimate
        Per shot (plus ``t = 0``): the corrected INS position, the particles' horizontal
        covariance, the map's ``dg_z/dz`` at the estimate, and ``extra`` ``n_eff`` and
        ``resampled``.
    """
    est, _ = run_mpf_with_clouds(scenario, data, database, rng, None, progress, map_model=map_model)
    return est


def run_mpf_with_clouds(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    every_s: float | None = None,
    progress: Callable[[float], None] | None = None,
    *,
    map_model: GradientErrorModel | None = None,
    full_every_s: float | None = None,
) -> tuple[Estimate, list[Cloud]]:
    """Run the MPF and also return its cloud every ``every_s`` seconds of flight.

    As :func:`gravfg.estimators.pf.run_pf_with_clouds` for the PF (the smoothers' priors
    under ``smoother.prior_source = "mpf"``): each cloud is taken after the shot's feedback,
    the candidates ``INS + (dN, dE)`` at the INS's height, with the corrected INS state. The
    same ``rng`` gives exactly :func:`run_mpf`'s filter.

    Parameters
    ----------
    scenario : Scenario
        ``[mpf]`` settings, the sensors' constants, ``pf.initial_sigma_pos_m``.
    data : SensorData
        IMU, altimeter, shots, ``x0`` and its told sigmas (never the truth).
    database : GravityDatabase
        The navigation map.
    rng : numpy.random.Generator
        The filter's stream (``"mpf"`` of :func:`gravfg.streams.flight_streams`).
    progress : callable, optional
        ``progress(t_s)`` with the simulated time reached, every 60 shots.
    map_model : GradientErrorModel, optional
        The map's stated error for ``mpf.map_error = "white"``; by default
        :func:`gravfg.estimators.pf.route_map_error`. Unused under ``"ignore"``.
    every_s : float, optional
        Cloud spacing, s (default: no clouds).
    full_every_s : float, optional
        Keep the particles only at multiples of this (a multiple of ``every_s``), the INS
        state alone at the other clouds (default: the particles at every cloud).

    Returns
    -------
    estimate : Estimate
        As :func:`run_mpf`.
    clouds : list of Cloud
        At the shots whose time is a multiple of ``every_s``.
    """
    k_shot = shot_steps(data, "run_mpf")
    cfg = scenario.mpf
    if cfg.map_error != "ignore" and map_model is None:
        map_model = route_map_error(scenario, data, database)
    walk = None
    if cfg.gravity_disturbance == "process_noise":
        walk = disturbance_bias_walk(scenario, data, database)
    model = InsErrorMpfModel(
        scenario, database, map_model if cfg.map_error != "ignore" else None, walk
    )
    model.shot.axes = platform.estimator_axes(scenario, data, cfg.platform)
    filt = MarginalizedPF(
        cfg.particles,
        rng,
        np.zeros(model.n_state),
        model.initial_covariance(data),
        N_NONLINEAR,
        cfg.resampling,
        cfg.resample_threshold,
    )
    flight = MpfFlight(filt, model, data, FEEDBACK_LINEAR[cfg.feedback])
    return run_shots(
        flight, data, database, k_shot, every_s=every_s, full_every_s=full_every_s,
        progress=progress,
    )  # fmt: skip


class MpfFlight:
    """The MPF over one flight, for :func:`gravfg.estimators.driver.run_shots`.

    Between shots, one altimeter interval at a time: the INS *without* its altimeter loop (the
    filter takes the readings as measurements), the prediction with the error model
    re-discretised every :data:`MODEL_REFRESH_S`, and the altimeter's Kalman update.

    Parameters
    ----------
    filt : MarginalizedPF
    model : InsErrorMpfModel
    data : SensorData
    fed : slice
        Linear-part components fed back (:data:`FEEDBACK_LINEAR`).
    """

    def __init__(self, filt: MarginalizedPF, model, data: SensorData, fed: slice) -> None:
        self.filt, self.model, self.data, self.fed = filt, model, data, fed
        self.dt_alt = data.steps_per_alt * data.dt
        self.refresh = max(1, int(round(MODEL_REFRESH_S / self.dt_alt)))
        self.n_alt = 0  # altimeter intervals since the start
        self.no_loop = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=1.0)
        self.nan_alt = np.full(1, np.nan)
        self.FQ = None

    def advance(self, x: np.ndarray, k0: int, k1: int, j: int) -> None:
        """The INS and the filter from sample ``k0`` to ``k1``, one altimeter interval each."""
        d, spa, filt, dt_alt = self.data, self.data.steps_per_alt, self.filt, self.dt_alt
        for k in range(k0, k1, spa):
            if self.n_alt % self.refresh == 0:
                self.FQ = self.model.transition(Interval(x=x.copy(), dt=dt_alt))
            self.n_alt += 1
            strapdown.propagate(
                x, d.f_ib_b[k : k + spa], d.omega_ib_b[k : k + spa], d.dt, self.nan_alt,
                spa, self.no_loop,
            )  # fmt: skip
            filt.predict(*self.FQ)
            h_alt = d.alt_h[k // spa] if k // spa < d.alt_h.size else math.nan
            if math.isfinite(h_alt):
                filt.update_linear(*self.model.linear_measurement(Interval(x=x, dt=dt_alt), h_alt))

    def weigh(self, x: np.ndarray, shot: tuple | None) -> tuple[np.ndarray, float]:
        """Reweight by ``shot`` (None: failed); the normalised weights and ``N_eff``."""
        if shot is not None:
            ll = self.model.loglik(self.filt.xn, Interval(x=x, dt=self.dt_alt), shot)
            self.filt.reweight(ll)
        return self.filt.effective_size()

    def correct(self, x: np.ndarray) -> None:
        """Feed the estimate back into ``x`` and re-centre the particles."""
        feed_back(self.filt, x, self.fed)

    def position_covariance(self) -> np.ndarray:
        """The cloud's north/east covariance, m^2, shape (2, 2)."""
        return self.filt.position_covariance()

    def candidates(self, x: np.ndarray) -> np.ndarray:
        """Candidate positions (lat, lon, h at the INS's; rad, rad, m), shape (n, 3)."""
        return candidates(self.filt.xn, x)

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (n,)."""
        return self.filt.weights

    def epoch_extras(self) -> dict[str, float]:
        """None: the MPF reports no per-epoch diagnostics of its own."""
        return {}


def candidates(xn: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The particles' positions ``INS + (dN, dE)`` (lat, lon, h; rad, rad, m; at the INS's h).

    The metres-to-radians of :func:`apply_feedback`, at the INS's latitude.
    """
    lat, h = float(x[0]), float(x[2])
    r_n, r_e = earth.radii_kernel(lat)
    out = np.empty((xn.shape[0], 3))
    out[:, 0] = lat + xn[:, 0] / (r_n + h)
    out[:, 1] = x[1] + xn[:, 1] / ((r_e + h) * math.cos(lat))
    out[:, 2] = h
    return out
