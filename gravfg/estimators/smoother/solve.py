"""Solvers: offline batch Gauss-Newton and the online fixed-lag iSAM2 smoother.

Offline (:func:`solve_batch`)
    docs/modelling.md (GTSAM, as measured here): GTSAM's own optimisers call Python
    ``CustomFactor`` callbacks with a copy of every value, which is hopeless over a whole flight.
    The batch solve is a Gauss-Newton loop driven from Python: each iteration linearises the
    *built-in* factors with
    ``graph.linearize`` (C++), evaluates the altimeter, gradiometer and max-mixture terms for
    all keyframes at once in numpy (:meth:`Problem.measurement_terms`) and adds them as unit-noise
    ``JacobianFactor`` s, eliminates with QR (``EliminateQR``; Cholesky fails on
    navigation-grade IMU noise) and retracts. A step that raises the total cost is halved (up to
    :data:`MAX_HALVINGS` times); the IMU factors' gravity is re-anchored on the new trajectory
    every iteration. The per-keyframe marginals come from the final linearisation, eliminated
    in time order with QR into a Gaussian Bayes *net*, by one backward pass over its
    conditionals (:func:`chain_marginals`; GTSAM's ``marginalCovariance`` eliminates with
    Cholesky, which fails here); the Pose3 translation block is body-frame and is rotated to
    NED.
Online (:func:`solve_online`)
    iSAM2 (QR factorisation) over a sliding window of keyframes (:class:`SlidingWindow`),
    updated once per keyframe as the data arrive: the new IMU and bias factors, one
    :func:`~gravfg.factors.keyframe_factor` with that keyframe's altimeter reading and shot,
    one with the measurements since the previous keyframe (tied to it by the preintegrated
    motion: ``smoother.online_keyframe_interval_s``, default 5 s, is sparser than the 1 Hz
    shots) and, every K s, the PF's max-mixture prior.
    Keyframes older than ``smoother.lag_s`` are marginalised by us, in batches, with QR
    (``gtsam.IncrementalFixedLagSmoother``'s own marginalisation corrupted the marginals and
    the estimate once error states were in the window: docs/modelling.md), so custom
    factors leave the window with their keyframes and every update calls only the few Python
    callbacks of the window. The *filtered* estimate of a keyframe is the one right after the
    update that added it; its *smoothed* estimate is the one when it is ``lag_s`` old (a
    fixed-lag smoother with lag ``lag_s``), or the final one for the last ``lag_s`` seconds.
    The solver is an :class:`OnlineSmoother` of named parts: the window and the state its
    updates carry (:class:`OnlineWindow`: one hypothesis; a second is a second instance), the
    assembly of each keyframe's factors (:class:`KeyframeAssembly`), the acquisition policy of
    ``smoother.online_restart`` (:class:`AcquisitionPolicy`) and the outputs
    (:class:`OnlineOutputs`).
Failures
    Indeterminate systems, non-finite residuals and divergence raise :class:`SmootherError` inside
    the solvers; the public entry points (:mod:`gravfg.estimators.smoother`) catch it and fall
    back to the PF's solution, flagging every epoch with ``extra["fallback"] = 1``. The online
    solver raises only when its first update fails, or an update fails again without
    measurements: when an update with measurements fails, it drops that keyframe's altimeter,
    gradiometer and prior factors, keeps the IMU prediction and flags that keyframe
    (``OnlineResult.failed``, ``extra["fallback"] = 1``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, E, N, V, X

from gravfg import earth
from gravfg.estimators.smoother import hypotheses as hyp
from gravfg.estimators.smoother.graph import (
    Problem,
    SmootherError,
    horizontal_cov_ne,
    is_multimodal,
    nav_arrays,
    tie_gravity,
    tied_positions,
)
from gravfg.estimators.smoother.imu_model import (
    initial_priors,
    navstate_from_packed,
    packed_to_ecef,
)
from gravfg.estimators.smoother.linearisation import SmoothedMap
from gravfg.factors import (
    GaussianMixture2D,
    KeyframeMeasurements,
    keyframe_factor,
    max_mixture_factor,
)
from gravfg.factors.gradiometer import _shot_terms
from gravfg.maps.accuracy import equivalent_white_factor

MAX_ITERATIONS = 15  #: Gauss-Newton iterations at most
MAX_HALVINGS = 6  #: step halvings per iteration before giving up on a descent step
STEP_TOL_M = 0.5  #: converged when no keyframe moves more than this, m
DIVERGED_M = 5.0e4  #: a step moving a keyframe further than this is divergence, m


@dataclass
class BatchResult:
    """Outcome of :func:`solve_batch`.

    Attributes
    ----------
    values : gtsam.Values
        Final estimate.
    r, R, v : ndarray
        Keyframe ECEF positions (n, 3), C_eb (n, 3, 3), velocities (n, 3).
    e : ndarray, shape (n, d)
        Error states (``Problem.errors``; d = 0 without them).
    cov_ne : ndarray, shape (n, 2, 2)
        North/east marginal covariance, m^2.
    iterations : int
    cost : list of float
        Total cost after each iteration (the first entry is the initial cost).
    converged : bool
    timings : dict
        Wall time per phase, s.
    """

    values: gtsam.Values
    r: np.ndarray
    R: np.ndarray
    v: np.ndarray
    e: np.ndarray
    cov_ne: np.ndarray
    iterations: int
    cost: list
    converged: bool
    timings: dict = field(default_factory=dict)


def time_ordering(n: int, n_errors: int = 0) -> gtsam.Ordering:
    """Elimination order N(0), B(0), [E(0)], N(1), B(1), ... (time order).

    The graph is a chain, so the conditionals of keyframe k depend only on keyframe k + 1 (no
    fill-in beyond the next keyframe).
    """
    o = gtsam.Ordering()
    for k in range(n):
        o.push_back(N(k))
        o.push_back(B(k))
        if n_errors:
            o.push_back(E(k))
    return o


def _eliminate(
    lin: gtsam.GaussianFactorGraph, n: int, what: str, n_errors: int = 0
) -> gtsam.GaussianBayesNet:
    try:
        return lin.eliminateSequential(time_ordering(n, n_errors), gtsam.EliminateQR)
    except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException and friends
        raise SmootherError(f"{what}: elimination failed: {exc}") from exc


def chain_marginals(bn: gtsam.GaussianBayesNet, n: int, n_errors: int = 0) -> np.ndarray:
    """Pose marginal covariances of every keyframe from a time-ordered QR Bayes net.

    The conditionals of keyframe k (N, B and the error states E: ``15 + n_errors`` dims
    ``z_k``) form ``R z_k + S z_{k+1} = d``
    with unit noise, so ``Sigma_k = R^-1 R^-T + G Sigma_{k+1} G^T`` with ``G = R^-1 S``: one
    backward pass of 15 x 15 products (``GaussianBayesTree.marginalCovariance`` eliminates
    with Cholesky, which fails on navigation-grade IMU noise, and costs ~1.5 ms per key).

    Returns
    -------
    ndarray, shape (n, 6, 6)
        Covariances of [rotation, position (body frame)], the Pose3 tangent layout.
    """
    blocks = {ord("n"): (0, 9), ord("b"): (9, 6)}
    per = 2
    if n_errors:
        blocks[ord("e")] = (15, n_errors)
        per = 3
    S = 15 + n_errors
    if bn.size() != per * n:
        raise SmootherError(f"marginals: Bayes net of {bn.size()} conditionals for {n} keyframes")
    A = np.zeros((n, S, 2 * S))
    for k in range(n):
        for c in range(per * k, per * k + per):
            cond = bn.at(c)
            Aw, _ = cond.jacobian()
            keys = cond.keys()
            r0, dr = blocks[gtsam.Symbol(keys[0]).chr()]
            col = 0
            for key in keys:
                sy = gtsam.Symbol(key)
                off, d = blocks[sy.chr()]
                idx = sy.index()
                if idx == k + 1:
                    off += S
                elif idx != k:
                    raise SmootherError(f"marginals: conditional of keyframe {k} on {sy.string()}")
                A[k, r0 : r0 + dr, off : off + d] = Aw[:, col : col + d]
                col += d
    # R is upper triangular (N before B); inv() of a triangular matrix is exact to rounding,
    # and batching it over keyframes is 20x faster than one solve per keyframe
    Rinv = np.linalg.inv(A[:, :, :S])
    own = Rinv @ np.swapaxes(Rinv, 1, 2)
    G = Rinv @ A[:, :, S:]
    out = np.empty((n, 6, 6))
    sig = own[n - 1]
    out[n - 1] = sig[:6, :6]
    for k in range(n - 2, -1, -1):
        sig = own[k] + G[k] @ sig @ G[k].T
        out[k] = sig[:6, :6]
    return out


def _max_translation_step(delta: gtsam.VectorValues, n: int) -> float:
    return max(float(np.linalg.norm(delta.at(N(k))[3:6])) for k in range(n))


def _arrays(problem: Problem, values: gtsam.Values):
    """Keyframe positions, rotations, velocities and error states of NavState values."""
    return (*nav_arrays(values, problem.n), problem.error_values(values))


def _cost(problem: Problem, values: gtsam.Values, arrays) -> float:
    c = problem.batch_graph().error(values)
    for kind, _, res, _, _, _ in problem.measurement_terms(*arrays, with_jacobians=False):
        if kind == "shot":
            c += problem.robust_cost(res[:, 0])
        else:
            c += 0.5 * float(np.sum(res * res))
    return c


def solve_batch(
    problem: Problem,
    values: gtsam.Values,
    *,
    max_iterations: int = MAX_ITERATIONS,
    covariances: bool = True,
    progress: Callable[[float], None] | None = None,
) -> BatchResult:
    """Gauss-Newton over the whole flight (see the module docstring).

    Parameters
    ----------
    problem : Problem
    values : gtsam.Values
        Initial estimate of every X, V, B key (e.g. from the PF).
    max_iterations : int
    covariances : bool
        Compute the per-keyframe north/east marginals.
    progress : callable, optional
        ``progress(t_s)`` after each iteration: the flight's duration times the fraction of
        ``max_iterations`` done (an upper bound on the work left: it usually converges in
        3-6), and the duration at the end.

    Returns
    -------
    BatchResult

    Raises
    ------
    SmootherError
        Elimination failed, a residual became non-finite, or the estimate diverged.
    """
    n = problem.n
    tm = {"linearize": 0.0, "eliminate": 0.0, "cost": 0.0, "marginals": 0.0}
    values = problem.nav_values(values)
    arrays = _arrays(problem, values)
    ne = problem.n_errors
    problem.chain.anchor(arrays[0])
    t0 = time.perf_counter()
    cost = _cost(problem, values, arrays)
    tm["cost"] += time.perf_counter() - t0
    costs = [cost]
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        lin = problem.batch_linear_graph(values, arrays)
        tm["linearize"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        delta = _eliminate(lin, n, f"batch Gauss-Newton iteration {it}", ne).optimize()
        tm["eliminate"] += time.perf_counter() - t0
        step = _max_translation_step(delta, n)
        if not math.isfinite(step) or step > DIVERGED_M:
            raise SmootherError(
                f"batch Gauss-Newton iteration {it}: step of {step:.3g} m: diverged "
                f"(limit {DIVERGED_M:g} m)"
            )
        t0 = time.perf_counter()
        alpha = 1.0
        for _ in range(MAX_HALVINGS + 1):
            cand = values.retract(delta.scale(alpha) if alpha != 1.0 else delta)
            cand_arrays = _arrays(problem, cand)
            problem.chain.anchor(cand_arrays[0])
            new_cost = _cost(problem, cand, cand_arrays)
            if new_cost <= cost * (1.0 + 1e-12):
                break
            alpha *= 0.5
        tm["cost"] += time.perf_counter() - t0
        if new_cost > cost * (1.0 + 1e-12):
            # no descent along the Gauss-Newton direction: we are at a (max-mixture) kink
            problem.chain.anchor(arrays[0])
            converged = step * alpha < 1.0
            break
        values, arrays, cost = cand, cand_arrays, new_cost
        costs.append(cost)
        if progress is not None:
            progress(float(problem.chain.t[-1]) * it / max_iterations)
        if alpha * step < STEP_TOL_M:
            converged = True
            break
    cov = np.full((n, 2, 2), np.nan)
    if covariances:
        t0 = time.perf_counter()
        bn = _eliminate(problem.batch_linear_graph(values, arrays), n, "batch marginals", ne)
        cov = horizontal_cov_ne(chain_marginals(bn, n, ne), arrays[0], arrays[1])
        tm["marginals"] = time.perf_counter() - t0
    if progress is not None:
        progress(float(problem.chain.t[-1]))
    return BatchResult(
        values=values,
        r=arrays[0],
        R=arrays[1],
        v=arrays[2],
        e=arrays[3],
        cov_ne=cov,
        iterations=it,
        cost=costs,
        converged=converged,
        timings=tm,
    )


#: Rounds of :func:`enter_rejecting_priors` at most (each enters the priors that reject the
#: last solution and solves again).
SUPPORT_ROUNDS = 3


def _rejection(mix, r: np.ndarray, cov_ne: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of ECEF ``r`` from each component of ``mix``.

    The component's covariance (not inflated) and ``cov_ne`` summed.
    """
    d = mix.means_ne - mix.to_ne(r[None])[0]
    return np.einsum("ki,kij,kj->k", d, np.linalg.inv(mix.covs + cov_ne[None]), d)


