"""Where one flight's time goes, per estimator and part, beside the floor its arithmetic implies.

One flight of the paper's scenario (the full route; 1800 s with ``--quick``) and, without
``--quick``, one flight of the realistic scenario are run through
:func:`gravfg.estimators.registry.run_estimators` (``ins``, ``pf``, ``mpf``, ``isam2``,
``batch``, in the scenario's order: the online smoother runs the smoothers' PF, the batch
reuses it from the cache) with timers wrapped around named functions, for the measurement
only. Each part's time is exclusive (a part called inside another is taken out of it), and
"glue" is the estimator's wall time less its parts:

- preintegration: ``ImuChain.__init__`` (the compiled ``preintegration.preintegrate`` of every
  IMU sample, then per keyframe its synthetic path's ``integrateMeasurement`` calls and the
  noise model);
- PF run inside the smoothers: ``priors.PRIOR_SOURCES[...]`` (the filter with its clouds);
- mixture fits: ``GaussianMixture2D.from_particles`` and ``modes.cloud_modes``;
- the PFs' own steps: ``advance`` (INS and particle prediction), ``weigh`` (likelihood),
  ``resample_step``, ``correct``; the PF's compiled loop (:mod:`gravfg.estimators.pf_loop`)
  as one part, its kernel ``_run_segment`` (all four steps), and its ``_covariances``; its
  process noise (numpy's normal draws between segments) is in the glue;
- linearisation: the custom factors' Python callbacks (every ``gtsam.CustomFactor``'s error
  function, wrapped where it is built), the batch's ``Problem.batch_linear_graph``, the
  batch's line-search cost (``solve._cost``, with the retraction around it);
- solve: the batch's ``_eliminate`` (QR), the online ``SlidingWindow.add``/``rebuild``/
  ``restart``/``estimate`` (iSAM2 update and back-substitution, net of the callbacks);
- marginals: ``chain_marginals``/``horizontal_cov_ne`` and the marginals' elimination (batch),
  ``SlidingWindow.marginal_covariance`` (online), the window's marginalisation ``slide``;
- values: ``Problem.initial_values``/``nav_values`` (gtsam.Values built key by key);
- factor assembly and prediction (online): ``KeyframeAssembly.factors``/``tied``,
  ``OnlineWindow.predict``.

Floors: preintegration is measured, a numba loop of the same per-sample update (rotation,
velocity, position increments, the 9 x 9 covariance propagation and the bias Jacobians) times
the samples; the batch's QR solve is measured, numpy's batched QR of one block per keyframe
per elimination (an upper bound: it reduces every column of the block, the elimination half);
the others are estimates of their arithmetic at :data:`FLOP_RATE` (stated in the
table's notes). The timers add about 1 us per wrapped call (a few per keyframe or shot, one per
callback), which is within the glue.
"""

from __future__ import annotations

import functools
import sys
import time
from collections import defaultdict

import numpy as np

#: Sustained flop rate of compiled scalar code on small blocks, one core, flop/s: the
#: assumption behind the estimated floors (a 2-3 GHz core at about one flop a cycle).
FLOP_RATE = 2e9

#: Estimated arithmetic: one EM iteration per particle and component (the 2 x 2 Gaussian's
#: log-density, responsibilities, weighted moments), flop; EM iterations per fit assumed.
EM_FLOP = 40
EM_ITERATIONS = 30
#: One custom factor callback's residual and Jacobian in compiled code (map evaluation with
#: gradient, a few 3 x 3 products), s.
CALLBACK_S = 1e-6
#: One keyframe's linearisation in the batch (an IMU factor's 9 x 30 Jacobian, the bias and
#: measurement rows, the map with gradient at each shot), flop.
BATCH_LINEARISE_FLOP = 2e4

ESTIMATORS = ["ins", "pf", "mpf", "isam2", "batch"]
PF_RUN = "PF run (smoothers' priors)"
#: The PF's compiled loop over shots (prediction, likelihood, resampling, correction).
COMPILED_LOOP = "compiled shot loop (predict, weigh, resample, correct)"
#: Estimated arithmetic per particle and shot, flop: the likelihood (the map's bicubic
#: gradient at the candidate position, the signed distance, a log-Gaussian), the prediction
#: (a few states and their noise), the correction (weighted mean, re-centring), resampling.
PARTICLE_FLOP = {"likelihood (weigh)": 400, "INS + particle prediction": 60,
                 "correction": 30, "resampling": 10}  # fmt: skip
