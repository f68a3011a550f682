"""The truth in today's world and in the realistic one (issue 14), the paper's full flight.

Target: the realistic world (``[world] attitude = "coordinated"``, ``imu_gravity = "full"``)
costs at most 20 % more time to build the truth than today's (ratio <= 1.2). Both are
:func:`gravfg.sim.trajectory.generate` with its cache cleared: the geodesic at 100 Hz and the
ideal IMU; the realistic one adds the bank (a 1 Hz kinematic pass and a roll per step) and the
gravity disturbance looked up once a second at the true positions
(``GravityDatabase.gravity_disturbance`` of the embedded EGM2008 grid; before it existed, its
stand-in was ``evaluate``, a lookup of the same cost).
"""

from __future__ import annotations

import numpy as np

from bench import median_time, row
from gravfg import config
from gravfg.maps import default_database
from gravfg.sim import trajectory


def disturbance_callable():
    """The database's ``gravity_disturbance``, or a stand-in of the same cost (``evaluate``)."""
    db = default_database()
    if hasattr(db, "gravity_disturbance"):
        return db.gravity_disturbance

    def stand_in(lat, lon, h):
        v = db.evaluate(lat, lon, h, gradient=True)
        # three columns of the right magnitude (m/s^2), ~1e-4 per 10 E m: shape only
        return 1e3 * np.stack([v.d_north, v.d_east, v.disturbance * 10.0], axis=-1)

    return stand_in


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    dist = disturbance_callable()
    reps = 3 if quick else 7

    def today():
        trajectory.generate.cache_clear()
        trajectory.generate(s.route, s.ins)

    def realistic():
        trajectory.generate.cache_clear()
        trajectory.generate(s.route, s.ins, attitude="coordinated", disturbance=dist)

    today()  # compile and warm
    realistic()
    # interleaved, so that a slow spell of the machine weighs on both alike
    t_today, t_real = [], []
    for _ in range(reps):
        t_today.append(median_time(today, 1))
        t_real.append(median_time(realistic, 1))
    trajectory.generate.cache_clear()
    m_today, m_real = float(np.median(t_today)), float(np.median(t_real))
    return [
        row("truth + ideal IMU, full flight, wings level, normal gravity", m_today, "s"),
        row("truth + ideal IMU, full flight, coordinated, full gravity", m_real, "s"),
        row("truth, realistic / today's world", m_real / m_today, "x", 1.2),
    ]


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