def rejecting_priors(problem: Problem, res: BatchResult) -> dict[int, float]:
    """The PF's priors left out of the graph whose cloud rejects the batch solution.

    Indices into ``problem.priors.mixtures`` (with the squared distance of their nearest
    component) of the priors that ``smoother.priors`` left out
    (``"multimodal"``: the unimodal clouds) at whose keyframe every component lies beyond
    :data:`RESTART_CHI2` (chi-square 2 dof at 1e-5, the online restart's test) of the
    solution: squared Mahalanobis distance with the component's covariance (not inflated)
    and the solution's north/east marginal summed.
    """
    pri = problem.priors
    if pri is None:
        return {}
    have = set(problem.prior_k.tolist())
    out = {}
    for i, (k, mix) in enumerate(zip(pri.prior_index, pri.mixtures, strict=True)):
        if k >= problem.n or k in have or not np.all(np.isfinite(res.cov_ne[k])):
            continue
        m2 = float(_rejection(mix, res.r[k], res.cov_ne[k]).min())
        if m2 > RESTART_CHI2:
            out[i] = m2
    return out


def moved_onto(problem: Problem, res: BatchResult, i: int) -> gtsam.Values:
    """The solution turned about the Earth's centre onto PF prior ``i``'s cloud.

    The rotation that takes the solution's position at the prior's keyframe to the mean of
    the cloud's component nearest it (:func:`_rejection`), applied to every keyframe's
    position, velocity and attitude; biases and error states as they are. The trajectory's
    shape (what the IMU and the altimeter hold) is kept, its place is the PF's.
    """
    pri = problem.priors
    k, mix = int(pri.prior_index[i]), pri.mixtures[i]
    j = int(np.argmin(_rejection(mix, res.r[k], res.cov_ne[k])))
    a = res.r[k] / np.linalg.norm(res.r[k])
    b = mix.to_ecef(mix.means_ne[j][None])[0]
    b = b / np.linalg.norm(b)
    w, c = np.cross(a, b), float(a @ b)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    Q = np.eye(3) + W + W @ W / (1.0 + c)  # Rodrigues, a to b (|angle| < pi)
    out = gtsam.Values()
    for m in range(problem.n):
        pose = gtsam.Pose3(gtsam.Rot3(Q @ res.R[m]), Q @ res.r[m])
        out.insert(N(m), gtsam.NavState(pose, Q @ res.v[m]))
        out.insert(B(m), res.values.atConstantBias(B(m)))
        if problem.n_errors:
            out.insert(E(m), res.values.atVector(E(m)))
    return out


def enter_rejecting_priors(
    problem: Problem, values: gtsam.Values, res: BatchResult, *, rounds: int = SUPPORT_ROUNDS
) -> BatchResult:
    """The batch solution checked against the PF's clouds the graph left out.

    ``smoother.priors = "multimodal"`` enters a PF prior only where the cloud is ambiguous,
    on the premise that a unimodal cloud holds only what the graph's own shots hold. A
    solution that such a cloud rejects (:func:`rejecting_priors`) falsifies the premise
    there: the graph's shots are ambiguous where the PF's cloud was not, and the solution
    sits in a mode the PF has left (on a cold start, one that the early multi-modal priors
    still offered, its cost within a few units of the track's: docs/modelling.md). Those
    priors enter the graph (inflated as the others: mode selectors, weak anchors) and the
    problem is solved again from three starts: ``values`` (the PF's trajectory), the
    rejected solution, and that solution moved onto the cloud that rejects it most
    (:func:`moved_onto`). The lowest cost wins, and the check is repeated on it, ``rounds``
    times at most. A solution no left-out cloud rejects is returned as it is (under
    ``"inflated"`` and ``"none"`` every prior is in, or none is wanted: nothing is checked).

    Raises
    ------
    SmootherError
        Every solve of a round failed.
    """
    if problem.scenario.smoother.priors != "multimodal":
        return res
    for _ in range(rounds):
        far = rejecting_priors(problem, res)
        if not far:
            break
        idx = list(far)
        worst = max(far, key=far.get)
        starts = (values, res.values, moved_onto(problem, res, worst))
        problem.enter_priors(idx)
        found, why = [], []
        for start in starts:
            try:
                found.append(solve_batch(problem, start))
            except SmootherError as exc:
                why.append(str(exc))
        if not found:
            raise SmootherError(f"after entering {len(idx)} rejecting PF priors: {why[0]}")
        res = min(found, key=lambda r: r.cost[-1])
        problem.chain.anchor(res.r)
    return res


