"""Custom factors: microseconds per evaluation and per linearisation, beside a built-in factor.

Figures (median over repeats, this machine):
- ``factor.unwhitenedError(values)`` and ``factor.linearize(values)`` called from Python for
  the altimeter, gradiometer (real EGM2008 grid, with and without a lever arm) and max-mixture
  factors, and for ``gtsam.PriorFactorPose3`` as the built-in reference; the custom figures include
  GTSAM's copy of the Values into the callback (one variable here; how that grows with the graph:
  docs/modelling.md, "GTSAM, as measured here");
- the online smoother's ``keyframe_factor`` with a keyframe's 5 s of measurements (5 shots and
  5 altimeter readings, on the pose and the velocity): one callback where the per-measurement
  factors took ten;
- the batched numpy functions, per residual, over a flight's worth of points (11,370);
- fitting the mixture prior to a 500-particle cloud (ms).

Target: the batched residual functions at most 10 us per residual (with Jacobian), so one
Gauss-Newton iteration over a full flight's 11,370 shots costs ~0.1 s against the 60 s batch
budget. The per-call factor figures have no target (reported beside the built-in).
"""

from __future__ import annotations

import gtsam
import numpy as np

from bench import median_time
from gravfg import earth
from gravfg.config import Gradiometer
from gravfg.factors import (
    GaussianMixture2D,
    KeyframeMeasurements,
    ShotModel,
    altimeter_factor,
    altimeter_residuals,
    gradiometer_factor,
    gradiometer_residuals,
    keyframe_factor,
    max_mixture_factor,
    max_mixture_residuals,
)
from gravfg.maps import default_database

N_FLIGHT = 11370
BATCH_TARGET_US = 10.0


def _median_us(f, repeats: int, number: int) -> float:
    f()  # warm up
    return median_time(f, repeats, number) * 1e6


def _row(name: str, us: float, target: float | None = None) -> dict:
    return {
        "name": name,
        "median": us,
        "unit": "us",
        "target": target,
        "passed": None if target is None else bool(us <= target),
    }


def run(quick: bool = False) -> list[dict]:
    reps, number = (5, 200) if quick else (15, 1000)
    rng = np.random.default_rng(0)
    db = default_database()
    model = ShotModel.from_config(Gradiometer())
    lla = np.array([np.radians(48.0), np.radians(0.5), 3000.0])
    r = earth.lla_to_ecef(lla)
    key = gtsam.symbol("x", 0)
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.02, -0.01), r)
    values = gtsam.Values()
    values.insert(key, pose)
    dgz = float(db.evaluate(lla[0], lla[1], lla[2]).dgz_dz)
    s0, s1 = np.sin(1.0) + 1e-3, np.sin(1.0 - model.k_phase * dgz) - 1e-3
    covs = np.array([np.eye(2) * 300.0**2, np.diag([250.0**2, 400.0**2]), np.eye(2) * 1e5])
    mix = GaussianMixture2D(
        np.array([0.5, 0.3, 0.2]), np.array([[0, 0], [2000, 300], [-1500, 800.0]]), covs, lla
    )
    factors = {
        "PriorFactorPose3 (built-in)": gtsam.PriorFactorPose3(
            key, pose, gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
        ),
        "altimeter_factor": altimeter_factor(key, 2990.0, 5.0),
        "gradiometer_factor": gradiometer_factor(key, s0, s1, model, db),
        "gradiometer_factor, lever arm": gradiometer_factor(
            key, s0, s1, model, db, offset_b=np.array([200.0, 1.0, -2.0])
        ),
        "max_mixture_factor (3 components)": max_mixture_factor(key, mix, inflation=2.0),
    }
    vkey = gtsam.symbol("v", 0)
    values.insert(vkey, np.array([80.0, -50.0, 0.3]))
    tau = np.arange(5.0)
    factors["keyframe_factor (5 shots + 5 altimeter readings)"] = keyframe_factor(
        key, KeyframeMeasurements(
            alt_h=np.full(5, 2990.0), alt_tau=tau, alt_offset_b=np.zeros((5, 3)), alt_sigma=5.0,
            s0=np.full(5, s0), s1=np.full(5, s1), shot_tau=tau, shot_offset_b=np.zeros((5, 3)),
            shot_sigma=model.sigma_s, model=model, database=db,
            gravity_e=np.array([0.0, 0.0, -9.8]),
        ), velocity_key=vkey,
    )  # fmt: skip
    rows = []
    for name, f in factors.items():
        rows.append(_row(f"{name}: evaluate", _median_us(lambda f=f: f.unwhitenedError(values),
                                                         reps, number)))  # fmt: skip
        rows.append(_row(f"{name}: linearize", _median_us(lambda f=f: f.linearize(values),
                                                          reps, number)))  # fmt: skip

    # batched, one flight's worth of shots along ~1000 km
    m = 2000 if quick else N_FLIGHT
    lat = np.radians(np.linspace(53.4, 43.6, m))
    lon = np.radians(np.linspace(-2.98, 1.44, m))
    pts = earth.lla_to_ecef(np.stack([lat, lon, 3000.0 + rng.normal(0, 5, m)], axis=-1))
    g = db.evaluate(lat, lon, 3000.0).dgz_dz
    u = rng.uniform(0, 2 * np.pi, m)
    b0 = np.sin(u) + 1e-3 * rng.standard_normal(m)
    b1 = np.sin(u - model.k_phase * g) + 1e-3 * rng.standard_normal(m)
    hm = np.full(m, 3000.0)
    breps = 3 if quick else 7
    batched = {
        "gradiometer_residuals": lambda: gradiometer_residuals(pts, b0, b1, model, db),
        "altimeter_residuals": lambda: altimeter_residuals(pts, hm),
        "max_mixture_residuals (3 components)": lambda: max_mixture_residuals(pts, mix, 2.0),
    }
    for name, f in batched.items():
        rows.append(_row(f"{name}: per residual ({m} at once)",
                         _median_us(f, breps, 1) / m, BATCH_TARGET_US))  # fmt: skip

    # the PF -> smoother hand-over: a 500-particle two-mode cloud summarised with k_max = 3
    n = 500
    lab = rng.random(n) < 0.4
    ne = np.where(lab[:, None], [2500.0, 400.0], 0.0) + rng.normal(0.0, 300.0, (n, 2))
    cloud = earth.ecef_to_lla(mix.to_ecef(ne))
    wts = rng.uniform(0.5, 1.5, n)
    fit_ms = _median_us(
        lambda: GaussianMixture2D.from_particles(cloud, wts, k_max=3, rng=np.random.default_rng(1)),
        3 if quick else 9,
        1,
    )
    rows.append(_row("GaussianMixture2D.from_particles (500 particles, k_max 3)", fit_ms / 1e3))
    rows[-1]["unit"] = "ms"
    return rows


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
