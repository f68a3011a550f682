"""PF -> smoother: the particle filter's clouds as multi-modal (max-mixture) position priors.

The paper's PF runs first, on the same sensor data. Every ``smoother.prior_interval_s`` (K)
seconds its weighted cloud is summarised by :meth:`gravfg.factors.GaussianMixture2D.from_particles`
(at most ``smoother.mixture_components`` components) and attached to that keyframe as a
max-mixture prior. The PF's corrected INS state at every keyframe also initialises the batch
solve.

Which filter: ``smoother.prior_source`` (``"pf"``, the default: the bootstrap PF of ``[pf]``,
:func:`gravfg.estimators.pf.run_pf_with_clouds`; ``"mpf"``: the marginalised PF of ``[mpf]``,
:func:`gravfg.estimators.mpf.run_mpf_with_clouds`). Both hand over the same things: the
cloud every K s, the corrected INS state at every keyframe, the estimate. The MPF's cloud
holds the horizontal position only (its linear part is one Gaussian shared by every
particle); its process noise is ``mpf.sigma_pos_m`` (5 m a shot) against the PF's 25 m, so
its clouds remember more shots, which the inflation below must cover. Measured, the batch on
``cold_start_paper`` flights 0-9: PF priors 355 m, mean NEES 2.29, 4.5 % of epochs outside its
99 % ellipse; MPF priors at the same tenfold inflation 344 m, NEES 4.89, 15.6 % (over-
confident: double counting); MPF priors inflated x100 336 m, NEES 2.11, 2.3 %. On ``cold_start``
(20 flights, x10): PF 1993 m / 1.78, MPF 2029 m / 1.86, both converged 0.20.

Double counting (docs/modelling.md: PF priors in the smoother)
    A cloud at time t summarises the shots the PF has seen, and those same shots enter the graph
    again through the gradiometer factors; consecutive clouds also share most of their shots.
    Choice: the mixture's covariances are inflated by ``inflation`` (default
    ``scenario.smoother.prior_inflation``), so a prior counts as ``1 / inflation`` of the PF's
    information.
    The PF's process noise (25 m per shot) limits its memory to its last few hundred shots, so
    the information it holds is at most that of the shots since the previous prior plus the
    correlated remainder; with K = 60 s and the PF's few-hundred-shot memory, a factor of order
    ten leaves the priors as mode selectors and weak anchors while the gradiometer factors carry
    the information. The effect on NEES is measured in tests/test_smoother_e2e.py and
    bench/bench_smoother.py (``inflation = 1``: the smoother is over-confident and pulled
    onto the PF's errors; see the report of the session that added this module).

Random numbers
    Every estimator of a flight keeps its own stream (:func:`gravfg.streams.flight_streams`):
    the registry hands each one a fresh copy of its stream, and no estimator advances another's,
    so no estimator's output depends on which others run or in what order.

    The priors' filter is the flight's filter of that name: in the paper's system one PF per
    flight supplies the graph's priors. It runs on that filter's own estimator stream
    (``"pf"``, or ``"mpf"`` under ``smoother.prior_source = "mpf"``; the registry hands it to
    the smoothers as ``filter_rng``), copied, never advanced. Its run is cached
    (:func:`filter_run`, keyed by the stream's state and the keyframe and prior intervals):
    when the flight's PF (MPF) estimator runs it fills the cache with its clouds and the
    smoothers reuse them; a smoother run without it runs the same filter itself, on the same
    stream, with the same result; a flight's second smoother reuses the first one's run. The
    filter's estimate does not depend on whether clouds are collected.

    The mixture fits keep the smoother's own stream (``"smoother"``): its ``rng`` is copied,
    never advanced, and split with ``Generator.spawn`` (:func:`split_rng`); the second child
    fits the mixtures, so the ``isam2`` and ``batch`` estimators of one flight see the same
    mixtures whatever their order. A direct caller that gives no ``filter_rng`` gets the
    filter on the first child of that split: the smoother's stream alone then sets its
    whole output.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gravfg.config import Scenario
from gravfg.estimators.mpf import run_mpf_with_clouds
from gravfg.estimators.pf import run_pf_with_clouds
from gravfg.factors import GaussianMixture2D
from gravfg.types import Estimate, SensorData


@dataclass
class PfPriors:
    """What the PF hands to the smoother.

    Attributes
    ----------
    estimate : Estimate
        The PF's own 1 Hz estimate.
    t_key : ndarray, shape (n,)
        Keyframe times, s.
    x_key : ndarray, shape (n, 15)
        The PF-corrected INS state at each keyframe (packed, see :mod:`gravfg.strapdown`).
    prior_index : list of int
        Keyframe index of each prior.
    mixtures : list of GaussianMixture2D
        One per prior.
    inflation : float
        Covariance inflation applied when the priors enter the graph.
    """

    estimate: Estimate
    t_key: np.ndarray
    x_key: np.ndarray
    prior_index: list
    mixtures: list
    inflation: float


def _check_rng(name: str, rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name} = {rng!r}: expected a numpy.random.Generator")


def _rng_key(rng: np.random.Generator) -> tuple:
    """What a generator's draws depend on: its state and, for ``spawn``, its seed sequence."""
    ss = getattr(rng.bit_generator, "seed_seq", None)
    spawned = None
    if ss is not None:
        spawned = (repr(ss.entropy), tuple(ss.spawn_key), ss.n_children_spawned)
    return repr(rng.bit_generator.state), spawned