# ---------------------------------------------------------------------- online
@dataclass
class OnlineResult:
    """Outcome of :func:`solve_online`.

    Attributes
    ----------
    r_filtered, r_smoothed : ndarray, shape (n, 3)
        Keyframe ECEF positions: right after the keyframe's own update, and the lag-smoothed.
    R_filtered, R_smoothed : ndarray, shape (n, 3, 3)
        C_eb of the same estimates.
    cov_filtered, cov_smoothed : ndarray, shape (n, 2, 2)
        North/east marginal covariances, m^2.
    update_s : ndarray, shape (n,)
        Wall time of each update, s, including the marginalisation that follows it.
    failed : ndarray of bool, shape (n,)
        Keyframes whose update failed and were filled by dead reckoning from the last estimate.
    e_filtered : ndarray, shape (n, d)
        Error states right after each keyframe's update (d = 0 without them).
    restarted : ndarray of bool, shape (n,)
        Keyframes where the window restarted from the PF (its prior rejected the estimate, or
        the PF had just acquired).
    acquiring : ndarray of bool, shape (n,)
        Keyframes where the PF was still acquiring: the outputs there are the PF's
        (:data:`ACQUISITION_SIGMA_M`).
    v_filtered, v_smoothed : ndarray, shape (n, 3)
        ECEF velocities of the two estimates, m/s (they place the epochs between keyframes).
    marginalise_s : ndarray, shape (n,)
        Of ``update_s``, the window's marginalisation after the keyframe's estimate was out
        (0 where the window did not slide): ``update_s - marginalise_s`` is the latency from
        the keyframe's data to its estimate.
    hypotheses : dict, optional
        With a bank (``smoother.online_hypotheses > 1``), each keyframe's filtered
        hypotheses, heaviest first (NaN in unused slots): ``count`` (n,), ``weight`` (n, h),
        ``r`` (n, h, 3) ECEF m, ``cov_ne`` (n, h, 2, 2) m^2.
    """

    r_filtered: np.ndarray
    r_smoothed: np.ndarray
    R_filtered: np.ndarray
    R_smoothed: np.ndarray
    cov_filtered: np.ndarray
    cov_smoothed: np.ndarray
    update_s: np.ndarray
    failed: np.ndarray
    e_filtered: np.ndarray | None = None
    restarted: np.ndarray | None = None
    acquiring: np.ndarray | None = None
    v_filtered: np.ndarray | None = None
    v_smoothed: np.ndarray | None = None
    marginalise_s: np.ndarray | None = None
    hypotheses: dict | None = None


#: Relinearisation of the online window: every ``RELINEARIZE_SKIP`` updates, the
#: variables whose tangent step since their linearisation exceeds, per kind: pose (rotation
#: rad, position m), velocity (m/s), biases (m/s^2, rad/s), error states (m or E). The
#: position threshold sets the cost: 0.05 m relinearised nearly every keyframe of the window
#: at every fifth update; a shot's map slope changes over kilometres, so 10 m moves its
#: Jacobian by well under 1 %, and the altimeter and error-state terms are linear in E
#: (1 m of altimeter error, 1 E of map error against a 6 E signal). Measured, 1200 s flights:
#: the paper's 6.5 s against 8.5 s with 0.05 m, the realistic scenario's 8.6 s against 13.4 s,
#: RMS and NEES of both outputs within 0.2 % (docs/modelling.md, "The online smoother's cost").
RELINEARIZE_SKIP = 5
RELINEARIZE_THRESHOLDS = {"rotation": 0.05, "position": 10.0, "velocity": 0.1, "bias": 0.05,
                          "error": 1.0}  # fmt: skip


def isam2_params(n_errors: int = 0) -> gtsam.ISAM2Params:
    """ISAM2 parameters: QR factorisation (Cholesky fails on navigation-grade IMU noise).

    Relinearisation per :data:`RELINEARIZE_THRESHOLDS`; ``n_errors`` is the dimension of the
    error states ``E(k)`` (0: none).
    """
    p = gtsam.ISAM2Params()
    p.setFactorization("QR")
    p.relinearizeSkip = RELINEARIZE_SKIP
    th = RELINEARIZE_THRESHOLDS
    m = gtsam.ISAM2ThresholdMap()
    m.insert(("x", np.r_[np.full(3, th["rotation"]), np.full(3, th["position"])]))
    m.insert(("v", np.full(3, th["velocity"])))
    m.insert(("b", np.full(6, th["bias"])))
    # (every variable kind needs its thresholds: GTSAM refuses the others; the batch's
    # NavState ``n`` [rotation, position, velocity] for an iSAM2 over its linear system)
    m.insert(("n", np.r_[np.full(3, th["rotation"]), np.full(3, th["position"]),
                         np.full(3, th["velocity"])]))  # fmt: skip
    if n_errors:
        m.insert(("e", np.full(int(n_errors), th["error"])))
    p.setRelinearizeThreshold(m)
    return p


