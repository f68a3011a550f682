"""The cost of the smoothers' error states (at most 30 % more time per flight).

One realistic flight (``liverpool_toulouse_realistic``), the same sensor data, each smoother
run twice: with the realistic scenario's models (altimeter bias and Gauss-Markov states, the
map-error state, the disturbance walk, multi-modal priors) and with the paper's (none of
them). Wall times include the smoother's internal PF run, as in ``bench_smoother``.
``--quick``: 1800 s of the route; default: 5400 s (the sensitivity table's flights).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from gravfg import config
from gravfg.estimators.smoother import run_batch, run_isam2
from gravfg.maps import default_database
from gravfg.runs.runner import simulate_flight

#: The paper's estimator models (the realistic world unchanged).
PAPER_MODELS = {
    "smoother.altimeter_error": "ignore",
    "smoother.map_error": "ignore",
    "smoother.gravity_disturbance": "ignore",
    "smoother.priors": "inflated",
    "smoother.online_priors": "inflated",
    "smoother.online_linearisation": "local",
}
TARGET = 1.3


def _row(name, value, unit, target=None, passed=None):
    return dict(name=name, median=float(value), unit=unit, target=target, passed=passed)


def run(quick: bool = False) -> list[dict]:
    dur = 1800.0 if quick else 5400.0
    s = config.load("liverpool_toulouse_realistic", {"route.duration_s": dur})
    paper = s.with_overrides(PAPER_MODELS)
    db = default_database()
    _, data = simulate_flight(s, 0, db)
    rows = []
    for name, fn in (("batch", run_batch), ("isam2", run_isam2)):
        wall = {}
        for label, sc in (("paper", paper), ("states", s)):
            t0 = time.perf_counter()
            est = fn(sc, data, db, np.random.default_rng(7))
            wall[label] = time.perf_counter() - t0
            fb = np.nanmax(est.extra["fallback"])
            print(f"{name} {label}: {wall[label]:.1f} s (fallback {fb:.0f})", file=sys.stderr)
        ratio = wall["states"] / wall["paper"]
        rows += [
            _row(f"{name}, {dur:.0f} s realistic flight, paper's models", wall["paper"], "s"),
            _row(f"{name}, same flight, with the error states", wall["states"], "s"),
            _row(f"{name}: error states / paper's models", ratio, "x", TARGET, ratio <= TARGET),
        ]
    return rows


if __name__ == "__main__":
    for r in run("--quick" in sys.argv):
        print(r)
