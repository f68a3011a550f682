"""GTSAM factor-graph smoother: ECEF IMU preintegration, gradiometer factors, PF priors.

Altimeter and gradiometer-ellipse factors and the PF's mixture priors on top of IMU
preintegration in ECEF, solved online (fixed-lag iSAM2) and offline (batch Gauss-Newton).

Entry points (the runner's estimator signature, :func:`gravfg.runs.runner.run_flight`):

:func:`run_isam2`
    Online: iSAM2 (QR) over a sliding window, updated every keyframe. ``lla`` and
    ``cov_ne`` are the lag-smoothed trajectory (each keyframe's estimate when it is
    ``smoother.lag_s`` old); the causal *filtered* trajectory (estimate right after each
    update) is in ``extra["filtered_lat"]``, ``extra["filtered_lon"]`` (rad) and its covariance
    in ``extra["filtered_cov_nn"|"filtered_cov_ne"|"filtered_cov_ee"]`` (m^2).
:func:`run_batch`
    Offline: Gauss-Newton over the whole flight initialised from the PF.

Both first run the paper's PF (:mod:`gravfg.estimators.smoother.priors`), never read the truth, and
return 1 Hz epochs ``t = 0 .. T`` (epoch 0 is the initial state). When a solver fails (raises
:class:`SmootherError`) they warn, fall back to the PF's solution and flag every epoch with
``extra["fallback"] = 1``; an iSAM2 update that fails only drops that keyframe's measurements
and flags its epoch (see :mod:`~gravfg.estimators.smoother.solve`).

Modules: :mod:`~gravfg.estimators.smoother.imu_model` (navigation model),
:mod:`~gravfg.estimators.smoother.priors` (PF -> mixtures), :mod:`~gravfg.estimators.smoother.graph`
(the problem), :mod:`~gravfg.estimators.smoother.solve` (solvers).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
from scipy import stats

from gravfg import earth
from gravfg.config import Scenario
from gravfg.estimators import modes
from gravfg.estimators.integrity import integrity_test, offset_test
from gravfg.estimators.smoother.graph import Problem, SmootherError, _tie, whole_seconds
from gravfg.estimators.smoother.priors import PfPriors, every, pf_priors
from gravfg.estimators.smoother.solve import (
    BatchResult,
    OnlineResult,
    enter_rejecting_priors,
    solve_batch,
    solve_online,
)
from gravfg.types import Estimate, SensorData

__all__ = [
    "BatchResult",
    "OnlineResult",
    "PfPriors",
    "Problem",
    "SmootherError",
    "pf_priors",
    "run_batch",
    "run_isam2",
    "solve_batch",
    "solve_online",
]


def _check_inputs(scenario: Scenario, data: SensorData, database) -> None:
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario = {scenario!r}: expected a gravfg.config.Scenario")
    if not isinstance(data, SensorData):
        raise TypeError(f"data = {data!r}: expected a gravfg.types.SensorData")
    if data.shots is None:
        raise ValueError("data.shots is None: the smoother needs gradiometer shots")
    if database is None or not callable(getattr(database, "evaluate", None)):
        raise ValueError(f"database = {database!r}: expected a gravfg.maps.GravityDatabase")


def _epochs(prob: Problem, data: SensorData):
    """Every 1 Hz epoch the IMU data reach, tied to the keyframe serving it (:func:`_tie`).

    The flight's end need not be a keyframe; epochs between keyframes (and after the last)
    are placed from their keyframe's estimate by the preintegrated motion.
    """
    t = whole_seconds(data.f_ib_b.shape[0] * data.dt)
    return t, _tie(t, data, prob.kf, prob.n, beyond=True)


def _dgz(database, lla: np.ndarray) -> np.ndarray:
    return database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], gradient=False, strict=False).dgz_dz


def _integrity(prob: Problem, t, k, r, R, e, v=None) -> dict[str, np.ndarray]:
    """The integrity monitor on the altimeter and gradiometer residuals at an estimate.

    Whitened by their modelled sigmas (the shots' including the ``white`` map variance), so
    N(0, 1) under the smoother's model (``t``, ``k``: the 1 Hz epochs and their keyframes,
    :func:`_epochs`); ``integrity_flag`` (0/1) and ``integrity_stat`` per epoch
    (:func:`gravfg.estimators.integrity.integrity_test`, window and false-alarm rate from
    ``[smoother]``). Keyframes the estimate does not hold (NaN) give no residual. With
    error states an epoch is flagged too when a state exceeds its prior's two-sided
    ``alpha / d`` quantile (Bonferroni over the d states): the states absorb a fault that the
    residuals then no longer show, but not without leaving their prior.
    """
    sm = prob.scenario.smoother
    ok = np.isfinite(r).all(axis=1)
    r, R = np.where(ok[:, None], r, 0.0), np.where(ok[:, None, None], R, np.eye(3))
    times, res = [], []
    v = np.zeros_like(r) if v is None else np.where(ok[:, None], v, 0.0)
    for kind, _, rr, *_ in prob.measurement_terms(r, R, v, e, with_jacobians=False):
        if kind in ("alt", "shot"):
            m = prob.alt if kind == "alt" else prob.shots
            keep = ok[m.k] & np.isfinite(rr[:, 0])
            times.append(m.t[keep])
            res.append(rr[keep, 0])
    it = integrity_test(t, np.concatenate(times), np.concatenate(res),
                        window_s=sm.integrity_window_s, alpha=sm.integrity_alpha)  # fmt: skip
    flag = it.flag
    off = _offset_test(prob, t, r, R, v, e, ok)
    if off is not None:
        flag = np.maximum(flag, off.flag)
    if prob.n_errors:
        # a fault the error states absorb (a 30 E map bias held by the map-error state) leaves
        # white residuals: test the states themselves against their priors as well
        z = np.nanmax(np.abs(np.asarray(e, float)[k]) / prob.errors.sigma0, axis=1)
        crit = float(stats.norm.isf(0.5 * sm.integrity_alpha / prob.n_errors))
        flag = np.maximum(flag, (z > crit).astype(float))
    return {"integrity_flag": flag, "integrity_stat": it.statistic}


def _offset_test(prob: Problem, t, r, R, v, e, ok):
    """The window-offset test (:func:`gravfg.estimators.integrity.offset_test`) of the shots.

    Against the map's stated error when it is taken as white noise (``map_error = "white"``),
    against an exact map when it is ignored; not with a map-error state (the state test sees
    what the state absorbs). None without shots.
    """
    sm = prob.scenario.smoother
    if prob.shots.t.size == 0 or sm.map_error in ("markov", "markov2"):
        return None
    m = prob.shots
    keep = ok[m.k]
    if not keep.any():
        return None
    res, _, c, _, var = prob.shot_terms(prob.predicted_positions(m, r, R, v), R[m.k], v[m.k], e)
    sig = prob.shot_noise_sig[: res.size]
    if var is not None:  # a moving axis's own errors
        sig = np.sqrt(sig**2 + var)
    mm = prob.errors.map_model
    white = sm.map_error == "white" and mm is not None
    return offset_test(
        t, m.t[keep], res[keep], c[keep], sig[keep],
        map_sigma=mm.sigma if white else 0.0,
        map_tau_s=prob.errors.map_tau_s if white else 1.0,
        window_s=sm.integrity_window_s, alpha=sm.integrity_alpha,
    )  # fmt: skip


def _fallback(pf: PfPriors, database, why: str, extra_keys=()) -> Estimate:
    warnings.warn(f"smoother failed, falling back to the PF solution: {why}", stacklevel=3)
    e = pf.estimate
    t = np.asarray(e.t, float)
    extra = {"fallback": np.ones(t.size)}
    for key in (*extra_keys, "integrity_flag", "integrity_stat"):
        extra[key] = np.full(t.size, np.nan)
    if "filtered_lat" in extra:
        extra["filtered_lat"] = e.lla[:, 0].copy()
        extra["filtered_lon"] = e.lla[:, 1].copy()
    return Estimate(t=t, lla=e.lla.copy(), cov_ne=e.cov_ne.copy(), dgz_dz=_dgz(database, e.lla),
                    extra=extra)  # fmt: skip


def _pf_priors(scenario, data, database, rng, inflation, progress=None, filter_rng=None):
    """Checked inputs, then the PF's mixture priors (inflation: scenario default if None)."""
    _check_inputs(scenario, data, database)
    return pf_priors(scenario, data, database, rng, inflation=inflation,
                     progress=_phase(progress, "PF"), filter_rng=filter_rng)  # fmt: skip