def solve_online(
    problem: Problem,
    *,
    lag_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> OnlineResult:
    """Fixed-lag iSAM2 over the flight, one update per keyframe (see the module docstring).

    Builds an :class:`OnlineSmoother` and runs it.

    Parameters
    ----------
    problem : Problem
    lag_s : float, optional
        Smoother lag, s (default ``scenario.smoother.lag_s``).
    progress : callable, optional
        ``progress(t_s)`` with the keyframe time reached, every 10 keyframes and at the end.

    Returns
    -------
    OnlineResult

    Raises
    ------
    SmootherError
        The very first update failed (nothing to recover from).
    """
    return OnlineSmoother(problem, lag_s=lag_s).run(progress)


_NONE = np.zeros(0, dtype=np.int64)


def _rows_by_keyframe(m) -> tuple[dict, dict]:
    """Rows of measurements ``m`` at each keyframe (tau = 0) and after it (tau > 0)."""
    at, after = {}, {}
    for d, sel in ((at, m.tau == 0.0), (after, m.tau > 0.0)):
        rows = np.flatnonzero(sel)
        ks = m.k[rows]
        for k in np.unique(ks):
            d[int(k)] = rows[ks == k]
    return at, after


def _pf_outputs(problem: Problem) -> Callable[[int], tuple]:
    """``take(k)``: the PF's position, C_eb, velocity, north/east covariance, state at k."""
    est = problem.priors.estimate
    t_est = np.asarray(est.t, float)

    def take(k: int) -> tuple:
        i = int(np.clip(np.searchsorted(t_est, k * problem.kf - 1e-9), 0, t_est.size - 1))
        x = np.asarray(problem.priors.x_key[k], float)
        _, v, c_eb = packed_to_ecef(x)
        r = earth.lla_to_ecef(np.asarray(est.lla[i], float)[None])[0]
        return r, c_eb, v, np.asarray(est.cov_ne[i], float), x

    return take


#: Distance over which the statistically linearised map's fit error decorrelates, m: the
#: Gauss-Markov distance of the gradient field at flight height, taken as that of EGM2008's
#: stated error at 3000 m (4 km half-value distance / ln 2 = 5.8 km, gravfg/maps/accuracy.py),
#: whose short wavelengths dominate both. 100 m/s and 1 shot/s: each shot's Omega counts
#: (1 + phi) / (1 - phi) = 116 times (a cold start's 10 km sigma: 22 km of information per
#: shot without it, and 600 shots held the online smoother 13 km off with a 2 km sigma).
LINEARISATION_DISTANCE_M = 5800.0
#: Under ``smoother.online_restart`` (cold start), a PF prior whose every component is farther
#: than this (squared Mahalanobis, the prior's and the prediction's covariances summed;
#: chi-square 2 dof at 1e-5) from the predicted position restarts the window from the PF's
#: state: the online smoother sits in a mode the PF has left, and its own shots hold it there
#: (measured: 18-31 km off for 30 minutes on flight 2 of cold_start_paper while the PF was
#: back within 1 km).
RESTART_CHI2 = 23.03
#: Under ``smoother.online_restart``, while the PF acquires, at each of its priors the window
#: restarts from the PF's state (its cloud's mean and covariance): while the cloud is
#: multi-modal (:func:`gravfg.estimators.smoother.graph.is_multimodal`) or its largest sigma
#: exceeds this distance, m, the map's linearisation distance
#: (:data:`LINEARISATION_DISTANCE_M`: beyond it a slope fitted over the predicted uncertainty
#: is not the field's local slope). A single Gaussian cannot hold the modes, and its own shots,
#: linearised at one of them, shrink its covariance onto it (measured, realistic cold start,
#: flight 17: 26 km off with a 6.8 km sigma at 480 s; without the PF's priors 39 km off with
#: a 3 km sigma). The acquisition mode of SITAN's bank of filters (Hostetler and Andreas 1983,
#: IEEE TAC 28(3)), here with the PF as the bank.
ACQUISITION_SIGMA_M = LINEARISATION_DISTANCE_M


#: The window may grow by this fraction of its length before its oldest keyframes are
#: marginalised, in one batch (a marginalisation's cost is then spread over that many updates).
WINDOW_SLACK = 1.0


class SlidingWindow:
    """iSAM2 over a sliding window of keyframes, marginalised by us (QR), not by GTSAM.

    ``gtsam.IncrementalFixedLagSmoother`` marginalises keys out of the middle of Bayes-tree
    cliques; with a second chain of states at every keyframe (the error states) its marginal
    covariances went wrong by orders of magnitude, then threw, once keys began to leave the
    window, and its estimate was no better than the INS (docs/modelling.md, GTSAM as
    measured here). Here iSAM2 never marginalises. The window grows by one keyframe per
    :meth:`add`; :meth:`slide` moves its start to keyframe ``c`` once that drops at least
    ``slack`` keyframes: every factor touching a keyframe before ``c`` is linearised at the
    current estimate, those keyframes' variables are eliminated with QR in time order, and the
    remaining factor on keyframe ``c`` (the old keyframes' information at that linearisation
    point, what a fixed-lag smoother's marginal factor is) starts a new iSAM2 with the
    window's own nonlinear factors. Exact for linear-Gaussian models (tested against a Kalman
    filter).

    Keys must be ``gtsam.Symbol`` s whose index is their keyframe; Pose3 under ``x``,
    ``imuBias.ConstantBias`` under ``b``, vectors under any other letter.

    Parameters
    ----------
    params : gtsam.ISAM2Params
    slack : int
        Keyframes dropped at least per marginalisation.
    """

    def __init__(self, params: gtsam.ISAM2Params, slack: int) -> None:
        if int(slack) < 1:
            raise ValueError(f"slack = {slack!r}: expected at least one keyframe")
        self.params = params
        self.slack = int(slack)
        self.isam = gtsam.ISAM2(params)
        self.start = 0  #: first keyframe in the window
        self.last = -1  #: last keyframe added
        self.prior: list = []  #: the marginal of the keyframes before ``start`` (linear)
        self.keys: dict[int, list] = {}  #: keyframe -> its variables
        self.factors: dict[int, list] = {}  #: keyframe -> [(factor, oldest keyframe touched)]
        self.marginalisations = 0

    def add(self, k: int, factors: list, values: gtsam.Values) -> None:
        """Update with keyframe ``k``: its variables and the factors that arrive with it.

        The factors may touch keyframes ``start .. k``.
        """
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        self.isam.update(graph, values)
        self.keys[k] = list(values.keys())
        self.factors[k] = [(f, _oldest(f)) for f in factors]
        self.last = k

    def rebuild(self, est: gtsam.Values) -> None:
        """A new iSAM2 over the window's factors at ``est``, after an update that failed.

        A failed ``ISAM2.update`` has already taken the new keyframe's variables, so the
        same iSAM2 cannot be given them again (it raises "key already exists"). ``est`` must
        hold every variable of the window (it may hold more: they are left out).
        """
        keep = gtsam.NonlinearFactorGraph()
        for f in self.prior:
            keep.add(f)
        for fs in self.factors.values():
            for f, _ in fs:
                keep.add(f)
        values = gtsam.Values()
        window_keys = {key for keys in self.keys.values() for key in keys}
        for key in est.keys():
            if key in window_keys:
                hyp.insert_from(values, est, key)
        self.isam = gtsam.ISAM2(self.params)
        if keep.size():
            self.isam.update(keep, values)

    def restart(self, k: int) -> None:
        """Forget the window: a new iSAM2 whose first keyframe will be ``k``."""
        self.isam = gtsam.ISAM2(self.params)
        self.start = k
        self.last = k - 1
        self.prior = []
        self.keys = {}
        self.factors = {}

    def estimate(self) -> gtsam.Values:
        """The current estimate of the window's variables."""
        return self.isam.calculateEstimate()

    def marginal_covariance(self, key: int) -> np.ndarray:
        """Marginal covariance of ``key`` in the window (NaN when iSAM2 cannot give it)."""
        try:
            return self.isam.marginalCovariance(key)
        except RuntimeError:
            return np.full((6, 6), np.nan)

    def slide(
        self, c: int, est: gtsam.Values, before: Callable[[int, int], None] | None = None
    ) -> None:
        """Marginalise the keyframes before ``c`` (if that drops at least ``slack``).

        ``est``: the current estimate (:meth:`estimate`), the linearisation point of the
        marginal. ``before(start, last)``, if given, is called first (when the window does
        slide): the factors may be updated in place there (the IMU factors' gravity).
        """
        if c - self.start < self.slack:
            return
        if c > self.last:
            raise ValueError(f"slide to keyframe {c}: the window ends at {self.last}")
        if before is not None:
            before(self.start, self.last)
        old, keep = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
        for f in self.prior:
            old.add(f)
        for k in range(self.start, self.last + 1):
            for f, k0 in self.factors[k]:
                (old if k0 < c else keep).add(f)
        order = gtsam.Ordering()
        for k in range(self.start, c):
            for key in self.keys[k]:
                order.push_back(key)
        try:
            _, rest = old.linearize(est).eliminatePartialSequential(order, gtsam.EliminateQR)
        except RuntimeError as exc:
            raise SmootherError(
                f"online solver: marginalising the keyframes before {c}: {exc}"
            ) from exc
        self.prior = [gtsam.LinearContainerFactor(rest.at(i), est) for i in range(rest.size())
                      if rest.at(i) is not None]  # fmt: skip
        for f in self.prior:
            keep.add(f)
        values = gtsam.Values(est)
        for k in range(self.start, c):
            for key in self.keys.pop(k):
                values.erase(key)
            del self.factors[k]
        # what stays are the factors touching keyframes from c on only
        self.factors = {k: [(f, k0) for f, k0 in fs if k0 >= c] for k, fs in self.factors.items()}
        self.isam = gtsam.ISAM2(self.params)
        self.isam.update(keep, values)
        self.start = c
        self.marginalisations += 1


#: The index bits of a ``gtsam.Symbol`` key (its character is the top byte).
_SYMBOL_INDEX = (1 << 56) - 1


def _oldest(f) -> int:
    """The oldest keyframe a factor touches (its keys' Symbol indices)."""
    return min(key & _SYMBOL_INDEX for key in f.keys())


def _reanchor(chain, est: gtsam.Values, first: int, last: int) -> None:
    """Gravity of the window's IMU intervals at the current estimate's midpoints.

    Each interval's gravity was taken at the position predicted when it was added; a cold
    start's estimate then moves by kilometres, and a gravity vector fixed 10 km away tilts by
    1.6 mrad: a 16 mm/s^2 horizontal force the smoother would fit as motion. The window is
    rebuilt on the new gravity. (Its effect alone was not isolated: on the 14.6 km start
    whose online estimate swung to 38 km, re-anchoring changed nothing; the cause there was
    the statistical slope, :data:`LINEARISATION_DISTANCE_M`.)
    """
    r = np.full((chain.n, 3), np.nan)
    for j in range(first, last + 1):
        r[j] = est.atPose3(X(j)).translation()
    chain.anchor(r, only=slice(first, last))


def _gravitation(r: np.ndarray) -> np.ndarray:
    return earth.gravitation_e(np.asarray(r, float))


# ------------------------------------------------------------ the online smoother's parts
class OnlineOutputs:
    """The online smoother's per-keyframe outputs, filled as keyframes are estimated.

    Parameters
    ----------
    n : int
        Keyframes.
    n_errors : int
        Dimension of the error states.
    read_filtered : bool
        Whether the next keyframe reads the filtered north/east covariance (the statistical
        linearisation's predicted uncertainty, the acquisition policy's test): if not, the
        filtered marginals too are turned to north/east all at once at the end.
    """

    def __init__(
        self, n: int, n_errors: int, read_filtered: bool = True, hypotheses: int = 1
    ) -> None:
        self.r_f = np.full((n, 3), np.nan)
        self.R_f = np.full((n, 3, 3), np.nan)
        self.v_f = np.full((n, 3), np.nan)
        self.cov_f = np.full((n, 2, 2), np.nan)
        self.r_s = np.full((n, 3), np.nan)
        self.R_s = np.full((n, 3, 3), np.nan)
        self.v_s = np.full((n, 3), np.nan)
        self.cov_s = np.full((n, 2, 2), np.nan)
        self.upd = np.zeros(n)
        self.marg = np.zeros(n)
        self.failed = np.zeros(n, bool)
        self.e_f = np.full((n, n_errors), np.nan)
        self.restarted = np.zeros(n, bool)
        self.acquired = np.zeros(n, bool)
        # keyframe -> its smoothed pose marginal: turned to north/east all at once at the end
        # (the filtered one is read by the next keyframe, the smoothed ones by nothing before)
        self._smoothed_pose_cov: dict[int, np.ndarray] = {}
        self.read_filtered = bool(read_filtered)
        self._filtered_pose_cov: dict[int, np.ndarray] = {}  # (when nothing reads them)
        self.hyp = None
        if hypotheses > 1:
            h = int(hypotheses)
            self.hyp = {"count": np.zeros(n), "weight": np.full((n, h), np.nan),
                        "r": np.full((n, h, 3), np.nan),
                        "cov_ne": np.full((n, h, 2, 2), np.nan)}  # fmt: skip

    def record_bank(self, k: int, items: list, smoothed: bool) -> None:
        """Keyframe k's estimate as the moment-matched mixture of weighted hypotheses.

        ``items``: ``(weight, r, C_eb, v, cov_ne)`` of each (the heaviest's C_eb is kept).
        """
        w = np.array([it[0] for it in items], float)
        w = w / w.sum()
        rs = np.array([it[1] for it in items])
        covs = np.array([it[4] for it in items])
        r, cov = hyp.mixture_moments(w, rs, covs)
        v = w @ np.array([it[3] for it in items])
        R = items[int(np.argmax(w))][2]
        if smoothed:
            self._smoothed_pose_cov.pop(k, None)
            self.r_s[k], self.R_s[k], self.v_s[k], self.cov_s[k] = r, R, v, cov
        else:
            self.r_f[k], self.R_f[k], self.v_f[k], self.cov_f[k] = r, R, v, cov
            self._filtered_pose_cov.pop(k, None)

    def record_hypotheses(self, k: int, w: np.ndarray, rs: list, covs: list) -> None:
        """Keyframe k's filtered hypotheses (their weights, positions and covariances)."""
        if self.hyp is None:
            return
        order = np.argsort(-np.asarray(w, float), kind="stable")[: self.hyp["weight"].shape[1]]
        self.hyp["count"][k] = len(w)
        for slot, i in enumerate(order):
            self.hyp["weight"][k, slot] = w[i]
            self.hyp["r"][k, slot] = rs[i]
            self.hyp["cov_ne"][k, slot] = covs[i]

    def record(self, k: int, est: gtsam.Values, window: SlidingWindow, smoothed: bool) -> None:
        """Keyframe k's estimate in ``est`` and its marginal in ``window``: filtered or smoothed."""
        if smoothed:
            r, R, cov, v = self.r_s, self.R_s, self.cov_s, self.v_s
        else:
            r, R, cov, v = self.r_f, self.R_f, self.cov_f, self.v_f
        p = est.atPose3(X(k))
        r[k] = p.translation()
        R[k] = p.rotation().matrix()
        v[k] = est.atVector(V(k))
        c = window.marginal_covariance(X(k))
        if smoothed:
            self._smoothed_pose_cov[k] = c
        elif not self.read_filtered:
            self._filtered_pose_cov[k] = c
        else:
            cov[k] = horizontal_cov_ne(c[None], r[k][None], R[k][None])[0]

    def record_pf(self, k: int, pf: tuple, e_est: np.ndarray) -> None:
        """Keyframe k's outputs are the PF's (``_pf_outputs``): it is acquiring."""
        self.acquired[k] = True
        self._smoothed_pose_cov.pop(k, None)
        self.r_f[k], self.R_f[k], self.v_f[k], self.cov_f[k], _ = pf
        self.r_s[k], self.R_s[k], self.cov_s[k], self.v_s[k] = (
            self.r_f[k], self.R_f[k], self.cov_f[k], self.v_f[k]
        )  # fmt: skip
        self.e_f[k] = e_est

    def result(self) -> OnlineResult:
        """The outputs as an :class:`OnlineResult`."""
        for pose_cov, r, R, cov in (
            (self._smoothed_pose_cov, self.r_s, self.R_s, self.cov_s),
            (self._filtered_pose_cov, self.r_f, self.R_f, self.cov_f),
        ):
            if pose_cov:
                ks = np.fromiter(pose_cov, np.int64)
                cov[ks] = horizontal_cov_ne(np.stack(list(pose_cov.values())), r[ks], R[ks])
                pose_cov.clear()
        return OnlineResult(
            r_filtered=self.r_f, r_smoothed=self.r_s, R_filtered=self.R_f, R_smoothed=self.R_s,
            cov_filtered=self.cov_f, cov_smoothed=self.cov_s, update_s=self.upd,
            failed=self.failed, e_filtered=self.e_f, restarted=self.restarted,
            acquiring=self.acquired, v_filtered=self.v_f, v_smoothed=self.v_s,
            marginalise_s=self.marg, hypotheses=self.hyp,
        )  # fmt: skip


class OnlineWindow:
    """One sliding window and the state its updates carry from keyframe to keyframe.

    The part of the online smoother a hypothesis is: a second hypothesis is a second
    instance. It holds the :class:`SlidingWindow`, the last estimate of the window, and the
    navigation state, biases and error states the next keyframe is predicted from.

    Parameters
    ----------
    problem : Problem
    slack : int
        Keyframes dropped at least per marginalisation (:class:`SlidingWindow`).
    """

    def __init__(self, problem: Problem, slack: int) -> None:
        self.problem = problem
        self.window = SlidingWindow(isam2_params(problem.errors.dim), slack)
        self.state: gtsam.NavState | None = None  #: the last keyframe's navigation state
        self.bias = gtsam.imuBias.ConstantBias()  #: the last keyframe's bias estimate
        self.e = np.zeros(problem.errors.dim)  #: the last keyframe's error states
        self.est: gtsam.Values | None = None  #: the window's last estimate
        #: the last keyframe's filtered north/east covariance, m^2 (NaN until one is recorded)
        self.cov_ne = np.full((2, 2), np.nan)
        #: the last keyframe's filtered ECEF position, m, and C_eb (NaN until recorded)
        self.r = np.full(3, np.nan)
        self.R = np.full((3, 3), np.nan)
        #: interval -> the gravity this window's IMU factor there was given: the chain's
        #: params are shared, and each hypothesis flies its own positions
        self.gravity: dict[int, np.ndarray] = {}
        #: the keyframe at which the window was spawned (:data:`SETTLE_S`)
        self.born = -(10**9)

    def predict(self, k: int) -> tuple[gtsam.Values, list]:
        """Keyframe k's predicted variables and the motion factors that tie it to k - 1.

        Keyframe 0: the problem's initial values and priors.
        """
        problem = self.problem
        ne = problem.errors.dim
        vals = gtsam.Values()
        if k == 0:
            motion = list(problem.initial_factors) + problem.error_factors(0)
            vals = gtsam.Values(problem.values0)
            if ne:
                vals.insert(E(0), np.zeros(ne))
            v0 = problem.values0
            self.state = gtsam.NavState(v0.atPose3(X(0)), v0.atVector(V(0)))
            return vals, motion
        chain, state = problem.chain, self.state
        mid = state.position() + 0.5 * problem.kf * state.velocity()
        g = self.gravity[k - 1] = _gravitation(mid)
        chain.params[k - 1].n_gravity = g
        pred = chain.pims[k - 1].predict(state, self.bias)
        motion = [chain.factor(k - 1), chain.bias_factor(k - 1), *problem.error_factors(k)]
        vals.insert(X(k), pred.pose())
        vals.insert(V(k), pred.velocity())
        vals.insert(B(k), self.bias)
        if ne:
            vals.insert(E(k), problem.errors.transition @ self.e)
        return vals, motion

    def update(
        self, k: int, motion: list, vals: gtsam.Values, measurements: Callable[[], list]
    ) -> bool:
        """Add keyframe k with its motion and ``measurements()``; whether that failed.

        When it fails, the keyframe is added again with its motion factors only (on an
        iSAM2 rebuilt from the window's factors: the failed one holds keyframe k).

        Raises
        ------
        SmootherError
            The first update failed, or the update failed again without measurements.
        """
        window = self.window
        try:
            window.add(k, motion + measurements(), vals)
            return False
        except RuntimeError as exc:
            if k == 0:
                raise SmootherError(f"online solver: first update failed: {exc}") from exc
        try:
            # a window restarted at k (the PF's acquisition just ended) holds nothing yet,
            # and no estimate of it exists: rebuild it empty
            window.rebuild(self.est if window.keys else gtsam.Values())
            window.add(k, motion, vals)
        except RuntimeError as exc2:
            raise SmootherError(
                f"online solver: update at keyframe {k} (t = {k * self.problem.kf} s) failed "
                f"even without measurements: {exc2}"
            ) from exc2
        return True

    def absorb(self, k: int) -> gtsam.Values:
        """The window's estimate after keyframe k's update; keyframe k's state from it."""
        est = self.est = self.window.estimate()
        self.state = gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k)))
        self.bias = est.atConstantBias(B(k))
        if self.problem.errors.dim:
            self.e = est.atVector(E(k))
        return est

    def slide(self, c: int, est: gtsam.Values) -> None:
        """Marginalise the keyframes before c, the IMU's gravity re-anchored at ``est``."""
        chain = self.problem.chain

        def before(a: int, b: int) -> None:
            _reanchor(chain, est, a, b)
            for j in range(a, b):
                self.gravity[j] = chain.params[j].n_gravity

        self.window.slide(c, est, before)
        for j in [j for j in self.gravity if j < self.window.start]:
            del self.gravity[j]

    def use_gravity(self) -> None:
        """Give the shared IMU intervals of this window the gravity this window set there."""
        params = self.problem.chain.params
        for j, g in self.gravity.items():
            params[j].n_gravity = g


