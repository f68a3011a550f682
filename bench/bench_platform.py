"""A moving gradiometer's cost: simulation and PF per flight, against the ideal mount's.

Target: simulating a flight's sensors and running the PF over it cost at most
1.5 x the ideal mount's for the same duration, for the gimballed (3.3 deg residual tilt) and
the strapdown mount with the platform modelled (``pf.platform = "model"``). The route is the
paper's first 3600 s (1800 s with ``--quick``); the truth is built before the clock starts
(it is the same for every mount). Medians over repeats, each in a fresh draw of the same
flight.
"""

from __future__ import annotations

import time

import numpy as np

from gravfg import config
from gravfg.estimators.pf import run_pf
from gravfg.maps import default_database
from gravfg.sim import sensors
from gravfg.sim.world import world_truth

TARGET_RATIO = 1.5
MOUNTS = (("ideal", 0.0), ("gimballed", 3.3), ("strapdown", 0.0))


def _times(s, db, truth, repeats: int) -> tuple[float, float]:
    sim, pf = [], []
    data = sensors.simulate(s, truth, 0, database=db, gradiometer=True)  # compile, warm caches
    run_pf(s, data, db, np.random.default_rng(0))
    for r in range(repeats):
        t0 = time.perf_counter()
        data = sensors.simulate(s, truth, r, database=db, gradiometer=True)
        t1 = time.perf_counter()
        run_pf(s, data, db, np.random.default_rng(r))
        t2 = time.perf_counter()
        sim.append(t1 - t0)
        pf.append(t2 - t1)
    return float(np.median(sim)), float(np.median(pf))


def run(quick: bool = False) -> list[dict]:
    dur = 1800.0 if quick else 3600.0
    repeats = 3 if quick else 5
    db = default_database()
    base = config.load("liverpool_toulouse", {"route.duration_s": dur})
    truth = world_truth(base, db)
    rows: list[dict] = []
    ref = None
    for mount, tilt in MOUNTS:
        s = config.load("liverpool_toulouse", {"route.duration_s": dur, "gradiometer.mount": mount,
                                               "gradiometer.tilt_deg": tilt})  # fmt: skip
        sim, pf = _times(s, db, truth, repeats)
        if ref is None:
            ref = (sim, pf)
        for what, v, r0 in (("simulation", sim, ref[0]), ("PF", pf, ref[1])):
            rows.append(dict(name=f"{what}, {dur:.0f} s flight, mount {mount}", median=v,
                             unit="s", target=None, passed=None))  # fmt: skip
            if mount != "ideal":
                ratio = v / r0
                ok = bool(ratio <= TARGET_RATIO)
                name = f"{what}, {mount} / ideal"
                rows.append(dict(name=name, median=ratio, unit="x", target=TARGET_RATIO, passed=ok))
    return rows


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
