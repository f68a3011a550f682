"""The paper's bootstrap particle filter (Phillips et al., section 4), vectorised over particles.

Each particle is a *correction* to the running INS solution,
``dX = (dN, dE, du, dv, dw, dpsi, dtheta, dphi)``: north and east position (m), body-axis
velocity (m/s) and heading/pitch/roll (rad). A particle's candidate navigation solution is the
INS solution plus its correction. Every shot:

1. the INS integrates the 100 Hz IMU over the interval (vertical held by the altimeter);
2. **predict** -- each correction moves with the simple kinematic model of the paper: the
   position correction integrates the velocity correction (rotated to NED with the INS
   attitude); velocity and attitude corrections carry over; then process noise sigma_pos,
   sigma_vel, sigma_att is added. (Letting the attitude correction also drive the velocity
   correction, ``d(dv_n)/dt = eps_n x f_n``, was tried and rejected: without the Schuler
   restoring term a 0.005 deg-per-shot tilt random walk spreads the cloud by kilometres, and
   the route-averaged error of the first two flights rose from 0.54 to 1.7 km.)
3. **reweight** -- the database gives dg_z/dz at every candidate position, hence a candidate
   ellipse; the weight is multiplied by ``exp(-d^2 / (2 sigma_S^2))`` with ``d`` the exact
   point-to-ellipse distance of the measured pair and ``sigma_S = sqrt(1/N + sigma_phi^2)``;
   failed shots leave the weights unchanged (the map's own error: ``pf.map_error``, below);
4. **resample** by the named scheme when ``N_eff < threshold * Np``;
5. **correct** -- the weighted-mean correction times the fixed gain alpha is applied to the INS
   and subtracted from every particle (re-centring), so candidates are unchanged by it. By
   default only the position and velocity parts are fed back (``pf.feedback``): the attitude
   corrections are carried and noised as in the paper, but nothing in the model informs them,
   and feeding their weighted mean back tilts the INS by a random walk (measured on the first
   paper's full route, flight 0: RMS 44.7 km with ``feedback = "all"`` against 0.70 km; the
   slow tier checks > 10 km and > 10 x).

The map's own error (``pf.map_error``)
-------------------------------------
Under ``[map_error] kind = "egm2008_error"`` the gradiometer measures the map plus EGM2008's
own error, which the map states (:func:`gravfg.maps.accuracy.stated_gradient_error`): at
3000 m about 4-6 E RMS in dg_z/dz with a 4 km half-value distance, against a shot that resolves
about 5 E. The statement is taken once per flight along the INS route dead-reckoned from
``data.x0`` (:func:`route_map_error`; never the truth). Its first-order Gauss-Markov form has
distance constant ``D = d_half / ln 2`` (about 5.3 km), so time constant ``tau = D / v`` at
the INS ground speed (53 s at 100 m/s) and one-shot correlation ``phi = exp(-v dt / D)``.

- ``"ignore"`` (default, the paper's): the likelihood above, bit for bit (no extra draw).
- ``"white"``: a map error ``dm`` moves ``dphi`` by ``k_phase dm`` and ``d`` by about
  ``d_signed_d_dphi k_phase dm``, so each particle's ``var(d) = sigma_S^2 + N_c
  (d_signed_d_dphi k_phase sigma_map)^2``, with the normaliser ``-log(var) / 2`` kept (it
  differs between particles). ``N_c = (1 + phi) / (1 - phi)`` (about ``2 tau / dt``, 106 for
  the realistic route) is the *equivalent white* inflation: white noise of that variance has
  the correlated error's spectral density at zero frequency, so a window much longer than
  ``tau`` carries the same information under both; plain white noise at ``sigma_map`` would
  count the ``~N_c`` shots that share one map error as independent.
- ``"markov"``: each particle carries a ninth column ``MAP``, its map offset ``m`` (s^-2),
  initial spread ``sigma_map``, propagated per shot as ``m <- phi m + sqrt(1 - phi^2)
  sigma_map w`` (the way MagNav.jl's filters carry a FOGM map-error state); the likelihood
  uses ``dg_z/dz(candidate) + m``. Resampling carries it with its particle; it is never fed
  back to the INS; ``Estimate.extra["map_offset_E"]`` is its weighted mean.

Measured on the realistic scenario shortened to 1800 s (``pf.map_error`` the only change, the
same sensor data for the three; RMS radial error and mean NEES (2 dof, 2 when consistent)
pooled over every epoch; wall time per flight on a shared 2-core machine):

=========  ======================  ======================  ============
option     3 flights (0-2)         10 flights (0-9)        s per flight
=========  ======================  ======================  ============
ignore     RMS 2123 m, NEES 31.8   RMS 1904 m, NEES 20.1   0.4 - 1.3
white      RMS  764 m, NEES 0.24   RMS  739 m, NEES 0.25   0.5 - 1.5
markov     RMS 1186 m, NEES 2.75   RMS 1177 m, NEES 1.68   0.5 - 1.5
=========  ======================  ======================  ============

The unaided INS on the same ten flights: RMS 707 m. "white"'s inflation, varied on the ten
flights: ``N_c`` = 1 (plain white) RMS 1763 m, NEES 9.8; 10: 1387 m, 2.5; ``tau / dt``: 904
m, 0.45; ``2 tau / dt`` (the one kept): 739 m, 0.25. Over 30 minutes the shots do not yet beat
the INS in this world: "white" helps by not being misled by the map (it leans on the INS),
not by matching better; the full route, where the INS drifts by kilometres, is not measured
here. "white" has the lowest error of the three on every one of the ten flights and is
conservative; "markov" is the nearest to consistent but spends particles on the ninth
dimension (its offset diffuses by ``sigma_map sqrt(1 - phi^2)``, about 1 E a shot) and errs
more; "ignore" is overconfident by an order of magnitude. Cost: a few per cent (the
dead-reckoned route and the statement, under 0.1 s, and one more noise column under
"markov"). Recommended for the realistic scenario: "white".

The model (correction dynamics and likelihood, :class:`CorrectionModel`) is kept apart from
the algorithm (weights, gain: :class:`BootstrapPF`) as in nchopin/particles; :class:`PfFlight`
carries both over a flight and :func:`gravfg.estimators.driver.run_shots`, the driver the MPF
shares, runs the loop over shots, resamples and collects the outputs. The filter reads only
the sensor data and the database, never the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gravfg import earth, platform, strapdown
from gravfg.config import Pf, Scenario
from gravfg.earth import rotations
from gravfg.estimators import modes, pf_loop
from gravfg.estimators.driver import Cloud, resample_step, run_shots, shot_steps
from gravfg.estimators.ins import initial_sigmas
from gravfg.estimators.likelihood import ShotLikelihood, candidate_positions
from gravfg.estimators.pf_kernels import N_STATE, _predict, _reweight, _subtract_row
from gravfg.estimators.resampling import effective_sample_size, kld_count
from gravfg.maps.accuracy import GradientErrorModel, stated_error
from gravfg.types import Estimate, SensorData
from gravfg.units import EOTVOS

POS, VEL, ATT = slice(0, 2), slice(2, 5), slice(5, 8)
#: Column of the map-offset state (s^-2) under ``pf.map_error = "markov"`` (then 9 columns).
MAP = 8
#: Spacing of the dead-reckoned route from which the map's stated error is taken, s.
ROUTE_SPACING_S = 60.0
#: Number of leading correction components fed back into the INS, per ``pf.feedback``.
FEEDBACK_PARTS = {"position": 2, "position_velocity": 5, "all": 8}
_DEFAULTS = Pf()  # the schema's [pf] defaults: the one source of the class's defaults


def euler_to_rotvec_matrix(C_nb: np.ndarray) -> np.ndarray:
    """Matrix mapping small (heading, pitch, roll) corrections to a NED rotation vector.

    With ``C_nb = Rz(psi) Ry(theta) Rx(phi)``, a change ``(dpsi, dtheta, dphi)`` rotates the body
    by ``eps_n = dpsi z + dtheta Rz(psi) y + dphi Rz(psi) Ry(theta) x`` to first order.

    Returns
    -------
    ndarray, shape (3, 3)
        Columns: NED axes of the heading, pitch and roll corrections.
    """
    # the yaw and pitch of rotations.euler_from_C_nb, the same ufuncs, without its roll and
    # stacking (a third of a correction's time)
    yaw = np.arctan2(C_nb[1, 0], C_nb[0, 0])
    pitch = -np.arcsin(np.clip(C_nb[2, 0], -1.0, 1.0))
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    return np.array([[0.0, -sy, cy * cp], [0.0, cy, sy * cp], [1.0, 0.0, -sp]])


def dead_reckoned_route(scenario: Scenario, data: SensorData) -> np.ndarray:
    """The unaided INS route from ``data.x0``, every ``ROUTE_SPACING_S`` s, shape (m, 3).

    What the filter knows of where it will fly before any shot: the estimator's own
    information (the sensor data), never the truth.
    """
    loop = strapdown.AltimeterLoop(
        interval_s=1.0 / scenario.altimeter.rate_hz,
        time_constant_s=scenario.altimeter.loop_time_constant_s,
    )
    x = data.x0.copy()
    spe = max(1, int(round(ROUTE_SPACING_S / data.dt / data.steps_per_alt))) * data.steps_per_alt
    n = (data.f_ib_b.shape[0] // spe) * spe
    states = strapdown.propagate(
        x, data.f_ib_b[:n], data.omega_ib_b[:n], data.dt, data.alt_h, data.steps_per_alt, loop, spe
    )
    states = np.vstack([data.x0[None], states])
    return np.ascontiguousarray(states[:, 0:3])


def route_map_error(scenario: Scenario, data: SensorData, database) -> GradientErrorModel:
    """The navigation map's stated ``dg_z/dz`` error along the dead-reckoned route.

    :func:`gravfg.maps.accuracy.stated_error` of ``database`` over
    :func:`dead_reckoned_route`, as the scenario's ``[map]`` states it; once per
    flight (the statistics vary over hundreds of kilometres, the INS drifts by a few).
    """
    return stated_error(scenario.map, database, dead_reckoned_route(scenario, data))


@dataclass
class CorrectionModel:
    """State-space model of the corrections: dynamics and gradiometer likelihood.

    Parameters
    ----------
    scenario : Scenario
        Supplies the PF process noise, the gradiometer constants and ``pf.map_error``.
    database : GravityDatabase
        The navigation map.
    map_model : GradientErrorModel, optional
        The map's stated error (:func:`route_map_error`); required unless ``pf.map_error`` is
        ``"ignore"``.

    Under ``"markov"`` each particle carries a ninth column, ``MAP``: the map's
    offset ``m`` (s^-2), first-order Gauss-Markov in flown distance (constant
    ``map_model.markov_distance_m``), stationary spread ``map_model.sigma``.
    """

    scenario: Scenario
    database: object
    map_model: GradientErrorModel | None = None

    def __post_init__(self) -> None:
        pf = self.scenario.pf
        self.sig = np.array(
            [pf.sigma_pos_m] * 2 + [pf.sigma_vel_mps] * 3 + [math.radians(pf.sigma_att_deg)] * 3
        )
        self.shot = ShotLikelihood(
            self.scenario.gradiometer, self.database, pf.map_error, self.map_model
        )
        self.k_phase = self.shot.k_phase
        self.sigma_s = self.shot.sigma_s
        self.bias = self.shot.bias
        self.map_error = pf.map_error
        self.n_state = N_STATE + (self.map_error == "markov")
        self.shot_interval_s = self.shot.shot_interval_s

    def initial(self, n: int, rng: np.random.Generator, told: dict | None = None) -> np.ndarray:
        """Initial corrections, shape (n, ``n_state``).

        Position spread ``initial_sigma_pos_m``, the rest one step of process noise (the
        paper starts perfectly aligned); each component at least the sigma the PF is told for
        the initial state (``told``: :func:`gravfg.estimators.ins.initial_sigmas`), so a
        realistic alignment error (a 1 mrad heading) lies inside the cloud. The paper's told
        sigmas are all below the PF's own, which it keeps unchanged.
        """
        sig = self.sig.copy()
        sig[POS] = self.scenario.pf.initial_sigma_pos_m
        if told is not None:
            floor = np.r_[told["position"][:2], told["velocity"], told["attitude"]]
            sig = np.maximum(sig, floor)
        p = rng.standard_normal((n, N_STATE)) * sig
        if self.n_state > N_STATE:  # the map offset, drawn after: the rest as under "ignore"
            m = rng.standard_normal(n) * self.map_model.sigma
            p = np.column_stack([p, m])
        return p

    def phi(self, x: np.ndarray, dt: float) -> float:
        """Map-error correlation over one step: ``exp(-v dt / D)``, ``v`` the INS ground speed."""
        return float(self.map_model.step_correlation(math.hypot(x[3], x[4]) * dt))

    def predict(self, p: np.ndarray, x: np.ndarray, dt: float, noise: np.ndarray) -> None:
        """Propagate corrections ``p`` (in place) over ``dt`` given the INS state ``x``.

        ``noise`` has ``n_state`` columns; under ``"markov"`` its last drives the map offset,
        ``m <- phi m + sqrt(1 - phi^2) sigma_map w``.
        """
        _predict(p, x[6:15].reshape(3, 3), dt, noise, self.sig)
        if self.n_state > N_STATE:
            phi = self.phi(x, dt)
            p[:, MAP] *= phi
            p[:, MAP] += math.sqrt(1.0 - phi * phi) * self.map_model.sigma * noise[:, MAP]

    def candidates(self, p: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude (rad) of each particle's candidate position."""
        return candidate_positions(p, x)

    def white_variance(self, d_signed_d_dphi: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Per-particle variance of ``d`` under ``"white"``, normalised signal units squared.

        ``sigma_S^2 + N_c (d_signed_d_dphi k_phase sigma_map)^2``: a map error ``dm`` moves
        ``dphi`` by ``k_phase dm`` and ``d`` by ``d_signed_d_dphi k_phase dm`` to first order,
        and ``N_c`` (:meth:`GradientErrorModel.white_inflation` over the nominal shot interval
        at the INS ground speed) spreads the information of the correlated error's ``N_c``
        shots over each of them.
        """
        return self.shot.white_variance(d_signed_d_dphi, x)

    def loglik(
        self, p: np.ndarray, x: np.ndarray, s0: float, s1: float, j: int | None = None
    ) -> np.ndarray:
        """Log-likelihood of a shot ``(s0, s1)`` (index ``j``) for each particle (-inf off map).

        ``"ignore"``: ``-d^2 / (2 sigma_S^2)``; ``"white"``: ``-d^2 / (2 var) - log(var /
        sigma_S^2) / 2`` with :meth:`white_variance` (it differs between particles, so the
        normaliser stays); ``"markov"``: the first with each particle's ``dg_z/dz + m``.
        """
        offset = p[:, MAP] if self.map_error == "markov" else None
        return self.shot.loglik(p, x, s0, s1, offset, j=j)


def apply_correction(x: np.ndarray, dx: np.ndarray) -> None:
    """Add a correction ``dx`` (8,) to the packed INS state ``x`` in place."""
    lat, h = x[0], x[2]
    r_n, r_e = earth.radii_kernel(lat)
    C = x[6:15].reshape(3, 3).copy()
    x[0] += dx[0] / (r_n + h)
    x[1] += dx[1] / ((r_e + h) * math.cos(lat))
    x[3:6] += C @ dx[VEL]
    eps = euler_to_rotvec_matrix(C) @ dx[ATT]
    x[6:15] = (rotations._rodrigues(eps) @ C).ravel()


@dataclass(frozen=True)
class KldRule:
    """The adaptive particle count: Fox's KLD-sampling over north/east position bins.

    Attributes
    ----------
    n_min, n_max : int
        Fewest particles (the converged cloud: the paper's 500) and most (the first, ambiguous
        shots of a cold start).
    bin_m : float
        Bin size in north and east, m. Fox bins the whole state; only the position is binned
        here, because the position is what the map makes multi-modal (velocity and attitude
        corrections are carried, not measured).
    epsilon, quantile : float
        Fox's bound on the Kullback-Leibler error of the sample and its probability.
    """

    n_min: int
    n_max: int
    bin_m: float = _DEFAULTS.kld_bin_m
    epsilon: float = _DEFAULTS.kld_epsilon
    quantile: float = _DEFAULTS.kld_quantile

    @classmethod
    def from_config(cls, pf: Pf) -> KldRule | None:
        """The scenario's rule, or None for the paper's fixed count."""
        if not pf.adaptive:
            return None
        return cls(pf.particles, pf.particles_max, pf.kld_bin_m, pf.kld_epsilon, pf.kld_quantile)

    def count(self, w: np.ndarray, p: np.ndarray, rng: np.random.Generator) -> int:
        """Particles for the next generation of the weighted cloud ``(w, p)``."""
        ij = np.floor(p[:, POS] / self.bin_m).astype(np.int64)
        bins = ij[:, 0] * 4_000_003 + ij[:, 1]  # distinct for |index| < 2e6 (1000 km bins)
        return kld_count(w, bins, rng, self.n_min, self.n_max, self.epsilon, self.quantile)


@dataclass
class PfStep:
    """Diagnostics of one filter step."""

    n_eff: float
    resampled: bool
    updated: bool


class BootstrapPF:
    """The algorithm: weights, resampling and the fixed-gain correction.

    Parameters
    ----------
    model : CorrectionModel
    n : int
        Number of particles.
    rng : numpy.random.Generator
    scheme : str
        Resampling scheme (see :mod:`gravfg.estimators.resampling`).
    threshold : float
        Resample when ``N_eff < threshold * n``.
    gain : float
        Fixed gain alpha of the correction.
    feedback : str
        Parts of the weighted-mean correction fed back into the INS: ``"position"``,
        ``"position_velocity"`` or ``"all"`` (attitude too, which drifts: see the module
        docstring).
    kld : KldRule, optional
        Adapt the particle count at every resampling (start with ``kld.n_max``; ``n`` is
        then ignored); default the fixed count ``n``.

    The defaults of ``scheme``, ``threshold``, ``gain`` and ``feedback`` are the scenario
    schema's (:class:`gravfg.config.Pf`: ``resampling``, ``resample_threshold``, ``gain``,
    ``feedback``).
    """

    def __init__(
        self,
        model,
        n,
        rng,
        scheme=_DEFAULTS.resampling,
        threshold=_DEFAULTS.resample_threshold,
        gain=_DEFAULTS.gain,
        feedback=_DEFAULTS.feedback,
        told=None,
        kld: KldRule | None = None,
    ):
        if feedback not in FEEDBACK_PARTS:
            raise ValueError(f"feedback = {feedback!r}: expected one of {list(FEEDBACK_PARTS)}")
        self.kld = kld
        if kld is not None:
            n = kld.n_max
        self.model, self.n, self.rng = model, n, rng
        self.scheme, self.threshold, self.gain = scheme, threshold, gain
        # the map offset (markov) is never fed back: it is not a correction of the INS
        self.mask = np.zeros(getattr(model, "n_state", N_STATE))
        self.mask[: FEEDBACK_PARTS[feedback]] = 1.0
        # a model of the plain protocol, initial(n, rng), works when no sigmas are told
        self.p = model.initial(n, rng) if told is None else model.initial(n, rng, told)
        self.logw = np.full(n, -math.log(n))
        self._w = np.full(n, 1.0 / n)  # the weights :meth:`correct` uses, set by weigh/select

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (n,)."""
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def predict(self, x: np.ndarray, dt: float, noise: np.ndarray) -> None:
        """Propagate the particles over ``dt`` given the INS state ``x`` (the model's dynamics)."""
        self.model.predict(self.p, x, dt, noise)

    def weigh(self, x: np.ndarray, shot: tuple | None) -> tuple[np.ndarray, float, bool]:
        """Reweight by ``shot`` ``(s0, s1[, j])``; the normalised weights, ``N_eff``, updated.

        With ``shot`` None, or every particle off the map, the weights are kept (and
        ``updated`` is False).
        """
        w = np.empty(self.n)
        updated = False
        if shot is not None:
            updated = _reweight(self.logw, self.model.loglik(self.p, x, *shot), w)
        if not updated:
            _reweight(self.logw, np.zeros(self.n), w)
        self._w = w
        return w, effective_sample_size(w), updated

    def resample_size(self, w: np.ndarray) -> int:
        """The next generation's count: the KLD rule's, or the fixed ``n``."""
        return self.n if self.kld is None else self.kld.count(w, self.p, self.rng)

    def select(self, idx: np.ndarray) -> None:
        """Keep the particles ``idx`` with equal weights."""
        self.n = idx.size
        self.p = self.p[idx]
        self.logw = np.full(self.n, -math.log(self.n))
        self._w = np.full(self.n, 1.0 / self.n)

    def correct(self, x: np.ndarray) -> None:
        """Apply ``gain`` times the weighted-mean correction to ``x``; re-centre the particles."""
        dx = self.gain * (self._w @ self.p) * self.mask
        apply_correction(x, dx)
        _subtract_row(self.p, dx)

    def step(self, x, dt, shot: tuple[float, float] | None, noise) -> PfStep:
        """Predict, reweight (unless ``shot`` is None), resample and correct ``x`` in place."""
        self.predict(x, dt, noise)
        w, n_eff, updated = self.weigh(x, shot)
        resampled = resample_step(self, w, n_eff)
        self.correct(x)
        return PfStep(n_eff=n_eff, resampled=resampled, updated=updated)

    def position_covariance(self) -> np.ndarray:
        """Weighted second moment of candidate positions about the corrected INS, m^2 (2, 2)."""
        w = self.weights
        d = self.p[:, POS]
        return (d * w[:, None]).T @ d