class KeyframeAssembly:
    """The measurement factors one online update adds, from the problem's rows.

    Those at the keyframe (tau = 0), those since the previous keyframe tied to it by the
    preintegrated motion (tau > 0; :func:`~gravfg.factors.keyframe_factor`), and the PF's
    max-mixture prior; under ``smoother.online_linearisation = "statistical"`` the shots read
    the map smoothed over the predicted uncertainty (:class:`SmoothedMap`).
    """

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.alt_at, self.alt_after = _rows_by_keyframe(problem.alt)
        self.shot_at, self.shot_after = _rows_by_keyframe(problem.shots)
        self.prior_at = {int(k): i for i, k in enumerate(problem.prior_k)}
        errs = problem.errors
        ne = errs.dim
        # the rows of E(k) the altimeter and the shots read (None: they read no error state)
        self.alt_row = errs.alt_row if ne and errs.alt_row.any() else None
        self.map_row = errs.map_row if ne and errs.map_row.any() else None
        self.reads = bool(ne and (self.alt_row is not None or self.map_row is not None))
        self.kernel = None
        if problem.robust == "huber":
            self.kernel = gtsam.noiseModel.mEstimator.Huber.Create(problem.robust_k)
        elif problem.robust == "cauchy":
            self.kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(problem.robust_k)
        self.statistical = problem.scenario.smoother.online_linearisation == "statistical"
        # keyframe 0's predicted covariance is its prior's: the horizontal sigmas it is told (a
        # cold start's 10 km; a local slope there moved the first estimate by 7 km)
        self.cov0 = np.diag(np.asarray(problem.x0_sigma["position"], float)[:2] ** 2)
        self._smap = None  # the last smoothed map, by its covariance's bytes
        t = problem.shots.t
        self.shot_dt = float(np.median(np.diff(t))) if t.size > 1 else problem.kf

    def factors(
        self, k: int, vals: gtsam.Values, prev, speed: float, pred: np.ndarray, prior: bool
    ) -> list:
        """Keyframe k's measurements, the PF's prior at k, and the measurements since k - 1.

        The last are tied to keyframe k - 1 when the window holds it (``prev``: its estimate).
        ``pred``: the predicted north/east covariance of keyframe k and of the measurements
        before it (:meth:`shot_map`); ``prior``: whether to add the PF's prior at k (a
        restart's priors are that prior).
        """
        here = gtsam.NavState(vals.atPose3(X(k)), vals.atVector(V(k)))
        out = self.tied(k, self.alt_at.get(k, _NONE), self.shot_at.get(k, _NONE), here, pred,
                        speed)  # fmt: skip
        if prev is not None:
            out += self.tied(k - 1, self.alt_after.get(k - 1, _NONE),
                             self.shot_after.get(k - 1, _NONE), prev, pred, speed)  # fmt: skip
        if prior:
            out += self.prior_factors(k)
        return out

    def prior_factors(self, k: int) -> list:
        """The PF's max-mixture prior at keyframe k, if it offers one there."""
        if k not in self.prior_at:
            return []
        mix = self.problem.mixtures[self.prior_at[k]]
        return [max_mixture_factor(X(k), mix, self.problem.inflation)]

    def shot_map(self, pred: np.ndarray, rows: np.ndarray, p_e: np.ndarray, speed: float,
                 c=None) -> tuple:  # fmt: skip
        """The map the shots ``rows`` (at ECEF ``p_e``) read; the variance it adds to each.

        ``pred``: the predicted north/east covariance, m^2; ``c``: the shots' ``d res / d
        dgz_dz`` (default: the ideal mount's at ``p_e``; a moving axis's from its own model).
        The variance is inf where the shot is left out.
        """
        problem = self.problem
        if not self.statistical or not np.all(np.isfinite(pred)) or rows.size == 0:
            return problem.database, np.zeros(rows.size)
        smap = self._smoothed_map(pred)
        lat, lon, h = np.ascontiguousarray(earth.ecef_to_lla(p_e).T)
        omega = smap.residual_variances(lat, lon, h)
        if c is None:  # (gradiometer_residuals' at these points, without its checks)
            c = _shot_terms(lat, lon, h, problem.s0[rows], problem.s1[rows], problem.model,
                            problem.database, False, None, gradient=False)[3]  # fmt: skip
        # the fit's error is nearly the same for the shots of one correlation distance: as
        # white noise it carries the correlated error's information only inflated by the
        # shots that share it (the equivalent-white factor of the PF's map error; inf at a
        # standstill, where every shot shares one error: the shot is then left out)
        n_c = equivalent_white_factor(speed * self.shot_dt, LINEARISATION_DISTANCE_M)
        var = np.where(omega > 0.0, c**2 * omega * n_c, 0.0)
        return smap, var

    def _smoothed_map(self, pred: np.ndarray) -> SmoothedMap:
        """The map smoothed over ``pred``: one for both of a keyframe's factors."""
        key = np.asarray(pred, float).tobytes()
        if self._smap is None or self._smap[0] != key:
            self._smap = (key, SmoothedMap(self.problem.database, pred))
        return self._smap[1]

    def tied(self, k: int, alt_rows, shot_rows, base, pred, speed: float) -> list:
        """Keyframe k's factors for these measurement rows, placed from its state ``base``.

        One keyframe factor (one per shot under a robust kernel); ``pred``: the predicted
        north/east covariance (:meth:`shot_map`).
        """
        if alt_rows.size + shot_rows.size == 0:
            return []
        g = tie_gravity(base.position())
        smap, shot_rows, sig = self._shots(shot_rows, base, g, pred, speed)
        problem, m_alt = self.problem, self.problem.alt
        common = dict(gravity_e=g, alt_row=self.alt_row,
                      map_row=self.map_row, model=problem.model, database=smap)  # fmt: skip
        alt = dict(alt_h=problem.alt_h[alt_rows], alt_tau=m_alt.tau[alt_rows],
                   alt_offset_b=m_alt.offset_b[alt_rows], alt_sigma=problem.alt_sigma)  # fmt: skip
        keys = dict(velocity_key=V(k), error_key=E(k) if self.reads else None)
        if self.kernel is None:
            if alt_rows.size + shot_rows.size == 0:
                return []
            meas = KeyframeMeasurements(**common, **alt, **self._shot_fields(shot_rows, sig))
            return [keyframe_factor(X(k), meas, **keys)]
        out = []
        if alt_rows.size:
            out.append(keyframe_factor(X(k), KeyframeMeasurements(**common, **alt), **keys))
        for i in range(shot_rows.size):
            shot = self._shot_fields(shot_rows[i : i + 1], sig[i : i + 1])
            noise = self._shot_noise(float(sig[i]))
            meas = KeyframeMeasurements(**common, **shot, noise_model=noise)
            out.append(keyframe_factor(X(k), meas, **keys))
        return out

    def _shots(self, shot_rows, base, g, pred, speed: float) -> tuple:
        """The map the shots read, the shots kept (finite variance) and their sigmas.

        ``g``: the tie's gravity at ``base`` (:func:`tie_gravity`).
        """
        problem, m_shot = self.problem, self.problem.shots
        rot, vel = base.attitude().matrix(), base.velocity()
        p = tied_positions(base.position(), rot, vel, m_shot.tau[shot_rows],
                           m_shot.offset_b[shot_rows], g)  # fmt: skip
        axis = None  # a moving axis's own model of the shots, as predicted from ``base``
        if problem.axes is not None and shot_rows.size:
            m_rows = shot_rows.size
            rots, vels = np.broadcast_to(rot, (m_rows, 3, 3)), np.broadcast_to(vel, (m_rows, 3))
            axis = problem.shot_terms(p, rots, vels, rows=shot_rows)
        smap, var = self.shot_map(pred, shot_rows, p, speed, None if axis is None else axis[2])
        if axis is not None:  # the axis's own errors
            var = var + axis[4]
        keep = np.isfinite(var)
        sig = np.sqrt(problem.shot_sig[shot_rows[keep]] ** 2 + var[keep])
        return smap, shot_rows[keep], sig

    def _shot_fields(self, j: np.ndarray, sig: np.ndarray) -> dict:
        problem, m_shot = self.problem, self.problem.shots
        return dict(s0=problem.s0[j], s1=problem.s1[j], shot_tau=m_shot.tau[j],
                    shot_offset_b=m_shot.offset_b[j], shot_sigma=sig,
                    axes=None if problem.axes is None else problem.axes.take(j))  # fmt: skip

    def _shot_noise(self, sig: float) -> gtsam.noiseModel.Base:
        base = gtsam.noiseModel.Isotropic.Sigma(1, sig)
        return base if self.kernel is None else gtsam.noiseModel.Robust.Create(self.kernel, base)