def _phase(progress, phase: str):
    """``progress(t_s)`` of one pass of a smoother: ``progress(t_s, phase)``, or None."""
    if progress is None:
        return None
    return lambda t_s: progress(t_s, phase)


def run_batch(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    *,
    inflation: float | None = None,
    progress: Callable[..., None] | None = None,
    filter_rng: np.random.Generator | None = None,
) -> Estimate:
    """Offline batch smoother over the whole flight, initialised from the PF.

    Parameters
    ----------
    scenario : Scenario
    data : SensorData
        With gradiometer shots.
    database : GravityDatabase
    rng : numpy.random.Generator
        The smoother's stream, copied (not advanced): the mixture fits', and the prior
        filter's when ``filter_rng`` is not given.
    inflation : float, optional
        Covariance inflation of the PF mixture priors (:mod:`gravfg.estimators.smoother.priors`);
        default ``scenario.smoother.prior_inflation``.
    progress : callable, optional
        ``progress(t_s, phase)`` of its passes: ``"PF"`` (the PF's simulated time, when it
        runs), ``"chain"`` (the flight time preintegrated), ``"solve"`` (the flight's duration
        times the fraction of the Gauss-Newton iterations done, at most).
    filter_rng : numpy.random.Generator, optional
        The prior filter's stream, copied (not advanced): the registry gives the flight's
        ``"pf"`` (``"mpf"``) stream, so the priors are the flight's PF (MPF) estimator's run
        (:mod:`gravfg.estimators.smoother.priors`). Default: derived from ``rng``.

    Returns
    -------
    Estimate
        1 Hz ``lla``, ``cov_ne`` (m^2), ``dgz_dz`` (database at the estimate), ``extra``:
        ``fallback`` (1 where the PF solution was substituted).
    """
    pf = _pf_priors(scenario, data, database, rng, inflation, progress, filter_rng)
    try:
        prob = Problem(scenario, data, database, pf, progress=_phase(progress, "chain"))
        init = prob.initial_values(pf.x_key)
        res = solve_batch(prob, init, progress=_phase(progress, "solve"))
        res = enter_rejecting_priors(prob, init, res)
    except SmootherError as exc:
        return _fallback(pf, database, f"batch: {exc}")
    t, m = _epochs(prob, data)
    k = m.k
    r = prob.predicted_positions(m, res.r, res.R, res.v)
    lla = earth.ecef_to_lla(r)
    cov = res.cov_ne[m.k]
    extra = {"fallback": np.zeros(t.size), "iterations": np.full(t.size, float(res.iterations))}
    extra.update(_integrity(prob, t, k, res.r, res.R, res.e, res.v))
    extra.update(_modes(scenario, pf, prob.kf, t, lla))
    if not np.all(np.isfinite(cov)):
        extra["fallback"][~np.isfinite(cov).all(axis=(1, 2))] = 1.0
    return Estimate(t=t, lla=lla, cov_ne=cov, dgz_dz=_dgz(database, lla), extra=extra)