def run_pf(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    progress=None,
    *,
    map_model: GradientErrorModel | None = None,
) -> Estimate:
    """Run the paper's PF-corrected INS over one flight.

    ``progress(t_s)``, if given, is called with the simulated time reached (every 60 shots).
    ``map_model`` as for :func:`run_pf_with_clouds`.

    Returns
    -------
    Estimate
        1 Hz corrected INS positions, the particle cloud's position covariance, the database
        gradient at the estimate, and diagnostics ``n_eff`` and ``resampled`` (and under
        ``pf.map_error = "markov"`` the weighted mean map offset ``map_offset_E``).
    """
    est, _ = run_pf_with_clouds(
        scenario, data, database, rng, progress=progress, map_model=map_model
    )
    return est


def run_pf_with_clouds(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    every_s: float | None = None,
    progress=None,
    *,
    map_model: GradientErrorModel | None = None,
    full_every_s: float | None = None,
    compiled: bool = True,
) -> tuple[Estimate, list[Cloud]]:
    """Run the PF and also return its cloud every ``every_s`` seconds of flight.

    Parameters
    ----------
    scenario, data, database, rng
        As for :func:`run_pf`; the same ``rng`` gives exactly the same filter.
    every_s : float, optional
        Cloud spacing, s (default: no clouds).
    progress : callable, optional
        ``progress(t_s)`` with the simulated time reached, every 60 shots.
    map_model : GradientErrorModel, optional
        The map's stated error for ``pf.map_error`` ``"white"`` or ``"markov"``; by default
        :func:`route_map_error` (the map's statement along the dead-reckoned route). Unused
        under ``"ignore"``.
    full_every_s : float, optional
        Keep the particles only at multiples of this (a multiple of ``every_s``), the INS
        state alone at the other clouds (default: the particles at every cloud). A 20,000
        particle cloud is 640 kB; the smoother needs it once a minute, the state every second.
    compiled : bool
        Run the loop over shots in one compiled kernel (:mod:`gravfg.estimators.pf_loop`)
        when it serves the configuration (default); False: always the reference loop,
        :func:`gravfg.estimators.driver.run_shots`. The two draw the same random stream.

    Returns
    -------
    estimate : Estimate
    clouds : list of Cloud
        At the shots whose time is a multiple of ``every_s``.
    """
    k_shot = shot_steps(data, "run_pf")
    cfg = scenario.pf
    if cfg.map_error != "ignore" and map_model is None:
        map_model = route_map_error(scenario, data, database)
    model = CorrectionModel(scenario, database, map_model if cfg.map_error != "ignore" else None)
    model.shot.axes = platform.estimator_axes(scenario, data, cfg.platform)
    kld = KldRule.from_config(cfg)
    # a copy of the filter's stream ahead of its first draw: the fits leave the filter unchanged
    diag_rng = modes.diagnostics_rng(rng) if cfg.mode_diagnostics_s > 0 else None
    pf = BootstrapPF(
        model, cfg.particles, rng, cfg.resampling, cfg.resample_threshold, cfg.gain, cfg.feedback,
        told=initial_sigmas(scenario, data), kld=kld,
    )  # fmt: skip
    loop = strapdown.AltimeterLoop(
        interval_s=1.0 / scenario.altimeter.rate_hz,
        time_constant_s=scenario.altimeter.loop_time_constant_s,
    )
    flight = PfFlight(pf, data, loop, k_shot.size)
    run = run_shots
    if compiled and pf_loop.reference_reason(flight, database) is None:
        run = pf_loop.run_compiled
    return run(
        flight, data, database, k_shot,
        every_s=every_s, full_every_s=full_every_s, progress=progress,
        modes_s=cfg.mode_diagnostics_s, modes_rng=diag_rng,
        k_mix=scenario.smoother.mixture_components,
    )  # fmt: skip