class AcquisitionPolicy:
    """Under ``smoother.online_restart``: follow the PF while it acquires, restart from it.

    While the PF's cloud is ambiguous (:data:`ACQUISITION_SIGMA_M`) the outputs are the PF's;
    the window starts from the PF's state at the first prior that is not, and again wherever
    a PF prior rejects the window's prediction (:data:`RESTART_CHI2`). Without
    ``online_restart`` it never acts.
    """

    def __init__(self, problem: Problem, prior_at: dict[int, int]) -> None:
        self.problem = problem
        self.prior_at = prior_at
        self.enabled = bool(problem.scenario.smoother.online_restart)
        self.pf_take = _pf_outputs(problem) if self.enabled else None
        sigma0 = float(np.max(np.asarray(problem.x0_sigma["position"], float)[:2]))
        #: whether the PF is acquiring (its outputs are the online smoother's)
        self.active = self.enabled and sigma0 > ACQUISITION_SIGMA_M

    def step(self, k: int) -> tuple[bool, bool]:
        """At keyframe k: whether the acquisition (ends here, begins here)."""
        if not (k > 0 and self.enabled and k in self.prior_at):
            return False, False
        was = self.active
        self.active = self.acquiring(k)
        return was and not self.active, self.active and not was

    def acquiring(self, k: int) -> bool:
        """Whether the PF's prior at keyframe k is still ambiguous (see ACQUISITION_SIGMA_M)."""
        mix = self.problem.mixtures[self.prior_at[k]]
        sig = math.sqrt(float(np.linalg.eigvalsh(mix.moment_matched().covs[0])[-1]))
        return sig > ACQUISITION_SIGMA_M or is_multimodal(mix)

    def rejects(self, k: int, p_e: np.ndarray, cov_prev: np.ndarray) -> bool:
        """Whether the PF's prior at k rejects the predicted position (see RESTART_CHI2).

        ``cov_prev``: the filtered north/east covariance of keyframe k - 1.
        """
        if not self.enabled or k == 0 or k not in self.prior_at:
            return False
        if not np.all(np.isfinite(cov_prev)):
            return False
        mix = self.problem.mixtures[self.prior_at[k]]
        return bool(_rejection(mix, p_e, cov_prev).min() > RESTART_CHI2)

    def restart_factors(self, k: int, vals: gtsam.Values, component: int | None = None) -> list:
        """Keyframe k's priors from the PF's state: the window starts again there.

        Position: the cloud's mean and covariance (its prior's moment-matched Gaussian, or its
        mixture's ``component``: a new hypothesis), at the PF's height; velocity and attitude:
        the PF's corrected INS state, with the sigmas told at the start; biases at the
        window's estimate. ``vals`` takes the PF's pose and velocity.
        """
        problem = self.problem
        mix = problem.mixtures[self.prior_at[k]]
        if component is None:
            mix = mix.moment_matched()
        else:
            c = slice(component, component + 1)
            mix = GaussianMixture2D(np.ones(1), mix.means_ne[c], mix.covs[c], mix.origin_lla)
        x_pf = np.array(problem.priors.x_key[k], float)
        lla = earth.ecef_to_lla(mix.to_ecef(mix.means_ne, h=float(x_pf[2])))[0]
        x_pf[0:2] = lla[0:2]
        sig = dict(problem.x0_sigma)
        p_ned = np.zeros((3, 3))
        p_ned[:2, :2] = mix.covs[0]  # the cloud's full covariance: it is elongated along track
        p_ned[2, 2] = float(sig["position"][2]) ** 2
        sig["position_cov_ned"] = p_ned
        factors, v0 = initial_priors(x_pf, problem.noise, sig, k)
        for key in (X(k), V(k)):
            vals.erase(key)
        vals.insert(X(k), v0.atPose3(X(k)))
        vals.insert(V(k), v0.atVector(V(k)))
        out = factors[:2]
        out.append(gtsam.PriorFactorConstantBias(B(k), vals.atConstantBias(B(k)),
                                                 problem.noise.bias_prior()))  # fmt: skip
        if problem.errors.dim:
            out.append(problem.errors.prior_factor(E(k)))
        return out