def split_rng(rng: np.random.Generator) -> tuple[np.random.Generator, np.random.Generator]:
    """Two independent generators derived from a *copy* of ``rng`` (``rng`` is not advanced)."""
    _check_rng("rng", rng)
    a, b = copy.deepcopy(rng).spawn(2)
    return a, b


#: The last filter run and what it was run on (strong references: no id can be reused while
#: cached). The flight's PF (MPF) estimator and both smoothers share it: one filter run per
#: flight, which a cold start's 20,000 particles make the largest part of the smoothers' cost.
_LAST_RUN: list = []


#: The last priors built and what from: the mixture fits of a flight's PF clouds (0.6 s per
#: 1200 s of flight) are made once for both smoothers (the fits' generator is a fresh copy of
#: the same stream at every call, so a second fit would give the same mixtures). Shared:
#: callers must not modify it.
_LAST_PRIORS: list = []


#: The filters that may give the priors (``smoother.prior_source``), each as
#: ``run(scenario, data, database, rng, every_s=..., full_every_s=...) -> (Estimate, clouds)``.
PRIOR_SOURCES = {"pf": run_pf_with_clouds, "mpf": run_mpf_with_clouds}


def filter_run(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    *,
    keyframe_interval_s: float | None = None,
    prior_interval_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[Estimate, list]:
    """The prior-source filter's estimate and clouds, run once per flight and prior setup.

    The filter is ``smoother.prior_source``'s, on ``rng``: the same filter as the flight's
    estimator of that name on the same stream (module docstring). The result is cached: a
    second call on the same scenario, data, database, stream state and intervals returns it.

    Parameters
    ----------
    scenario : Scenario
    data : SensorData
    database : GravityDatabase
    rng : numpy.random.Generator
        The filter's stream (copied, not advanced).
    keyframe_interval_s, prior_interval_s : float, optional
        The clouds' spacing: the corrected INS state every keyframe, the particles every
        prior interval (default ``scenario.smoother``'s).
    progress : callable, optional
        ``progress(t_s)``: the simulated time the filter has reached (when it runs).

    Returns
    -------
    estimate : Estimate
        The filter's own estimate (shared with the cache: do not modify it).
    clouds : list of Cloud
    """
    _check_rng("rng", rng)
    cfg = scenario.smoother
    kf = float(keyframe_interval_s or cfg.keyframe_interval_s)
    K = float(prior_interval_s or cfg.prior_interval_s)
    source = cfg.prior_source
    key = (source, _rng_key(rng), kf, K)
    for sc, d, db, k, run in _LAST_RUN:
        if sc is scenario and d is data and db is database and k == key:
            return run
    run = PRIOR_SOURCES[source](scenario, data, database, copy.deepcopy(rng), every_s=kf,
                                full_every_s=K, progress=progress)  # fmt: skip
    _LAST_RUN[:] = [(scenario, data, database, key, run)]
    return run


def filter_estimate(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    progress: Callable[[float], None] | None = None,
) -> Estimate:
    """The flight's PF (MPF) estimator when the flight's smoothers take their priors from it.

    The estimate of :func:`gravfg.estimators.pf.run_pf` (:func:`gravfg.estimators.mpf.run_mpf`
    under ``smoother.prior_source = "mpf"``) on ``rng``, bit for bit; the filter's run with
    the smoothers' clouds is left in the cache of :func:`filter_run` for them (or taken from
    it when a smoother ran first). A copy: the caller may modify it.
    """
    est, _ = filter_run(scenario, data, database, rng, progress=progress)
    return copy.deepcopy(est)


def pf_priors(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    *,
    keyframe_interval_s: float | None = None,
    prior_interval_s: float | None = None,
    inflation: float | None = None,
    n_keyframes: int | None = None,
    progress: Callable[[float], None] | None = None,
    filter_rng: np.random.Generator | None = None,
) -> PfPriors:
    """Run the PF (or the MPF) and build the mixture priors and keyframe initial states.

    The filter is ``smoother.prior_source``'s (module docstring).

    Parameters
    ----------
    scenario : Scenario
    data : SensorData
    database : GravityDatabase
    rng : numpy.random.Generator
        The smoother's generator: the mixture fits' stream (copied, not advanced; see the
        module docstring).
    keyframe_interval_s, prior_interval_s : float, optional
        Override ``scenario.smoother``'s values.
    inflation : float, optional
        Covariance inflation of every prior (>= 1 avoids double counting; see module doc);
        default ``scenario.smoother.prior_inflation``.
    n_keyframes : int, optional
        Number of keyframes (default: as many as the IMU data hold).
    progress : callable, optional
        ``progress(t_s)``: the simulated time the filter has reached (when it runs: a flight's
        second smoother reuses the first one's run).
    filter_rng : numpy.random.Generator, optional
        The filter's stream (copied, not advanced): the flight's ``"pf"`` (``"mpf"``) stream,
        so the priors come from the flight's PF (MPF) estimator's run. Default: the first
        child of :func:`split_rng` of ``rng``.

    Returns
    -------
    PfPriors
    """
    cfg = scenario.smoother
    kf = float(keyframe_interval_s or cfg.keyframe_interval_s)
    K = float(prior_interval_s or cfg.prior_interval_s)
    if inflation is None:
        inflation = cfg.prior_inflation
    if not (math.isfinite(inflation) and inflation > 0):
        raise ValueError(f"inflation = {inflation!r}: expected a covariance factor > 0")
    ratio = K / kf
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(
            f"smoother.prior_interval_s = {K}: expected a positive multiple of "
            f"smoother.keyframe_interval_s = {kf}"
        )
    shot_dt = float(np.median(np.diff(data.shots.t))) if len(data.shots) > 1 else kf
    r = kf / shot_dt
    if abs(r - round(r)) > 1e-6 or round(r) < 1:
        raise ValueError(
            f"smoother.keyframe_interval_s = {kf}: expected a positive multiple of the shot "
            f"interval {shot_dt} s"
        )
    default_filter_rng, mix_rng = split_rng(rng)
    if filter_rng is None:
        filter_rng = default_filter_rng
    _check_rng("filter_rng", filter_rng)
    key = (cfg.prior_source, _rng_key(rng), _rng_key(filter_rng), kf, K, float(inflation),
           n_keyframes, cfg.mixture_components)  # fmt: skip
    for sc, d, db, k, out in _LAST_PRIORS:
        if sc is scenario and d is data and db is database and k == key:
            return out
    est, clouds = filter_run(scenario, data, database, filter_rng, keyframe_interval_s=kf,
                             prior_interval_s=K, progress=progress)  # fmt: skip
    n_max = data.f_ib_b.shape[0] // int(round(kf / data.dt)) + 1
    n = n_max if n_keyframes is None else min(int(n_keyframes), n_max)
    t_key = np.arange(n) * kf
    x_key = np.empty((n, data.x0.size))
    x_key[0] = data.x0
    every = int(round(ratio))
    idx, mixtures = [], []
    for c in clouds:
        k = int(round(c.t / kf))
        if k >= n:
            break
        x_key[k] = c.x_ins
        if k % every == 0:
            mixtures.append(
                GaussianMixture2D.from_particles(
                    c.lla, c.weights, k_max=cfg.mixture_components, rng=mix_rng, n_init=1
                )
            )
            idx.append(k)
    got = {0} | {int(round(c.t / kf)) for c in clouds}
    missing = [k for k in range(n) if k not in got]
    if missing:
        raise ValueError(
            f"PF produced no state at keyframe(s) {missing[:5]} (t = {t_key[missing[0]]} s): "
            "expected a shot at every keyframe"
        )
    out = PfPriors(
        estimate=est, t_key=t_key, x_key=x_key, prior_index=idx, mixtures=mixtures,
        inflation=float(inflation),
    )  # fmt: skip
    _LAST_PRIORS[:] = [(scenario, data, database, key, out)]
    return out


def every(priors: PfPriors, step: int) -> PfPriors:
    """The same priors on keyframes ``step`` times sparser (every ``step``-th keyframe).

    The online smoother's keyframes (``smoother.online_keyframe_interval_s``) from the PF run
    the batch's keyframes share: the clouds, mixtures and states are the same, not refitted.
    """
    step = int(step)
    if step < 1:
        raise ValueError(f"step = {step!r}: expected a whole number of keyframes >= 1")
    if step == 1:
        return priors
    bad = [k for k in priors.prior_index if k % step]
    if bad:
        raise ValueError(
            f"prior at keyframe {bad[0]}: not on every {step}-th keyframe (prior_interval_s "
            "must be a multiple of online_keyframe_interval_s)"
        )
    return PfPriors(
        estimate=priors.estimate, t_key=priors.t_key[::step], x_key=priors.x_key[::step],
        prior_index=[k // step for k in priors.prior_index], mixtures=list(priors.mixtures),
        inflation=priors.inflation,
    )  # fmt: skip