def _modes(scenario: Scenario, pf: PfPriors, kf: float, t: np.ndarray, lla: np.ndarray) -> dict:
    """The PF priors' modes seen from the smoother's estimate, at each prior's epoch.

    Every prior the PF offered (whether or not ``smoother.priors`` let it in), when the
    scenario asks for mode diagnostics (``pf.mode_diagnostics_s > 0``); else nothing.
    """
    if scenario.pf.mode_diagnostics_s <= 0:
        return {}
    log = modes.ModeLog(t.size)
    for k, mix in zip(pf.prior_index, pf.mixtures, strict=True):
        i = int(np.searchsorted(t, k * kf - 1e-9))
        if i < t.size and abs(t[i] - k * kf) < 1e-6:
            log.record(i, modes.summarise(mix, lla[i]))
    return log.extras()


def _hypotheses(res, k: np.ndarray, at_keyframe: np.ndarray) -> dict:
    """The bank's filtered hypotheses at the keyframes' epochs (NaN between), heaviest first.

    ``hypotheses`` (how many the bank holds), and for each slot h: ``hyp{h}_weight``,
    ``hyp{h}_north_m``/``hyp{h}_east_m`` (its mean's offset from the filtered estimate) and
    ``hyp{h}_cov_nn/ne/ee`` (m^2).
    """
    h = res.hypotheses
    kk = k[at_keyframe]
    lla_f = earth.ecef_to_lla(res.r_filtered[kk])

    def at_epochs(v: np.ndarray) -> np.ndarray:
        out = np.full(k.size, np.nan)
        out[at_keyframe] = v
        return out

    extra = {"hypotheses": at_epochs(h["count"][kk])}
    for slot in range(h["weight"].shape[1]):
        d = earth.horizontal_error_ne(earth.ecef_to_lla(h["r"][kk, slot]), lla_f)
        c = h["cov_ne"][kk, slot]
        extra[f"hyp{slot}_weight"] = at_epochs(h["weight"][kk, slot])
        extra[f"hyp{slot}_north_m"] = at_epochs(d[:, 0])
        extra[f"hyp{slot}_east_m"] = at_epochs(d[:, 1])
        for name, (a, b) in (("nn", (0, 0)), ("ne", (0, 1)), ("ee", (1, 1))):
            extra[f"hyp{slot}_cov_{name}"] = at_epochs(c[:, a, b])
    return extra


_FILTERED = ("filtered_lat", "filtered_lon", "filtered_cov_nn", "filtered_cov_ne",
             "filtered_cov_ee")  # fmt: skip