#: When a new hypothesis is spawned, the existing ones keep at least this share of the weight
#: (the PF's cloud may hold all its mass elsewhere, and the PF is no more right than the
#: window: their evidence then decides).
SPAWN_KEEP_WEIGHT = 0.05
#: A new hypothesis settles for this long before the bank's weights follow the evidence again
#: (they hold the weights set at the spawn meanwhile): its seed is the PF's mode, whose mean
#: is the cloud's (tens of metres from the mode's own centre) and whose covariance the
#: cloud's spread, so the first keyframes' evidence weighs how far the seed was from the
#: track, not the track. 20 s: one ellipse-fit window of shots. Measured on the symmetric
#: map's flights (``tests/test_slow_symmetric.py``): the first keyframe after a seed cost the
#: new window 5.9 nats against its mirror-image parent; after 20 s the differences are of
#: either sign, up to 4 nats a keyframe (the velocity it copied fits its parent's side).
SETTLE_S = 20.0


class OnlineSmoother:
    """The online fixed-lag smoother (see the module docstring), one update per keyframe.

    Its parts: the bank of windows, each one hypothesis of the track (:class:`OnlineWindow`;
    one window until the PF's cloud holds a mode outside every hypothesis:
    :mod:`~gravfg.estimators.smoother.hypotheses`), the assembly of each keyframe's
    measurement factors (:class:`KeyframeAssembly`), the acquisition policy
    (:class:`AcquisitionPolicy`) and the outputs (:class:`OnlineOutputs`). With one
    hypothesis the outputs are its own; with several, their weighted mixture's moments.

    Parameters
    ----------
    problem : Problem
    lag_s : float, optional
        Smoother lag, s (default ``scenario.smoother.lag_s``).
    """

    def __init__(self, problem: Problem, *, lag_s: float | None = None) -> None:
        self.problem = problem
        lag = float(lag_s or problem.scenario.smoother.lag_s)
        self.lag_steps = int(math.ceil(lag / problem.kf))
        self.assembly = KeyframeAssembly(problem)
        self.policy = AcquisitionPolicy(problem, self.assembly.prior_at)
        self.slack = max(1, int(math.ceil(WINDOW_SLACK * self.lag_steps)))
        self.max_tracks = int(problem.scenario.smoother.online_hypotheses)
        self.tracks = [OnlineWindow(problem, self.slack)]
        self.log_w = np.zeros(1)  #: the hypotheses' log weights, normalised
        self.spawned = 0  #: hypotheses spawned over the flight
        self._smoothed_to = 0  #: the first keyframe without its lag-smoothed output yet
        # (what reads cov_f[k - 1]: the statistical map, the policy's test, the bank)
        read = self.assembly.statistical or self.policy.enabled or self.max_tracks > 1
        self.out = OnlineOutputs(problem.n, problem.errors.dim, read_filtered=read,
                                 hypotheses=self.max_tracks)  # fmt: skip

    @property
    def track(self) -> OnlineWindow:
        """The heaviest hypothesis."""
        return self.tracks[int(np.argmax(self.log_w))]

    def run(self, progress: Callable[[float], None] | None = None) -> OnlineResult:
        """Every keyframe in turn; ``progress`` as for :func:`solve_online`.

        Raises
        ------
        SmootherError
            The very first update failed (nothing to recover from).
        """
        n, kf = self.problem.n, self.problem.kf
        for k in range(n):
            leave, begin = self.policy.step(k)
            if begin:  # the window's last keyframes: their smoothed values now
                self._record_smoothed(k)
                self._keep([int(np.argmax(self.log_w))])
            if self.policy.active:
                self._follow_pf(k)
            else:
                self._update(k, leave)
            if progress is not None and k % 10 == 0:
                progress(k * kf)
        if not self.policy.active:  # (acquisition recorded the window's keyframes when it began)
            self._record_smoothed(n)
        if progress is not None:
            progress((n - 1) * kf)
        return self.out.result()

    def _keep(self, idx: list[int]) -> None:
        """Keep only the hypotheses ``idx`` (their weights renormalised)."""
        self.tracks = [self.tracks[i] for i in idx]
        self.log_w = hyp.normalise(self.log_w[idx])

    def _record_smoothed(self, k: int) -> None:
        """The lag-smoothed outputs of every keyframe before k that has none yet."""
        for t in self.tracks:
            t.est = t.window.estimate()
        for j in range(self._smoothed_to, k):
            self._record_smoothed_at(j)
        self._smoothed_to = max(self._smoothed_to, k)

    def _record_smoothed_at(self, j: int) -> None:
        """Keyframe j's lag-smoothed estimate: the hypotheses that hold it, by their weights.

        Where none holds it any more (every one that did was dropped), the filtered one.
        """
        out = self.out
        if len(self.tracks) == 1 and self.tracks[0].window.start <= j:
            t = self.tracks[0]
            out.record(j, t.est, t.window, smoothed=True)
            return
        items = []
        for lw, t in zip(self.log_w, self.tracks, strict=True):
            if not t.window.start <= j <= t.window.last:
                continue
            p = t.est.atPose3(X(j))
            r, R = p.translation(), p.rotation().matrix()
            c = t.window.marginal_covariance(X(j))
            cov = horizontal_cov_ne(c[None], r[None], R[None])[0]
            items.append((math.exp(lw), r, R, t.est.atVector(V(j)), cov))
        if items:
            out.record_bank(j, items, smoothed=True)
        else:
            out._smoothed_pose_cov.pop(j, None)
            out.r_s[j], out.R_s[j], out.v_s[j], out.cov_s[j] = (
                out.r_f[j], out.R_f[j], out.v_f[j], out.cov_f[j]
            )  # fmt: skip

    def _follow_pf(self, k: int) -> None:
        """The PF acquires: its outputs, and its state for the next prediction."""
        pf = self.policy.pf_take(k)
        track = self.track
        self.out.record_pf(k, pf, track.e)  # (the smoothed output too)
        self._smoothed_to = k + 1
        track.state = navstate_from_packed(pf[4])
        track.cov_ne = np.array(self.out.cov_f[k])

    def _update(self, k: int, leave: bool) -> None:
        """Keyframe k's update; its filtered estimate, and the smoothed one of k - lag."""
        out = self.out
        many = self.max_tracks > 1
        if many:
            for t in self.tracks:  # (each prediction anchors its own interval's gravity)
                t.use_gravity()
        preds = [t.predict(k) for t in self.tracks]
        t0 = time.perf_counter()
        preds, restart = self._screen(k, preds, leave)
        new = set()
        if many and not restart and k > 0 and k in self.assembly.prior_at:
            new = self._spawn(k, preds)
        log_ev, failed = self._update_tracks(k, preds, restart, new)
        out.upd[k] = time.perf_counter() - t0
        if len(self.tracks) == 1:
            self._record_one(k, failed[0])
        else:
            self._record_bank(k, log_ev, failed)
        old = k - self.lag_steps + 1
        if old >= self._smoothed_to:  # (a restart recorded the keyframes before it)
            # the oldest keyframe of a lag_s window: its smoothed value (and those of keyframes
            # whose every hypothesis was dropped before they reached the lag)
            for j in range(self._smoothed_to, old + 1):
                self._record_smoothed_at(j)
            self._smoothed_to = old + 1
            t0 = time.perf_counter()
            for t in self.tracks:
                if old >= t.window.start:
                    if many:
                        t.use_gravity()
                    t.slide(old, t.est)
            out.marg[k] = time.perf_counter() - t0
            out.upd[k] += out.marg[k]

    def _screen(self, k: int, preds: list, leave: bool) -> tuple[list, bool]:
        """The acquisition policy's verdict on the predictions: (those kept, restart).

        Hypotheses the PF's prior rejects are dropped; when it rejects all, or the PF has
        just acquired, the heaviest restarts from the PF's state.
        """
        restart = leave
        if not leave and self.policy.enabled:
            rej = [self.policy.rejects(k, v.atPose3(X(k)).translation(), t.cov_ne)
                   for t, (v, _) in zip(self.tracks, preds, strict=True)]  # fmt: skip
            if all(rej):
                restart = True
            elif any(rej):  # those the PF rejects are dropped; the others go on
                keep = [i for i, r in enumerate(rej) if not r]
                preds = [preds[i] for i in keep]
                self._keep(keep)
        if not restart:
            return preds, False
        # the PF has acquired (the window starts from its state), or its prior rejects
        # every hypothesis: a wrong mode the windows cannot leave
        if not leave:
            self._record_smoothed(k)
        i = int(np.argmax(self.log_w))
        self._keep([i])
        self.tracks[0].window.restart(k)
        self.out.restarted[k] = True
        vals = preds[i][0]
        return [(vals, self.policy.restart_factors(k, vals))], True

    def _update_tracks(self, k: int, preds: list, restart: bool, new: set) -> tuple:
        """Each hypothesis's update at keyframe k: (log evidence of each, whether it failed)."""
        assembly = self.assembly
        # the evidence weighs hypotheses that all saw the same data, and have settled
        settled = all(k - t.born >= SETTLE_S / self.problem.kf for t in self.tracks)
        weigh = len(self.tracks) > 1 and settled and not new
        log_ev = np.zeros(len(self.tracks))
        failed = []
        for i, t in enumerate(self.tracks):
            if self.max_tracks > 1:
                t.use_gravity()
            vals, motion = preds[i]
            # (a new hypothesis seeded at k - 1 holds it: its measurements are tied there)
            fresh = restart or (i in new and t.window.last != k - 1)
            # the window's estimate of keyframe k - 1, when it holds it: the measurements
            # since then are tied to it
            tie = k > 0 and not fresh and t.window.last == k - 1
            prev = t.state if tie else None
            # the predicted covariance of keyframe k and of the measurements before it: the
            # last filtered one (keyframe 0: its prior's)
            pred = assembly.cov0 if k == 0 else t.cov_ne
            speed = float(np.linalg.norm(vals.atVector(V(k))))
            if weigh and tie:
                meas = assembly.factors(k, vals, prev, speed, pred, False)
                log_ev[i] = self._evidence(t, k, motion, meas, vals)
                fs = meas + assembly.prior_factors(k)
                failed.append(t.update(k, motion, vals, lambda fs=fs: fs))
            else:
                args = (k, vals, prev, speed, pred, not fresh)
                failed.append(t.update(k, motion, vals, lambda a=args: assembly.factors(*a)))
            t.absorb(k)
        return log_ev, failed

    def _record_one(self, k: int, failed: bool) -> None:
        out, t = self.out, self.tracks[0]
        out.failed[k] = failed
        if self.problem.errors.dim:
            out.e_f[k] = t.e
        out.record(k, t.est, t.window, smoothed=False)
        t.cov_ne = np.array(out.cov_f[k])
        t.r, t.R = np.array(out.r_f[k]), np.array(out.R_f[k])
        out.record_hypotheses(k, np.ones(1), [t.r], [t.cov_ne])

    def _record_bank(self, k: int, log_ev: np.ndarray, failed: list) -> None:
        """Weigh, prune and merge the hypotheses; record their mixture at keyframe k."""
        out = self.out
        for t in self.tracks:
            p = t.est.atPose3(X(k))
            t.r, t.R = p.translation(), p.rotation().matrix()
            c = t.window.marginal_covariance(X(k))
            t.cov_ne = horizontal_cov_ne(c[None], t.r[None], t.R[None])[0]
        ev = np.where(np.isnan(log_ev), 0.0, log_ev)
        # a hypothesis whose estimate has no covariance is no hypothesis
        ok = np.array([np.all(np.isfinite(t.cov_ne)) for t in self.tracks])
        lw = np.where(ok, self.log_w + ev, -np.inf)
        w = np.exp(hyp.normalise(lw if np.isfinite(lw).any() else np.zeros(lw.size)))
        keep = [i for i in range(w.size) if w[i] >= hyp.PRUNE_WEIGHT] or [int(np.argmax(w))]
        r_keep = np.array([self.tracks[i].r for i in keep])
        ne = earth.horizontal_error_ne(earth.ecef_to_lla(r_keep), earth.ecef_to_lla(r_keep[:1]))
        covs = np.array([self.tracks[i].cov_ne for i in keep])
        for a, b in hyp.merge_pairs(w[keep], ne, covs):
            w[keep[a]] += w[keep[b]]
            w[keep[b]] = 0.0
        keep = [i for i in keep if w[i] > 0.0]
        fail_heaviest = bool(failed[int(np.argmax(w))])
        self.tracks = [self.tracks[i] for i in keep]
        self.log_w = hyp.normalise(np.log(w[keep]))
        items = [(math.exp(lw_), t.r, t.R, t.est.atVector(V(k)), t.cov_ne)
                 for lw_, t in zip(self.log_w, self.tracks, strict=True)]  # fmt: skip
        if len(items) == 1:
            self._record_one(k, fail_heaviest)
            return
        out.record_bank(k, items, smoothed=False)
        out.failed[k] = fail_heaviest
        if self.problem.errors.dim:
            out.e_f[k] = self.track.e
        out.record_hypotheses(k, np.exp(self.log_w), [t.r for t in self.tracks],
                              [t.cov_ne for t in self.tracks])  # fmt: skip

    def _spawn(self, k: int, preds: list) -> set[int]:
        """New hypotheses from the PF's modes that no hypothesis covers (their indices).

        Each is seeded from the heaviest hypothesis at keyframe k - 1, its horizontal
        position moved to the mode's (:meth:`_seed`); where the heaviest's joint marginal
        is not available, from the PF's state with the sigmas told at the start.
        """
        problem = self.problem
        room = self.max_tracks - len(self.tracks)
        covs = np.array([t.cov_ne for t in self.tracks])
        if room <= 0 or not np.all(np.isfinite(covs)):
            return set()
        mix = problem.mixtures[self.assembly.prior_at[k]]
        means = mix.to_ne(np.array([v.atPose3(X(k)).translation() for v, _ in preds]))
        comps = hyp.uncovered(mix, means, covs, is_multimodal(mix))[:room]
        if not comps:
            return set()
        i_p = int(np.argmax(self.log_w))
        parent = self.tracks[i_p]
        vals_p, motion_p = preds[i_p]
        joint = self._joint(parent, k - 1) if parent.window.last == k - 1 else None
        w_new = np.asarray(mix.weights, float)[comps]
        share = max(1.0 - float(w_new.sum()), SPAWN_KEEP_WEIGHT)
        log_w = list(self.log_w + math.log(share))
        out = set()
        for c, wc in zip(comps, w_new, strict=True):
            t = OnlineWindow(problem, self.slack)
            t.born = k
            t.cov_ne = np.array(mix.covs[c])
            if joint is not None:
                shift = self._shift(vals_p, mix, c, k)
                self._seed(t, parent, k - 1, joint, shift)
                vals = gtsam.Values(vals_p)
                p = vals.atPose3(X(k))
                vals.update(X(k), gtsam.Pose3(p.rotation(), p.translation() + shift))
                motion = list(motion_p)
            else:  # (its state comes with its first update)
                t.window.restart(k)
                vals = gtsam.Values(vals_p)  # (the heaviest's prediction: biases, error states)
                motion = self.policy.restart_factors(k, vals, component=c)
            out.add(len(self.tracks))
            self.tracks.append(t)
            preds.append((vals, motion))
            log_w.append(math.log(wc))
        self.log_w = hyp.normalise(np.array(log_w))
        self.spawned += len(comps)
        return out

    def _shift(self, vals_p: gtsam.Values, mix, c: int, k: int) -> np.ndarray:
        """ECEF offset from a prediction's horizontal position to mixture component c's."""
        r = vals_p.atPose3(X(k)).translation()
        d = mix.means_ne[c] - mix.to_ne(r[None])[0]
        lla = earth.ecef_to_lla(r[None])[0]
        return earth.C_en(lla[0], lla[1]) @ np.array([d[0], d[1], 0.0])

    def _seed(self, t: OnlineWindow, parent: OnlineWindow, j: int, joint: tuple,
              shift: np.ndarray) -> None:  # fmt: skip
        """Start window t at keyframe j from ``parent``'s joint state and covariance there.

        Its position moved by ``shift`` (ECEF, m) and its north/east covariance ``t.cov_ne``;
        velocity, attitude, biases and error states, and their covariances, the parent's.
        """
        keys, cov = joint
        est = parent.est
        pose = est.atPose3(X(j))
        r = pose.translation() + shift
        lla = earth.ecef_to_lla(r[None])[0]
        C_ne = earth.C_en(lla[0], lla[1]).T
        seed_cov = hyp.seeded_covariance(cov, pose.rotation().matrix(), C_ne, t.cov_ne)
        v0 = gtsam.Values()
        for key in keys:
            hyp.insert_from(v0, est, key)
        v0.update(X(j), gtsam.Pose3(pose.rotation(), r))
        t.window.restart(j)
        t.window.add(j, [hyp.dense_prior(keys, v0, seed_cov)], v0)
        t.est = t.window.estimate()
        t.state = gtsam.NavState(t.est.atPose3(X(j)), t.est.atVector(V(j)))
        t.bias, t.e = parent.bias, np.array(parent.e)
        t.gravity = {i: g for i, g in parent.gravity.items() if i >= j}

    def _joint(self, t: OnlineWindow, j: int) -> tuple | None:
        """Window t's joint marginal of keyframe j's variables: (keys, covariance), or None."""
        keys = [X(j), V(j), B(j)] + ([E(j)] if self.problem.errors.dim else [])
        try:
            jm = t.window.isam.jointMarginalCovariance(keys)
        except RuntimeError:
            return None
        return keys, np.block([[jm.at(a, b) for b in keys] for a in keys])

    def _evidence(self, t: OnlineWindow, k: int, motion: list, meas: list, vals) -> float:
        """Hypothesis t's log-likelihood of keyframe k's measurements (NaN if unavailable)."""
        joint = self._joint(t, k - 1)
        if joint is None:
            return math.nan
        keys, cov = joint
        v = gtsam.Values(vals)
        for key in keys:
            hyp.insert_from(v, t.est, key)
        try:
            return hyp.log_evidence(keys, cov, motion, meas, v)
        except (RuntimeError, np.linalg.LinAlgError):
            return math.nan