#: One strapdown step (attitude increment, specific force rotation, gravity, velocity and
#: position), flop per IMU sample.
STRAPDOWN_FLOP = 300


class Timers:
    """Exclusive wall time per (estimator, part): a part entered inside another pauses it."""

    def __init__(self) -> None:
        self.sec: dict[tuple[str, str], float] = defaultdict(float)
        self.calls: dict[tuple[str, str], int] = defaultdict(int)
        self.count: dict[str, float] = defaultdict(float)
        self.estimator = "?"
        self._stack: list[list] = []  # [part, start, paused seconds]

    def enter(self, part: str) -> None:
        now = time.perf_counter()
        if part != "mixture fits" and any(f[0] == PF_RUN for f in self._stack):
            part = PF_RUN  # the smoothers' PF run is one part, its own steps inside it
        if self._stack:
            top = self._stack[-1]
            self.sec[(self.estimator, top[0])] += now - top[1]
        self._stack.append([part, now])

    def leave(self) -> None:
        now = time.perf_counter()
        part, start = self._stack.pop()
        self.sec[(self.estimator, part)] += now - start
        self.calls[(self.estimator, part)] += 1
        if self._stack:
            self._stack[-1][1] = now

    def wrap(self, fn, part):
        """``fn`` timed as ``part`` (a str, or ``part(*args)`` choosing it)."""

        @functools.wraps(fn)
        def timed(*args, **kw):
            self.enter(part(*args, **kw) if callable(part) else part)
            try:
                return fn(*args, **kw)
            finally:
                self.leave()

        return timed


class _Patches:
    """Module attributes replaced for the measurement, put back on exit."""

    def __init__(self) -> None:
        self.saved: list = []

    def set(self, owner, name: str, value) -> None:
        self.saved.append((owner, name, owner.__dict__[name] if isinstance(owner, type) else
                           getattr(owner, name)))  # fmt: skip
        setattr(owner, name, value)

    def undo(self) -> None:
        for owner, name, value in reversed(self.saved):
            setattr(owner, name, value)
        self.saved.clear()


def _tag_estimators(tm: Timers, p: _Patches) -> None:
    """Which estimator is running: the registry's runners, and the prior source's estimator
    the registry runs through ``priors.filter_estimate``, set around each call."""
    from gravfg.estimators import registry
    from gravfg.estimators.smoother import priors

    # which estimator is running: the registry's runners, set around each call
    reg = registry._registry

    def _reg():
        out = reg()
        for name, fn in out.items():

            def run(*a, _fn=fn, _name=name, **kw):
                tm.estimator = _name
                tm.enter("glue")
                try:
                    return _fn(*a, **kw)
                finally:
                    tm.leave()

            out[name] = run
        return out

    p.set(registry, "_registry", _reg)
    filter_estimate = priors.filter_estimate

    def _filter_estimate(scenario, *a, **kw):
        # the registry calls this, not its own runner, for the prior source's estimator
        tm.estimator = scenario.smoother.prior_source
        tm.enter("glue")
        try:
            return filter_estimate(scenario, *a, **kw)
        finally:
            tm.leave()

    p.set(priors, "filter_estimate", _filter_estimate)