def run_isam2(
    scenario: Scenario,
    data: SensorData,
    database,
    rng: np.random.Generator,
    *,
    inflation: float | None = None,
    progress: Callable[[float], None] | None = None,
    filter_rng: np.random.Generator | None = None,
) -> Estimate:
    """Online fixed-lag iSAM2 smoother (filtered and lag-smoothed trajectories).

    Parameters
    ----------
    scenario, data, database, rng, inflation, filter_rng
        As for :func:`run_batch`.
    progress : callable, optional
        ``progress(t_s, phase)`` of its passes: ``"PF"`` and ``"chain"`` as for
        :func:`run_batch`, ``"solve"`` the simulated time the online solver has reached
        (every 10 keyframes), so a progress bar moves while it runs.

    Returns
    -------
    Estimate
        ``lla``/``cov_ne``: the lag-smoothed trajectory; ``extra``: the filtered trajectory
        (``filtered_lat``, ``filtered_lon`` rad; ``filtered_cov_nn``, ``filtered_cov_ne``,
        ``filtered_cov_ee`` m^2), ``update_ms`` (wall time of the update that added each
        keyframe, at the keyframes' epochs; NaN between), ``marginalise_ms`` (of it, the
        window's marginalisation after the estimate was out) and ``fallback`` (1 where an
        update failed and its measurements were dropped); with a bank of hypotheses
        (``smoother.online_hypotheses > 1``) ``hypotheses`` and each slot's ``hyp{h}_*``
        (:func:`_hypotheses`).
    """
    pf = _pf_priors(scenario, data, database, rng, inflation, progress, filter_rng)
    try:
        # the online smoother's own prior scheme, through the one validated setting
        online = scenario.with_overrides({"smoother.priors": scenario.smoother.online_priors})
        sm = scenario.smoother
        step = int(round(sm.online_keyframe_interval_s / sm.keyframe_interval_s))
        prob = Problem(online, data, database, every(pf, step),
                       keyframe_interval_s=sm.online_keyframe_interval_s,
                       progress=_phase(progress, "chain"))  # fmt: skip
        res = solve_online(prob, progress=_phase(progress, "solve"))
    except SmootherError as exc:
        return _fallback(pf, database, f"isam2: {exc}", _FILTERED)
    # every 1 Hz epoch the IMU data reach (the flight's end need not be a keyframe), those
    # between keyframes placed from their keyframe's estimate by the preintegrated motion (the
    # filtered output there is the prediction from the last update)
    t, m = _epochs(prob, data)
    k = m.k
    r_s = prob.predicted_positions(m, res.r_smoothed, res.R_smoothed, res.v_smoothed)
    r_f = prob.predicted_positions(m, res.r_filtered, res.R_filtered, res.v_filtered)
    lla = earth.ecef_to_lla(r_s)
    lla_f = earth.ecef_to_lla(r_f)
    cs, cf = res.cov_smoothed[k], res.cov_filtered[k]
    acq = res.acquiring[k]
    if acq.any():  # while the PF acquires, the outputs at every epoch are the PF's own
        i = np.clip(np.searchsorted(pf.estimate.t, t[acq] - 1e-9), 0, len(pf.estimate.t) - 1)
        lla[acq] = lla_f[acq] = np.asarray(pf.estimate.lla, float)[i]
        cs[acq] = cf[acq] = np.asarray(pf.estimate.cov_ne, float)[i]
    extra = {
        "filtered_lat": lla_f[:, 0],
        "filtered_lon": lla_f[:, 1],
        "filtered_cov_nn": cf[:, 0, 0],
        "filtered_cov_ne": cf[:, 0, 1],
        "filtered_cov_ee": cf[:, 1, 1],
        # (at the keyframes; NaN between them, where no update runs)
        "update_ms": np.where(m.tau == 0.0, res.update_s[k] * 1e3, np.nan),
        # of it, the window's marginalisation after the keyframe's estimate was out
        "marginalise_ms": np.where(m.tau == 0.0, res.marginalise_s[k] * 1e3, np.nan),
        "fallback": res.failed[k].astype(float),
    }
    if scenario.smoother.online_restart:
        extra["restarted"] = res.restarted[k].astype(float)
        extra["acquiring"] = res.acquiring[k].astype(float)
    if res.hypotheses is not None:
        extra.update(_hypotheses(res, k, m.tau == 0.0))
    # the causal monitor: each keyframe's residuals at its own filtered estimate
    extra.update(_integrity(prob, t, k, res.r_filtered, res.R_filtered, res.e_filtered,
                            res.v_filtered))  # fmt: skip
    extra.update(_modes(scenario, pf, scenario.smoother.keyframe_interval_s, t, lla))
    return Estimate(t=t, lla=lla, cov_ne=cs, dgz_dz=_dgz(database, lla), extra=extra)