class PfFlight:
    """The bootstrap PF over one flight, for :func:`gravfg.estimators.driver.run_shots`.

    The INS runs with its altimeter loop; the process noise is drawn in blocks of
    :attr:`BLOCK` shots (one shot at a time when the KLD rule changes the count).

    Parameters
    ----------
    filt : BootstrapPF
    data : SensorData
    loop : strapdown.AltimeterLoop
    m : int
        Number of shots.
    """

    #: Shots per block of pre-drawn process noise.
    BLOCK = 256

    def __init__(self, filt: BootstrapPF, data: SensorData, loop, m: int) -> None:
        self.filt, self.data, self.loop, self.m = filt, data, loop, m
        self.n_state = getattr(filt.model, "n_state", N_STATE)
        self.markov = self.n_state > N_STATE
        self._block = None

    def _noise(self, j: int) -> np.ndarray:
        f = self.filt
        if f.kld is not None:  # the count changes: draw this shot's noise alone
            return f.rng.standard_normal((1, f.n, self.n_state))[0]
        if j % self.BLOCK == 0:
            self._block = f.rng.standard_normal((min(self.BLOCK, self.m - j), f.n, self.n_state))
        return self._block[j % self.BLOCK]

    def advance(self, x: np.ndarray, k0: int, k1: int, j: int) -> None:
        """The INS (with its altimeter loop) and the particles from sample ``k0`` to ``k1``."""
        d, spa = self.data, self.data.steps_per_alt
        noise = self._noise(j)
        strapdown.propagate(
            x, d.f_ib_b[k0:k1], d.omega_ib_b[k0:k1], d.dt, d.alt_h[k0 // spa : k1 // spa], spa,
            self.loop,
        )  # fmt: skip
        self.filt.predict(x, (k1 - k0) * d.dt, noise)

    def weigh(self, x: np.ndarray, shot: tuple | None) -> tuple[np.ndarray, float]:
        """Reweight by ``shot`` (None: failed); the normalised weights and ``N_eff``."""
        w, n_eff, _ = self.filt.weigh(x, shot)
        return w, n_eff

    def correct(self, x: np.ndarray) -> None:
        """Feed the estimate back into ``x`` and re-centre the particles."""
        self.filt.correct(x)

    def position_covariance(self) -> np.ndarray:
        """The cloud's north/east covariance, m^2, shape (2, 2)."""
        return self.filt.position_covariance()

    def candidates(self, x: np.ndarray) -> np.ndarray:
        """Candidate positions (lat, lon, h at the INS's; rad, rad, m), shape (n, 3)."""
        lat, lon = self.filt.model.candidates(self.filt.p, x)
        return np.stack([lat, lon, np.full(lat.size, x[2])], axis=-1)

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights, shape (n,)."""
        return self.filt.weights

    def epoch_extras(self) -> dict[str, float]:
        """``n_particles`` under the KLD rule, ``map_offset_E`` under ``"markov"``."""
        out = {}
        if self.filt.kld is not None:
            out["n_particles"] = self.filt.n
        if self.markov:
            out["map_offset_E"] = (self.filt.weights @ self.filt.p[:, MAP]) / EOTVOS
        return out