def _instrument(tm: Timers) -> _Patches:
    import gtsam

    from gravfg.estimators import driver, modes, mpf, pf, pf_loop
    from gravfg.estimators.smoother import graph, imu_model, priors, solve
    from gravfg.factors import mixture

    p = _Patches()
    _tag_estimators(tm, p)

    chain_init = imu_model.ImuChain.__init__

    def _chain(self, data, *a, **kw):
        before = list(imu_model._LAST_CHAIN)
        tm.enter("preintegration")
        try:
            chain_init(self, data, *a, **kw)
        finally:
            tm.leave()
        reused = bool(before) and imu_model._LAST_CHAIN[0] is before[0]
        if not reused:  # the flight's other smoother's chain: no samples integrated here
            tm.count[f"{tm.estimator}:samples"] += (self.n - 1) * self.steps

    p.set(imu_model.ImuChain, "__init__", _chain)
    # the filter run is the PF (MPF) estimator's own work, its steps timed as its parts; run by
    # a smoother (no PF estimator before it in the flight) it is one part of the smoother's
    sources = dict(priors.PRIOR_SOURCES)
    which = lambda *a, **kw: PF_RUN if tm.estimator in ("isam2", "batch") else "glue"  # noqa: E731
    p.set(priors, "PRIOR_SOURCES", {k: tm.wrap(v, which) for k, v in sources.items()})
    fp = mixture.GaussianMixture2D.__dict__["from_particles"].__func__

    def _fit(cls, lla, weights, *a, **kw):
        tm.count[f"{tm.estimator}:fits"] += 1
        tm.count[f"{tm.estimator}:fit_particles"] += len(weights)
        tm.count[f"{tm.estimator}:fit_k"] += kw.get("k_max", 3) * len(weights)
        return fp(cls, lla, weights, *a, **kw)

    p.set(mixture.GaussianMixture2D, "from_particles",
          classmethod(tm.wrap(_fit, "mixture fits")))  # fmt: skip
    p.set(modes, "cloud_modes", tm.wrap(modes.cloud_modes, "mixture fits"))
    for flight in (pf.PfFlight, mpf.MpfFlight):
        p.set(flight, "advance", tm.wrap(flight.advance, "INS + particle prediction"))
        weigh = tm.wrap(flight.weigh, "likelihood (weigh)")

        def _weigh(self, x, shot, _w=weigh):
            out = _w(self, x, shot)
            tm.count[f"{tm.estimator}:particle_shots"] += len(out[0])
            return out

        p.set(flight, "weigh", _weigh)
        p.set(flight, "correct", tm.wrap(flight.correct, "correction"))
    p.set(driver, "resample_step", tm.wrap(driver.resample_step, "resampling"))
    # the PF's compiled loop (pf_loop): its kernel does all four steps; the process noise is
    # drawn by numpy between its segments (in the glue)
    segment = tm.wrap(pf_loop._run_segment, COMPILED_LOOP)

    def _segment(ja, jb, k0, x, p_, *a, _s=segment):
        tm.count[f"{tm.estimator}:particle_shots"] += (jb - ja) * p_.shape[0]
        return _s(ja, jb, k0, x, p_, *a)

    p.set(pf_loop, "_run_segment", _segment)
    p.set(pf_loop, "_covariances", tm.wrap(pf_loop._covariances, "cloud covariances"))

    custom = gtsam.CustomFactor

    def _custom(noise, keys, error):
        def timed(this, values, H):
            tm.enter("linearisation (custom factor callbacks)")
            try:
                return error(this, values, H)
            finally:
                tm.leave()

        return custom(noise, keys, timed)

    p.set(gtsam, "CustomFactor", _custom)
    P = graph.Problem
    problem_init = P.__init__

    def _problem(self, *a, **kw):
        problem_init(self, *a, **kw)
        tm.count["n_errors"] = self.n_errors

    p.set(P, "__init__", _problem)
    for meth in ("initial_values", "nav_values"):
        p.set(P, meth, tm.wrap(getattr(P, meth), "values (gtsam.Values built)"))
    p.set(P, "batch_linear_graph", tm.wrap(P.batch_linear_graph, "linearisation (batch)"))
    p.set(solve, "_cost", tm.wrap(solve._cost, "line search (retract + cost)"))
    p.set(solve, "_eliminate", tm.wrap(solve._eliminate, lambda lin, n, what, *a: (
        "marginals" if "marginals" in what else "solve")))  # fmt: skip
    p.set(solve, "chain_marginals", tm.wrap(solve.chain_marginals, "marginals"))
    p.set(solve, "horizontal_cov_ne", tm.wrap(solve.horizontal_cov_ne, "marginals"))
    W = solve.SlidingWindow
    for meth in ("add", "rebuild", "restart", "estimate"):
        p.set(W, meth, tm.wrap(getattr(W, meth), "solve"))
    p.set(W, "marginal_covariance", tm.wrap(W.marginal_covariance, "marginals"))
    p.set(W, "slide", tm.wrap(W.slide, "marginalisation (window slide)"))
    A = solve.KeyframeAssembly
    for meth in ("factors", "tied"):
        p.set(A, meth, tm.wrap(getattr(A, meth), "factor assembly"))
    p.set(solve.OnlineWindow, "predict", tm.wrap(solve.OnlineWindow.predict, "prediction"))
    return p


