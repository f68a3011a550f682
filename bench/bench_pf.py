"""The paper's PF: one update (500 particles) and one full flight; the MPF's update.

Targets: one PF update (map lookups, ellipse distances, weights, resampling)
<= 150 us median; one full flight INS + gradiometer + PF <= 5 s wall; one update at
20,000 particles (a cold start's cloud) <= 2 ms median, with and without drawing its process
noise (8 normals a particle, which the filter draws every shot). The MPF's update
(prediction with the motion conditioning of the 13 linear means, the altimeter's Kalman
update, the shot's weights, resampling, feedback and the cloud's covariance; the error model's
discretisation, once a minute, excluded) at 500 and 20,000 particles: targets 1 ms and 40 ms,
set from the first measurement with headroom (0.35 ms and 24 ms on a loaded shared 2-core
machine, load average 4.8; the 20,000-particle update is the per-particle prediction kernel,
13 ms, the map and ellipse, 5 ms, and the altimeter update, 2 ms).
"""

from __future__ import annotations

import time

import numpy as np

from gravfg import config
from gravfg.estimators import mpf, pf
from gravfg.maps import default_database
from gravfg.runs.runner import run_flight
from gravfg.sim import trajectory
from gravfg.sim.sensors import simulate


def _update_timings(
    repeats: int = 3000, particles: int | None = None, with_noise: bool = False
) -> np.ndarray:
    s = config.load("liverpool_toulouse")
    db = default_database()
    tr = trajectory.generate(s.route, s.ins)
    data = simulate(s, tr.__class__(**{**tr.__dict__}), 0, database=db, gradiometer=True)
    model = pf.CorrectionModel(s, db)
    rng = np.random.default_rng(0)
    n = particles or s.pf.particles
    filt = pf.BootstrapPF(model, n, rng, s.pf.resampling, 0.5, s.pf.gain, s.pf.feedback)
    x = data.x0.copy()
    ts = np.empty(repeats)
    block = None if with_noise else rng.standard_normal((20, n, pf.N_STATE))
    for j in range(repeats):
        shot = (float(data.shots.s0[j]), float(data.shots.s1[j]))
        t0 = time.perf_counter()
        noise = rng.standard_normal((n, pf.N_STATE)) if with_noise else block[j % block.shape[0]]
        filt.step(x, 1.0, shot, noise)
        ts[j] = time.perf_counter() - t0
    return ts[100:]


def _mpf_update_timings(n: int, repeats: int) -> np.ndarray:
    """Median-ready timings of one MPF shot update with ``n`` particles (s)."""
    s = config.load("liverpool_toulouse").with_overrides({"mpf.particles": n})
    db = default_database()
    tr = trajectory.generate(s.route.__class__(**{**s.route.__dict__, "duration_s": 600.0}),
                             s.ins)  # fmt: skip
    data = simulate(s, tr, 0, database=db, gradiometer=True)
    model = mpf.InsErrorMpfModel(s, db)
    rng = np.random.default_rng(0)
    filt = mpf.MarginalizedPF(n, rng, np.zeros(15), mpf.initial_covariance(s, data))
    x = data.x0.copy()
    ctx = mpf.Interval(x=x, dt=1.0)
    F, Q = model.transition(ctx)
    m = min(repeats, data.shots.t.size)
    ts = np.empty(m)
    for j in range(m):
        shot = (float(data.shots.s0[j]), float(data.shots.s1[j]))
        t0 = time.perf_counter()
        filt.predict(F, Q)
        filt.update_linear(*model.linear_measurement(ctx, x[2]))
        filt.reweight(model.loglik(filt.xn, ctx, shot))
        filt.resample_if_needed()
        mean = filt.mean()
        filt.shift(mean[:2], np.r_[mean[2:6], np.zeros(9)])
        filt.position_covariance()
        ts[j] = time.perf_counter() - t0
    return ts[min(20, m // 10) :]


def run(quick: bool = False) -> list[dict]:
    ts = _update_timings(500 if quick else 3000)
    rows = [
        dict(
            name="PF update, 500 particles (predict, map, ellipse, weights, resample, correct)",
            median=float(np.median(ts)) * 1e6,
            unit="us",
            target=150.0,
        )
    ]
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # as the estimators run
        for noise in (False, True):
            ts = _update_timings(300 if quick else 1000, 20000, with_noise=noise)
            rows.append(
                dict(
                    name="PF update, 20,000 particles"
                    + (" + drawing its process noise" if noise else ""),
                    median=float(np.median(ts)) * 1e3,
                    unit="ms",
                    target=2.0,
                )
            )
    for n, target in ((500, 1e-3), (20_000, 40e-3)):
        t = _mpf_update_timings(n, 100 if quick else 500)
        rows.append(
            dict(
                name=f"MPF update, {n:,} particles (predict + condition 13 linear means, "
                "altimeter KF, map, ellipse, weights, resample, feedback)",
                median=float(np.median(t)) * 1e3,
                unit="ms",
                target=target * 1e3,
            )
        )
    s = config.load("liverpool_toulouse")
    db = default_database()
    run_flight(s.with_overrides({"route.duration_s": 60.0}), 0, ["pf"], db)  # compile
    walls = []
    for i in range(1 if quick else 3):
        t0 = time.perf_counter()
        run_flight(s, i, ["ins", "ellipse_fit", "pf"], db)
        walls.append(time.perf_counter() - t0)
    rows.append(
        dict(
            name="one full flight: truth cached, IMU + INS + gradiometer + ellipse fit + PF",
            median=float(np.median(walls)),
            unit="s",
            target=5.0,
        )
    )
    for r in rows:
        r["passed"] = r["median"] <= r["target"]
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run())
