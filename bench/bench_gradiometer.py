"""Gradiometer: point-to-ellipse distance for the particle filter, simulator and ellipse fit.

Targets: ``ellipse_distance`` of one shot against 500 particles <= 40 us median (the whole PF
update has 150 us); the ellipse fit over a 3-hour flight (11,370 shots) well under 1 s;
simulating the flight's shots likewise.
"""

from __future__ import annotations

import numpy as np

from bench import median_time
from gravfg import instrument
from gravfg.config import Gradiometer
from gravfg.estimators import ellipse_fit
from gravfg.sim import gradiometer

N_FLIGHT = 11370


def _flight(cfg: Gradiometer, rng: np.random.Generator):
    t = np.arange(N_FLIGHT, dtype=float)
    g = 3.07e-6 + 20e-9 * np.sin(2 * np.pi * t / 300.0)
    return t, g, gradiometer.simulate_shots(t, g, cfg, rng)


def run(quick: bool = False) -> list[dict]:
    cfg = Gradiometer()
    rng = np.random.default_rng(0)
    reps = 200 if quick else 2000

    # The PF's call: one measured pair (within noise of its ellipse) against 500 particles whose
    # gradients spread over +-30 E around the truth.
    dphi_true = instrument.phase_scale(cfg) * 3.07e-6
    u = 1.234
    s0 = float(np.sin(u) + 1e-3)
    s1 = float(np.sin(u - dphi_true) - 1e-3)
    particles = dphi_true + instrument.phase_scale(cfg) * rng.normal(0.0, 30e-9, 500)
    instrument.ellipse_distance(s0, s1, particles)  # compile / load the cache
    t_pf = median_time(lambda: instrument.ellipse_distance(s0, s1, particles), reps)

    # Arbitrary points (mostly far from their ellipse: the robust path does more work).
    x, y = rng.uniform(-2, 2, (2, 500))
    d_any = rng.uniform(-4, 4, 500)
    instrument.ellipse_distance(x, y, d_any)
    t_any = median_time(lambda: instrument.ellipse_distance(x, y, d_any), reps // 4)

    # The smoother's call: every shot of the flight against its own ellipse.
    t, g, shots = _flight(cfg, rng)
    ok = shots.valid
    sx, sy, sd = shots.s0[ok], shots.s1[ok], shots.dphi_true[ok]
    t_smooth = median_time(lambda: instrument.ellipse_distance(sx, sy, sd), 20)

    t_sim = median_time(lambda: gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(1)), 10)
    ellipse_fit.fit_gradient(shots, cfg, 20)
    t_fit = median_time(lambda: ellipse_fit.fit_gradient(shots, cfg, 20), 5 if quick else 20)

    rows = [
        dict(
            name="ellipse_distance, 1 shot x 500 particles",
            median=t_pf * 1e6,
            unit="us",
            target=40.0,
        ),
        dict(
            name="ellipse_distance, 500 arbitrary points",
            median=t_any * 1e6,
            unit="us",
            target=None,
        ),
        dict(
            name=f"ellipse_distance, {N_FLIGHT} shots (smoother pass)",
            median=t_smooth * 1e3,
            unit="ms",
            target=None,
        ),
        dict(name=f"simulate_shots, {N_FLIGHT} shots", median=t_sim * 1e3, unit="ms", target=100.0),
        dict(
            name=f"fit_gradient, {N_FLIGHT} shots, window 20",
            median=t_fit * 1e3,
            unit="ms",
            target=500.0,
        ),
    ]
    for r in rows:
        r["passed"] = None if r["target"] is None else r["median"] <= r["target"]
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run())