def _preintegration_kernel():  # noqa: C901 - one flat compiled kernel, as GTSAM writes it
    from numba import njit

    from gravfg.earth.rotations import _rodrigues_into

    @njit(cache=False)
    def mm(A, B, C, n, m, q):  # pragma: no cover - compiled
        for i in range(n):
            for j in range(q):
                acc = 0.0
                for k in range(m):
                    acc += A[i, k] * B[k, j]
                C[i, j] = acc

    @njit(cache=False)
    def run(f, w, dt, steps):  # noqa: C901  # pragma: no cover - compiled
        # GTSAM's per-sample update of PreintegratedImuMeasurements, without allocation: the
        # increments, the 9 x 9 covariance A P A^T + Q (dense, as Eigen's fixed-size product)
        # and the five 3 x 3 bias Jacobians
        R = np.eye(3)
        dR = np.zeros((3, 3))
        Rn = np.zeros((3, 3))
        Fx = np.zeros((3, 3))
        T = np.zeros((3, 3))
        dv = np.zeros(3)
        dp = np.zeros(3)
        acc = np.zeros(3)
        P = np.zeros((9, 9))
        AP = np.zeros((9, 9))
        A = np.eye(9)
        J = np.zeros((5, 3, 3))  # dR/dbw, dv/dba, dv/dbw, dp/dba, dp/dbw
        out = 0.0
        for k in range(f.shape[0]):
            if k % steps == 0:
                R[:] = 0.0
                for i in range(3):
                    R[i, i] = 1.0
                dv[:] = 0.0
                dp[:] = 0.0
                P[:] = 0.0
                J[:] = 0.0
            t0, t1, t2 = w[k, 0] * dt, w[k, 1] * dt, w[k, 2] * dt
            _rodrigues_into(t0, t1, t2, dR)  # the package's own no-allocation Rodrigues
            for i in range(3):
                acc[i] = R[i, 0] * f[k, 0] + R[i, 1] * f[k, 1] + R[i, 2] * f[k, 2]
            Fx[0, 1], Fx[0, 2], Fx[1, 2] = -acc[2], acc[1], -acc[0]
            Fx[1, 0], Fx[2, 0], Fx[2, 1] = acc[2], -acc[1], acc[0]
            for i in range(3):
                dp[i] += dv[i] * dt + 0.5 * acc[i] * dt * dt
                dv[i] += acc[i] * dt
            mm(Fx, R, T, 3, 3, 3)
            for i in range(3):
                for j in range(3):
                    A[i, j] = dR[j, i]
                    A[3 + i, j] = -T[i, j] * dt
                    A[6 + i, j] = -0.5 * T[i, j] * dt * dt
                A[6 + i, 3 + i] = dt
            mm(A, P, AP, 9, 9, 9)
            for i in range(9):
                for j in range(9):
                    v = 0.0
                    for m in range(9):
                        v += AP[i, m] * A[j, m]
                    P[i, j] = v
                P[i, i] += 1e-8 * dt
            mm(Fx, J[0], T, 3, 3, 3)
            for i in range(3):
                for j in range(3):
                    J[3, i, j] += J[1, i, j] * dt - 0.5 * R[i, j] * dt * dt
                    J[4, i, j] += J[2, i, j] * dt - 0.5 * T[i, j] * dt * dt
                    J[1, i, j] -= R[i, j] * dt
                    J[2, i, j] -= T[i, j] * dt
            for i in range(3):
                for j in range(3):
                    v = -dt if i == j else 0.0
                    for m in range(3):
                        v += dR[m, i] * J[0, m, j]
                    T[i, j] = v
            J[0] = T
            mm(R, dR, Rn, 3, 3, 3)
            R[:] = Rn
            out += P[0, 0] + dp[0]
        return out

    return run


def preintegration_floor_per_sample(n: int = 200_000) -> float:
    """Seconds per IMU sample of a compiled preintegration update (median of 3 runs)."""
    run = _preintegration_kernel()
    rng = np.random.default_rng(0)
    f = rng.normal(0.0, 1.0, (n, 3)) + np.array([0.0, 0.0, -9.8])
    w = rng.normal(0.0, 1e-3, (n, 3))
    run(f[:100], w[:100], 0.01, 100)
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        run(f, w, 0.01, 100)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) / n


