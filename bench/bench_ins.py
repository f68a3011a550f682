"""Truth + IMU + INS for the paper's flight; the unaided-INS Monte Carlo.

Targets: one full flight (~1.14 M 100 Hz steps) truth + IMU + INS <= 3 s;
50 flights <= 60 s on both cores; peak memory for 50 flights < 2 GiB.
"""

from __future__ import annotations

import resource
import tempfile
import time

from bench import median_time
from gravfg import config
from gravfg.estimators.ins import run_ins
from gravfg.sim import trajectory
from gravfg.sim.sensors import simulate


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    trajectory.generate(s.route, s.ins)  # compile and warm the cache

    def truth():
        trajectory.generate.cache_clear()
        trajectory.generate(s.route, s.ins)

    t_truth = median_time(truth, 3)
    tr = trajectory.generate(s.route, s.ins)
    t_flight = median_time(lambda: run_ins(s, simulate(s, tr, 0)), 5)
    rows = [
        dict(
            name="truth trajectory + ideal IMU, full flight", median=t_truth, unit="s", target=None
        ),
        dict(
            name="IMU errors + INS, one full flight (truth cached)",
            median=t_flight,
            unit="s",
            target=None,
        ),
        dict(
            name="truth + IMU + INS, one full flight",
            median=t_truth + t_flight,
            unit="s",
            target=3.0,
        ),
    ]
    if not quick:
        from gravfg.runs import montecarlo

        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            montecarlo.run(s, 50, ["ins"], d, progress=False)
            wall = time.perf_counter() - t0
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        kib_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        rows += [
            dict(
                name="unaided INS Monte Carlo, 50 flights, 2 cores",
                median=wall,
                unit="s",
                target=60.0,
            ),
            dict(
                name="peak memory, 50 flights (main + 2 x largest worker)",
                median=(kib + 2 * kib_child) / 2**20,
                unit="GiB",
                target=2.0,
            ),
        ]
    for r in rows:
        r["passed"] = None if r["target"] is None else r["median"] <= r["target"]
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run())