def qr_floor(n: int, S: int, passes: int) -> float:
    """Seconds of ``passes`` batched QRs of one (2S + S) x 2S block per keyframe (numpy)."""
    rng = np.random.default_rng(0)
    blocks = rng.normal(size=(n, 3 * S, 2 * S))
    t0 = time.perf_counter()
    np.linalg.qr(blocks, mode="r")
    return (time.perf_counter() - t0) * passes


def _flight(name: str, overrides: dict, tm: Timers, floors: dict) -> dict:
    from gravfg import config
    from gravfg.estimators import registry
    from gravfg.estimators.smoother import imu_model, priors
    from gravfg.maps import default_database
    from gravfg.runs.runner import simulate_flight

    db = default_database()
    # the numba kernels compile at their first call: a short flight first, untimed
    warm = config.load(name, {**overrides, "route.duration_s": 300.0})
    _, wdata = simulate_flight(warm, 0, db)
    registry.run_estimators(warm, wdata, ESTIMATORS, db, flight_index=0)
    s = config.load(name, overrides)
    _, data = simulate_flight(s, 0, db)
    priors._LAST_RUN.clear()
    priors._LAST_PRIORS.clear()
    imu_model._LAST_CHAIN.clear()
    order = [e for e in s.montecarlo.estimators if e in ESTIMATORS]
    order += [e for e in ESTIMATORS if e not in order]
    patches = _instrument(tm)
    try:
        out = registry.run_estimators(s, data, order, db, flight_index=0)
    finally:
        patches.undo()
    walls = {k: v[1] for k, v in out.items()}
    ne = int(tm.count.get("n_errors", 0))
    duration = data.f_ib_b.shape[0] * data.dt
    n_batch = int(duration / s.smoother.keyframe_interval_s) + 1
    n_online = int(duration / s.smoother.online_keyframe_interval_s) + 1
    floors.update(S=15 + int(ne), n_batch=n_batch, n_online=n_online,
                  n_shots=len(data.shots.t), samples=data.f_ib_b.shape[0])  # fmt: skip
    for e in order:
        tm.sec[(e, "glue")] = max(
            walls[e] - sum(v for (ee, part), v in tm.sec.items() if ee == e and part != "glue"),
            0.0,
        )
    return walls


def _floor(tm: Timers, e: str, part: str, fl: dict, per_sample: float, walls) -> tuple:
    """(seconds, note) of the floor of one part."""
    S, calls = fl["S"], tm.calls[(e, part)]
    if part == "preintegration":
        n = tm.count[f"{e}:samples"]
        return n * per_sample, f"measured: {n:.0f} samples x {per_sample * 1e9:.0f} ns (numba)"
    if part == PF_RUN:
        return 0.0, "0: the pf/mpf estimator's run, reused when that estimator runs first"
    if part == "mixture fits":
        nk = tm.count[f"{e}:fit_k"]
        est = nk * EM_ITERATIONS * EM_FLOP / FLOP_RATE
        return est, (f"estimate: {tm.count[f'{e}:fits']:.0f} fits, sum N k = {nk:.3g} x "
                     f"{EM_ITERATIONS} EM iterations x {EM_FLOP} flop")  # fmt: skip
    if part == "linearisation (custom factor callbacks)":
        return calls * CALLBACK_S, f"estimate: {calls} callbacks x {CALLBACK_S * 1e6:g} us"
    if part == "linearisation (batch)":
        n = fl["n_batch"]
        est = calls * n * BATCH_LINEARISE_FLOP / FLOP_RATE
        return est, f"estimate: {calls} passes x {n} keyframes x {BATCH_LINEARISE_FLOP:g} flop"
    if part == "solve" and e == "batch":
        q = qr_floor(fl["n_batch"], S, calls)
        return q, (
            f"measured, an upper bound: {calls} x batched numpy QR of {fl['n_batch']} "
            f"({3 * S}x{2 * S}) blocks, all columns (the elimination needs {S})"
        )
    if part == "marginals" and e == "batch":
        n = fl["n_batch"]
        est = n * 6 * S**3 / FLOP_RATE + qr_floor(n, S, 1)
        return est, f"one QR pass (measured) + {n} x 6 S^3 flop (S = {S})"
    if part == "line search (retract + cost)":
        n = fl["n_batch"]
        est = calls * n * BATCH_LINEARISE_FLOP / 4 / FLOP_RATE
        return est, f"estimate: {calls} costs x {n} keyframes x {BATCH_LINEARISE_FLOP / 4:g} flop"
    if part in ("solve", "marginals", "marginalisation (window slide)"):
        est = calls * 3 * (2 * S) ** 3 / FLOP_RATE
        return est, f"estimate: {calls} calls x one (2S)^3 QR block, S = {S}"
    if part == COMPILED_LOOP:
        # compiled already: the kernel is its own floor (the flop estimate, at FLOP_RATE, is
        # above what it measures)
        ns = tm.count[f"{e}:particle_shots"]
        flop = sum(PARTICLE_FLOP.values())
        est = (ns * flop + fl["samples"] * STRAPDOWN_FLOP) / FLOP_RATE
        t = tm.sec[(e, part)]
        return t, (f"measured: the compiled kernel, {t / ns * 1e9:.0f} ns a particle-shot "
                   f"({ns:.3g}; at {flop} flop each and {FLOP_RATE / 1e9:g} Gflop/s: "
                   f"{est:.2f} s)")  # fmt: skip
    if part == "cloud covariances":
        ns = tm.count[f"{e}:particle_shots"]
        return ns * 8 / FLOP_RATE, f"estimate: {ns:.3g} particle-shots x 8 flop"
    if part in PARTICLE_FLOP:
        ns = tm.count[f"{e}:particle_shots"]
        est = ns * PARTICLE_FLOP[part] / FLOP_RATE
        if part == "INS + particle prediction":
            est += fl["samples"] * STRAPDOWN_FLOP / FLOP_RATE
        return est, (
            f"estimate: {ns:.3g} particle-shots x {PARTICLE_FLOP[part]} flop"
            + (f" + samples x {STRAPDOWN_FLOP} flop" if "INS" in part else "")
        )
    if e == "ins" and part == "glue":
        n = fl["samples"]
        return n * STRAPDOWN_FLOP / FLOP_RATE, f"estimate: {n} samples x {STRAPDOWN_FLOP} flop"
    return 0.0, "no arithmetic of its own"


def _table(label: str, tm: Timers, walls: dict, fl: dict, per_sample: float) -> tuple:
    lines = [f"### {label}", "", "| estimator | part | seconds | share of the estimator | "
             "floor (s) | floor derived from |", "|---|---|---|---|---|---|"]  # fmt: skip
    rows = []
    for e, wall in walls.items():
        parts = sorted(((part, v) for (ee, part), v in tm.sec.items() if ee == e),
                       key=lambda kv: -kv[1])  # fmt: skip
        for part, v in parts:
            fs, note = _floor(tm, e, part, fl, per_sample, walls)
            fcell = "" if fs is None else f"{fs:.3g}"
            lines.append(f"| {e} | {part} | {v:.2f} | {100 * v / wall:.0f} % | {fcell} | {note} |")
            rows.append(dict(name=f"cost, {label}: {e}: {part}", median=float(v), unit="s",
                             target=None, passed=None))  # fmt: skip
        lines.append(f"| {e} | **total** | **{wall:.2f}** | 100 % | | |")
        rows.append(dict(name=f"cost, {label}: {e}: total", median=float(wall), unit="s",
                         target=None, passed=None))  # fmt: skip
    return "\n".join(lines), rows


#: The markdown tables of the last :func:`run`.
LAST_TABLE = ""


def run(quick: bool = False) -> list[dict]:
    """Per estimator and part, the seconds of one flight (rows); the markdown tables are
    printed to stderr and kept in :data:`LAST_TABLE`."""
    global LAST_TABLE
    per_sample = preintegration_floor_per_sample()
    flights = [("liverpool_toulouse", {"route.duration_s": 1800.0} if quick else {})]
    if not quick:
        flights.append(("liverpool_toulouse_realistic", {}))
    rows, tables = [], []
    for name, ov in flights:
        tm, fl = Timers(), {}
        t0 = time.perf_counter()
        walls = _flight(name, ov, tm, fl)
        label = f"{name}{' (1800 s)' if ov else ''}, flight 0"
        text, r = _table(label, tm, walls, fl, per_sample)
        print(f"{label}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        tables.append(text)
        rows += r
    LAST_TABLE = "\n\n".join(tables)
    print(LAST_TABLE, file=sys.stderr)
    return rows


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
    print(LAST_TABLE)
